"""Signals end ``servotune sim`` and every other command as "interrupted" (exit 130)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _env(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "SERVOTUNE_ARCHIVE": str(tmp_path / "runs")}


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_sim_ends_with_130_on_every_stop_signal(tmp_path: Path, signum: int) -> None:
    channel = f"sig-{uuid.uuid4().hex}"  # a virtual bus private to the child process
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner", "sim", "-i", "virtual", "-c", channel, "-n", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(tmp_path),
    )
    try:
        assert proc.stdout is not None
        assert "servotune sim: node 2" in proc.stdout.readline()
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "node 2: stopped after" in out
    assert "Traceback" not in err


def test_sighup_ends_a_drive_command_like_sigterm(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner", "tune", "--sim"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(tmp_path),
    )
    try:
        time.sleep(3.0)  # imports done, the tuning (several seconds) under way
        assert proc.poll() is None
        proc.send_signal(signal.SIGHUP)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "error: interrupted"
    assert "Traceback" not in err
