"""Processes for cross-process tests: a python-can-remote server on 127.0.0.1 and
``servotune sim`` on it (never anything but the loopback address)."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"can_remote did not listen on 127.0.0.1:{port}")


def start_remote_server(port: int) -> subprocess.Popen[bytes]:
    """``python -m can_remote`` on a virtual bus, bound to 127.0.0.1:port."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can_remote",
            "--interface",
            "virtual",
            "--channel",
            "0",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wait_port(port)
    return proc


def start_sim(
    url: str, node: int, state_file: Path | None = None, *extra: str
) -> subprocess.Popen[str]:
    """``servotune sim`` on the remote bus; returns once it reports its address."""
    state = ["--state-file", str(state_file)] if state_file is not None else []
    argv = [sys.executable, "-m", "tuner", "sim", "-i", "remote", "-c", url, "-n", str(node)]
    proc = subprocess.Popen(
        [*argv, *state, *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "servotune sim: node" in line, line
    return proc


def stop(proc: subprocess.Popen | None) -> None:  # type: ignore[type-arg]
    """SIGINT, then kill if it does not end within 5 s."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
