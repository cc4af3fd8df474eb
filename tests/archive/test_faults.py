"""Faults and hostile input: a killed apply, flipped bits, a full disk, unwritable exports."""

from __future__ import annotations

import errno
import io
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from tuner.archive import ArchiveError, RunWriter, list_runs, read_run, recover_run
from tuner.archive.writer import ArchiveWriteError
from tuner.cli import run as cli_run
from tuner.errors import exit_code_for

from .factory import write_tune_run

REPO = Path(__file__).resolve().parents[2]

# Writes a backup durably and an "after" snapshot plainly, then kills itself: the
# flush timer (60 s here) never runs, so only what sync() made durable survives.
KILLED_APPLY = """
import os, signal, sys
from tuner.archive import RunWriter

run = RunWriter.create(sys.argv[1], "apply", 1, ["servotune", "apply"], flush_interval_s=60.0)
run.write_parameters("backup", {"speed_kp": 0.8, "fir_enable": 0.0}, durable=True)
run.write_parameters("after", {"speed_kp": 0.8, "fir_enable": 1.0})
print(run.path, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_durable_backup_survives_kill_9(tmp_path: Path) -> None:
    archive = tmp_path / "runs"
    child = subprocess.run(
        [sys.executable, "-c", KILLED_APPLY, str(archive)],
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        timeout=60,
    )
    assert child.returncode == -9, child.stderr
    path = Path(child.stdout.strip())
    with pytest.raises(ArchiveError, match="truncated"):
        read_run(path)
    recovered = read_run(recover_run(path))
    assert recovered.parameters["backup"] == {"speed_kp": 0.8, "fir_enable": 0.0}
    # The plain write after it was still in memory: only a durable write is safe.
    assert "after" not in recovered.parameters
    assert list_runs(archive)[0].result == "truncated"


def _multi_chunk_run(archive: Path) -> Path:
    with RunWriter.create(archive, "identify", 1, []) as run:
        run.write_result("identify", {"resonance_hz": 157.6})
        with run.open_capture("c", ["t_s"], 1e-3, block_samples=100, preview_hz=None) as cap:
            for k in range(8):
                cap.append({"t_s": np.arange(k * 100, (k + 1) * 100) * 1e-3})
                run.flush()  # one chunk per block
        run.write_result("verify", {"passed": True})
    return run.path


@pytest.mark.parametrize("where", ["length", "compression", "crc", "data", "data_end"])
def test_one_flipped_bit_in_a_chunk_loses_that_chunk_only(
    archive: Path, tmp_path: Path, where: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _multi_chunk_run(archive)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
    at = chunk.chunk_start_offset
    offset = {
        "length": at + 3,  # the record's length field: the reader must find the next chunk
        "compression": at + 9 + 28 + 4 + 1,  # "zstd" becomes another word
        "crc": at + 9 + 24,
        "data": at + chunk.chunk_length // 2,
        "data_end": at + chunk.chunk_length - 2,
    }[where]
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    if where == "length":
        # The index still finds every chunk of a complete file (it reads fine); cut
        # the end so that the record-by-record recovery has to step over it.
        data = data[:-8]
    damaged = tmp_path / path.name
    damaged.write_bytes(bytes(data))

    assert cli_run(["runs", "show", str(damaged)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "runs recover" in err
    assert "Traceback" not in err

    out = tmp_path / "fixed.mcap"
    assert cli_run(["runs", "recover", str(damaged), "--out", str(out)]) == 0
    capsys.readouterr()
    recovered = read_run(out)
    assert recovered.results == {"identify": {"resonance_hz": 157.6}, "verify": {"passed": True}}
    t_ms = np.round(recovered.captures["c"].signals["t_s"] * 1e3).astype(int)
    assert np.all(np.diff(t_ms) > 0)
    missing = sorted(set(range(800)) - set(t_ms.tolist()))
    assert len(missing) == 100  # exactly the damaged block
    assert missing == list(range(missing[0], missing[0] + 100)) and missing[0] % 100 == 0
    assert recovered.end is not None and recovered.end["damaged_chunks"] >= 1


def test_a_run_whose_end_is_damaged_is_listed_as_damaged(archive: Path) -> None:
    path = _multi_chunk_run(archive)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    last = summary.chunk_indexes[-1]  # the verify result and /run/end
    data = bytearray(path.read_bytes())
    data[last.chunk_start_offset + last.chunk_length // 2] ^= 0x04
    path.write_bytes(bytes(data))
    (listed,) = list_runs(archive)
    assert (listed.result, listed.command, listed.run) == ("damaged", "identify", path.stem)


def test_a_torn_and_damaged_file_keeps_the_chunks_between(archive: Path, tmp_path: Path) -> None:
    path = _multi_chunk_run(archive)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = summary.chunk_indexes
    data = bytearray(path.read_bytes())
    second = chunks[2]
    data[second.chunk_start_offset + second.chunk_length // 2] ^= 0x01
    last = chunks[-2]  # cut inside a late chunk: no summary, a torn tail
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(bytes(data[: last.chunk_start_offset + last.chunk_length // 2]))
    recovered = read_run(recover_run(torn))
    t_ms = np.round(recovered.captures["c"].signals["t_s"] * 1e3).astype(int)
    assert t_ms.size >= 500 and t_ms.size % 100 == 0
    assert recovered.results == {"identify": {"resonance_hz": 157.6}}
    assert recovered.end is not None and "truncated" in recovered.end["error"]


class FullDisk(io.BufferedWriter):
    """A file that takes ``limit`` bytes and then fails as a full disk does."""

    def __init__(self, path: Path, limit: int) -> None:
        super().__init__(io.FileIO(path, "xb"))
        self.limit = limit
        self.taken = 0

    def write(self, data: Any) -> int:
        size = len(memoryview(data))
        if self.taken + size > self.limit:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.taken += size
        return super().write(data)


def _writer_on_full_disk(tmp_path: Path, limit: int, flush_interval_s: float = 0.5) -> RunWriter:
    path = tmp_path / "full.mcap"
    meta = {"run": path.stem, "command": "identify", "node": 1, "argv": [], "started_ns": 1}
    return RunWriter(path, FullDisk(path, limit), meta, flush_interval_s)


def test_disk_full_in_the_notifier_thread_keeps_the_host_listening(tmp_path: Path) -> None:
    run = _writer_on_full_disk(tmp_path, limit=6000, flush_interval_s=0.05)
    channel = f"test-{uuid.uuid4().hex}"
    host = can.Bus(interface="virtual", channel=channel)
    other = can.Bus(interface="virtual", channel=channel)
    seen = can.BufferedReader()
    notifier = can.Notifier(host, [run.frame_listener(), seen], timeout=0.01)
    try:
        for k in range(3000):  # ~3000 frames of JSON: far more than 6000 bytes
            other.send(can.Message(arbitration_id=0x181, data=k.to_bytes(4, "little")))
            if k % 100 == 99:
                time.sleep(0.02)  # let the notifier and the flush timer write
        deadline = time.monotonic() + 5.0
        while run.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert run.error is not None
        other.send(can.Message(arbitration_id=0x182, data=b"\x01"))
        # The notifier thread survived the error and still delivers frames.
        last = None
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            msg = seen.get_message(0.1)
            if msg is not None and msg.arbitration_id == 0x182:
                last = msg
                break
        assert last is not None
        assert notifier.exception is None
        assert all(t.is_alive() for t in threading.enumerate() if "can.notifier" in t.name)
    finally:
        notifier.stop()
        host.shutdown()
        other.shutdown()
    # The main thread learns of it at its next call, in one line, exit code 2.
    with pytest.raises(ArchiveWriteError) as caught:
        run.write_result("identify", {"resonance_hz": 157.6})
    text = str(caught.value)
    assert "\n" not in text
    assert text.startswith(f"cannot write run file {run.path}: No space left on device (ENOSPC)")
    assert exit_code_for(caught.value) == 2
    with pytest.raises(ArchiveWriteError, match="ENOSPC"):
        run.close()
    run.close()  # once reported, closing again is quiet
    recovered = read_run(recover_run(run.path))  # what reached the disk is saved
    assert recovered.meta["command"] == "identify"


def test_disk_full_while_writing_raises_on_that_call_and_on_close(tmp_path: Path) -> None:
    run = _writer_on_full_disk(tmp_path, limit=4000, flush_interval_s=60.0)
    big = {"t_s": np.arange(5000) * 1e-3, "speed_rad_s": np.sin(np.arange(5000) * 1e-2)}
    with pytest.raises(ArchiveWriteError, match="No space left on device"):
        run.write_capture("identify", big, 1e-3)
        run.flush()
    with pytest.raises(ArchiveWriteError):  # every later write says the same, nothing more
        run.write_parameters("backup", {"speed_kp": 0.8}, durable=True)
    with pytest.raises(ArchiveWriteError):
        run.close()


@pytest.mark.parametrize("limit", [0, 8, 300])
def test_disk_full_at_the_start_of_a_run_is_an_archive_error(tmp_path: Path, limit: int) -> None:
    with pytest.raises(ArchiveWriteError, match=r"full\.mcap: No space left on device"):
        _writer_on_full_disk(tmp_path, limit=limit)


def test_disk_full_under_a_failing_command_keeps_the_command_error(tmp_path: Path) -> None:
    run = _writer_on_full_disk(tmp_path, limit=1500, flush_interval_s=60.0)
    with pytest.raises(KeyError), run:  # the command's own error wins over the archive's
        run.write_result("identify", {"x": list(range(2000))})
        raise KeyError("drive gone")
    assert run.error is not None and "ENOSPC" in str(run.error)


def test_export_to_an_unwritable_path_is_one_line_exit_2(
    archive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_tune_run(archive)
    blocker = tmp_path / "somefile"
    blocker.write_text("not a directory")
    for option, name in (("--samples", "out.csv"), ("--frames", "out.log")):
        target = blocker / name
        assert cli_run(["runs", "export", str(path), option, str(target)]) == 2
        err = capsys.readouterr().err
        assert err == f"error: cannot write {target}: Not a directory\n"


def test_export_on_a_full_disk_is_one_line_and_leaves_no_partial_file(
    archive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    path = write_tune_run(archive)
    real_open = open

    def full_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        handle = real_open(file, mode, *args, **kwargs)
        if "x" in mode:

            def write(_text: str) -> int:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

            handle.write = write
        return handle

    monkeypatch.setattr("tuner.archive.export.open", full_open, raising=False)
    out = tmp_path / "out.csv"
    assert cli_run(["runs", "export", str(path), "--samples", str(out)]) == 2
    assert capsys.readouterr().err == f"error: cannot write {out}: No space left on device\n"
    assert not out.exists()
