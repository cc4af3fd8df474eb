"""Bad input ends in one `error:` line and the documented exit code, never a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.commissioning.conftest import CliRunner


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def test_no_bus_names_both_ways(
    cli: CliRunner, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc
    monkeypatch.chdir(tmp_path)
    result = cli("identify")
    assert result.code == 3
    line = one_line_error(result.err)
    assert "--interface" in line and "--sim" in line


def test_unknown_interface_is_a_bus_error(cli: CliRunner) -> None:
    result = cli("status", "--interface", "no-such-interface", "--channel", "x", with_archive=False)
    assert result.code == 3
    assert "no-such-interface" in one_line_error(result.err)


def test_unknown_profile_key_names_file_and_key(cli: CliRunner, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[profile]\nname = "x"\nbogus_key = 1\n')
    result = cli("status", "--sim", "--profile", str(bad), with_archive=False)
    assert result.code == 2
    line = one_line_error(result.err)
    assert "bad.toml" in line and "bogus_key" in line


def test_corrupt_csv_names_the_line(cli: CliRunner, tmp_path: Path) -> None:
    csv = tmp_path / "log.csv"
    rows = ["time_s,torque_nm,speed_rad_s"] + [f"{k * 1e-3},0.1,{k % 7}" for k in range(50)]
    rows[20] = "0.019,abc,3"
    csv.write_text("\n".join(rows) + "\n")
    result = cli("identify", "--from-csv", str(csv))
    assert result.code == 2
    assert "line 21" in one_line_error(result.err)


def test_truncated_run_file_is_refused_until_recovered(cli: CliRunner, archive: Path) -> None:
    first = cli("identify", "--sim", "--json")
    assert first.code == 0, first.err
    (path,) = archive.glob("*-identify-*.mcap")
    data = path.read_bytes()
    cut = archive / "cut.mcap"
    cut.write_bytes(data[: len(data) * 19 // 20])  # a run killed before its end
    refused = cli("identify", "--from-run", str(cut))
    assert refused.code == 2
    assert "recover" in one_line_error(refused.err)
    recovered = cli("runs", "recover", str(cut))
    assert recovered.code == 0, recovered.err
    (fixed,) = archive.glob("cut-recovered*.mcap")
    again = cli("identify", "--from-run", str(fixed), "--json")
    assert again.code == 0, again.err
    # The same samples and the same recorded loop give the same answer.
    assert again.json()["resonance_hz"] == pytest.approx(first.json()["resonance_hz"], rel=1e-9)
    assert again.json()["damping"] == pytest.approx(first.json()["damping"], rel=1e-9)


def test_rigid_plant_reports_no_resonance(cli: CliRunner, rigid_plant: Path) -> None:
    result = cli("identify", "--sim", "--sim-plant", str(rigid_plant))
    assert result.code == 2
    assert "no resonance" in one_line_error(result.err)


def test_verify_with_nothing_applied(cli: CliRunner) -> None:
    assert cli("identify", "--sim").code == 0
    result = cli("verify", "--sim")
    assert result.code == 2
    assert "apply" in one_line_error(result.err)


def test_verify_without_identification(cli: CliRunner) -> None:
    result = cli("verify", "--sim")
    assert result.code == 2
    assert "servotune identify" in one_line_error(result.err)


@pytest.mark.parametrize(
    "args",
    [
        ["identify", "--sim", "--band", "300:100"],
        ["identify", "--sim", "--speed", "100"],
        ["identify", "--sim", "--amplitude", "-1"],
        ["apply", "--sim", "--compensator", "bogus"],
    ],
)
def test_bad_options_are_usage_errors(cli: CliRunner, args: list[str]) -> None:
    result = cli(*args)
    assert result.code == 2
    one_line_error(result.err)
