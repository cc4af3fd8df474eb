"""`servotune runs ...` through the real CLI entry point."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import can
import pytest

from tests.archive.factory import write_tune_run
from tuner.archive import RunWriter
from tuner.cli import run


def test_runs_list_json_and_table(
    archive: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    first = write_tune_run(archive, node=1)
    second = write_tune_run(archive, node=4)
    assert run(["runs", "list", "--archive", str(archive), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [r["run"] for r in listed] == [first.stem, second.stem]
    assert [r["node"] for r in listed] == [1, 4]
    for row in listed:
        assert {"run", "command", "node", "started", "result"} <= set(row)
        assert (row["command"], row["result"]) == ("tune", "ok")
        assert "resonance 157." in row["summary"]

    monkeypatch.setenv("SERVOTUNE_ARCHIVE", str(archive))  # the env var instead of --archive
    assert run(["runs", "list"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:5] == ["RUN", "COMMAND", "NODE", "STARTED", "RESULT"]
    assert [line.split()[0] for line in table[1:]] == [first.stem, second.stem]


def test_runs_list_of_an_empty_archive(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["runs", "list", "--archive", str(tmp_path / "none"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == []


def test_runs_show_json_and_text(archive: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_tune_run(archive)
    prefix = path.stem[:-3]  # a unique prefix is enough
    assert run(["runs", "show", prefix, "--archive", str(archive), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["run"] == path.stem
    assert shown["status"] == "ok"
    assert shown["meta"]["argv"] == ["servotune", "tune", "--sim"]
    assert set(shown["results"]) == {"identify", "apply", "verify"}
    assert shown["results"]["apply"]["compensator"] == "fir"
    assert shown["captures"]["step"]["samples"] == 400
    assert shown["parameters"]["after"]["fir_enable"] == 1

    assert run(["runs", "show", str(path)]) == 0
    text = capsys.readouterr().out
    assert "status    ok, exit code 0" in text
    assert "identify.frf.freq_hz" not in text  # nested keys are indented under the kind
    assert "frf.freq_hz = [300 values]" in text
    assert "compensator = fir" in text


def test_runs_export_samples_and_frames(
    archive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with RunWriter.create(archive, "identify", 1, []) as writer:
        writer.write_capture("identify", {"t_s": [0.0, 0.001], "speed_rad_s": [1.5, 2.5]}, 1e-3)
        writer.add_frame(can.Message(timestamp=1.7e9, arbitration_id=0x80, data=b""), "tx")
    csv_out, log_out = tmp_path / "s.csv", tmp_path / "f.asc"
    argv = ["runs", "export", writer.name, "--archive", str(archive)]
    assert run([*argv, "--samples", str(csv_out), "--frames", str(log_out)]) == 0
    assert "wrote 2 samples" in capsys.readouterr().out
    with open(csv_out, newline="") as f:
        assert f.readline().startswith("# servotune-capture: ")
        assert list(csv.reader(f)) == [["t_s", "speed_rad_s"], ["0.0", "1.5"], ["0.001", "2.5"]]
    assert [m.arbitration_id for m in can.LogReader(log_out)] == [0x80]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["runs", "show", "nope"], "error: no run 'nope' in"),
        (["runs", "export", "latest"], "error: runs export needs --samples"),
        (["runs", "export", "latest", "--frames", "x.trc"], "use a .log (candump), .asc or .blf"),
        (["runs", "export", "latest", "--samples", "x.csv", "--capture", "z"], "no capture 'z'"),
    ],
)
def test_runs_errors_are_one_line_and_exit_2(
    archive: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    message: str,
) -> None:
    write_tune_run(archive)
    monkeypatch.chdir(tmp_path)
    assert run([*argv, "--archive", str(archive)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) or message in err
    assert err.count("\n") == 1
