"""A run killed mid-write: the reader names the recover command, recovery keeps the data."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from tuner.archive import RunWriter, list_runs, read_run, recover_run
from tuner.cli import run as cli_run
from tuner.errors import ArchiveError

# Appends samples stamped with the wall time since the start, and frames from a
# second thread, until it is killed. Blocks of 50 samples: the writer's own
# flush every 0.5 s is what bounds the loss.
WRITER_SCRIPT = """
import sys, threading, time
import can, numpy as np
from tuner.archive import RunWriter

run = RunWriter.create(sys.argv[1], "identify", 1, ["servotune", "identify"])
run.write_result("identify", {"resonance_hz": 157.6})
started_ns = run.meta["started_ns"]

def frames():
    k = 0
    while True:
        msg = can.Message(timestamp=time.time(), arbitration_id=0x181, data=k.to_bytes(4, "little"))
        run.add_frame(msg, "rx")
        k += 1
        time.sleep(0.001)

threading.Thread(target=frames, daemon=True).start()
capture = run.open_capture("identify", ["t_s", "speed_rad_s"], 1e-3, block_samples=50)
print(run.path, flush=True)
while True:
    now_s = (time.time_ns() - started_ns) / 1e9
    t = now_s + np.arange(10) * 1e-4
    capture.append({"t_s": t, "speed_rad_s": np.sin(t)})
    time.sleep(0.005)
"""


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """(path of the killed run's file, seconds from its start to the kill)."""
    archive = tmp_path_factory.mktemp("killed") / "runs"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(archive)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert child.stdout is not None
        path = Path(child.stdout.readline().strip())
        time.sleep(2.5)  # several flushes
        kill_ns = time.time_ns()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        if child.stdout is not None:
            child.stdout.close()
    started_ns = list_runs(archive)[0].started_ns  # read from the truncated file
    return path, (kill_ns - started_ns) / 1e9


def test_reading_a_killed_run_names_the_recover_command(killed_run: tuple[Path, float]) -> None:
    path, _ = killed_run
    with pytest.raises(ArchiveError, match=r"is truncated; run `servotune runs recover .*mcap`"):
        read_run(path)
    assert list_runs(path.parent)[0].result == "truncated"


def test_recovered_run_holds_everything_older_than_a_second(
    killed_run: tuple[Path, float], tmp_path: Path
) -> None:
    path, killed_after_s = killed_run
    copy = tmp_path / path.name
    shutil.copy(path, copy)
    out = recover_run(copy)
    assert out == copy.with_name(f"{copy.stem}-recovered.mcap")
    data = read_run(out, frames=True)
    assert data.status == "recovered"
    assert data.results["identify"] == {"resonance_hz": 157.6}
    t = data.captures["identify"].signals["t_s"]
    assert t.size > 0 and np.all(np.diff(t) > 0)
    assert t[-1] >= killed_after_s - 1.0
    counters = [int.from_bytes(f.data, "little") for f in data.frames]
    assert counters == list(range(len(counters)))  # no gap, nothing duplicated
    assert data.frames[-1].timestamp >= data.meta["started_ns"] / 1e9 + killed_after_s - 1.0
    # A second recovery takes a new name; the first copy is left alone.
    size = out.stat().st_size
    assert recover_run(copy).name.endswith("-recovered-2.mcap")
    assert out.stat().st_size == size


def test_cut_anywhere_recovers_a_prefix(archive: Path, tmp_path: Path) -> None:
    with RunWriter.create(archive, "identify", 1, []) as run:
        run.write_result("identify", {"resonance_hz": 157.6})
        with run.open_capture("c", ["t_s"], 1e-3, block_samples=100) as capture:
            for k in range(20):
                capture.append({"t_s": np.arange(k * 100, (k + 1) * 100) * 1e-3})
                run.flush()  # one chunk per block
    whole = run.path.read_bytes()
    full = read_run(run.path).captures["c"].signals["t_s"]
    previous = 0
    for fraction in (0.3, 0.55, 0.8, 0.97):
        cut = tmp_path / f"cut{int(fraction * 100)}.mcap"
        cut.write_bytes(whole[: int(len(whole) * fraction)])
        with pytest.raises(ArchiveError, match="truncated"):
            read_run(cut)
        got = read_run(recover_run(cut)).captures["c"].signals["t_s"]
        np.testing.assert_array_equal(got, full[: got.size])  # a clean prefix
        assert got.size >= previous
        previous = got.size
    assert previous > 0


def test_recover_command_and_refusals(
    killed_run: tuple[Path, float], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = killed_run
    copy = tmp_path / path.name
    shutil.copy(path, copy)
    assert cli_run(["runs", "show", str(copy)]) == 2
    assert capsys.readouterr().err == (
        f"error: run file {copy} is truncated; run `servotune runs recover {copy}` "
        "to make a valid copy\n"
    )
    out = tmp_path / "fixed.mcap"
    assert cli_run(["runs", "recover", str(copy), "--out", str(out)]) == 0
    assert "recovered" in capsys.readouterr().out
    assert read_run(out).status == "recovered"
    assert cli_run(["runs", "recover", str(copy), "--out", str(out)]) == 2
    assert "exists; not overwriting" in capsys.readouterr().err
    assert cli_run(["runs", "recover", str(out)]) == 2
    assert "is complete; nothing to recover" in capsys.readouterr().err


def test_damaged_chunk_is_reported_and_recovery_keeps_what_follows(archive: Path) -> None:
    with (
        RunWriter.create(archive, "identify", 1, []) as run,
        run.open_capture("c", ["t_s"], 1e-3, block_samples=100) as capture,
    ):
        for k in range(10):
            capture.append({"t_s": np.arange(k * 100, (k + 1) * 100) * 1e-3})
            run.flush()
        run.write_result("identify", {"resonance_hz": 157.6})
    with open(run.path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data = bytearray(run.path.read_bytes())
    data[middle : middle + 16] = bytes(16)  # a disk error inside a chunk in the middle
    run.path.write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match=r"is damaged .*servotune runs recover"):
        read_run(run.path)
    recovered = read_run(recover_run(run.path))
    got = recovered.captures["c"].signals["t_s"]
    assert got.size == 900  # one block of 100 lost, the rest kept
    lost_block = set(range(1000)) - {round(t * 1e3) for t in got}
    assert len(lost_block) == 100 and max(lost_block) - min(lost_block) == 99
    assert recovered.results["identify"] == {"resonance_hz": 157.6}  # written after it
    assert recovered.end is not None and recovered.end["damaged_chunks"] == 1
    assert recovered.end["original_end"]["status"] == "ok"
