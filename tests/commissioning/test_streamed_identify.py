"""A killed identify keeps the capture measured so far (it is streamed, not written at the end)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from tuner.archive import read_run

#: Long enough that the kill falls inside the excitation on a fast machine too (the
#: simulated drive runs ~10x faster than real time; a travel window to match: 5 rad/s
#: for 240 s).
DURATION_S = 240.0
KILL_AFTER_S = 4.0


def servotune() -> list[str]:
    exe = shutil.which("servotune")
    assert exe is not None, "the servotune console script is not installed"
    return [exe]


def test_kill_9_during_identify_leaves_the_first_seconds_of_the_capture(tmp_path: Path) -> None:
    archive = tmp_path / "runs"
    proc = subprocess.Popen(
        [
            *servotune(),
            "identify",
            "--sim",
            "--duration",
            str(DURATION_S),
            "--max-travel",
            "2000",
            "--archive",
            str(archive),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=os.environ.copy(),
    )
    try:
        deadline = time.monotonic() + 30.0
        while not list(archive.glob("*.mcap")):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "no run file appeared"
            time.sleep(0.05)
        time.sleep(KILL_AFTER_S)
        assert proc.poll() is None, "identify ended before the kill"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    (killed,) = archive.glob("*.mcap")
    done = subprocess.run(
        [*servotune(), "runs", "recover", killed.stem, "--archive", str(archive)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    (recovered,) = archive.glob("*-recovered.mcap")
    run = read_run(recovered)
    cap = run.captures["identify"]
    t = cap.signals["t_s"]
    seconds = cap.n_samples * cap.sample_period_s
    # At least the first seconds, not the whole record: it was written as it arrived.
    assert 1.0 <= seconds < DURATION_S, seconds
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    # Real samples: the axis held the 5 rad/s of the identification after the ramp.
    settle = int(cap.meta["settle_samples"])
    speed = cap.signals["speed_rad_s"][settle:]
    assert np.count_nonzero(np.isfinite(speed)) > 0.9 * speed.size
    assert abs(float(np.nanmean(speed)) - 5.0) < 0.5
    assert cap.meta["excitation"] == "prbs"
