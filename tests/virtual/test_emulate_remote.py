"""``servotune sim --emulate FAMILY`` in its own process, on a python-can-remote bus on
127.0.0.1: ``status`` without ``--profile`` finds each family by its identity.

(identify against each family runs in tests/virtual/test_emulation.py in lockstep: a
real-time experiment across processes depends on the machine's load.)"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

from tests.processes import free_port, start_remote_server, start_sim, stop

pytest.importorskip("can_remote", reason="python-can-remote is not installed")


@pytest.fixture
def url() -> Iterator[str]:
    port = free_port()
    server = start_remote_server(port)
    try:
        yield f"ws://127.0.0.1:{port}/"
    finally:
        stop(server)


@pytest.mark.parametrize(
    ("family", "vendor_id"),
    [("ingenia-everest", 0x29C), ("maxon-epos4", 0xFB), ("nanotec-c5e", 0x26C)],
)
def test_status_finds_the_emulated_family(url: str, family: str, vendor_id: int) -> None:
    sim = start_sim(url, 5, None, "--emulate", family)
    try:
        status = subprocess.run(
            [sys.executable, "-m", "tuner", "status", "-i", "remote", "-c", url, "-n", "5"],
            capture_output=True,
            text=True,
            timeout=120,
            # Piped and without COLUMNS: one line per row, as a script reads it.
            env={k: v for k, v in os.environ.items() if k != "COLUMNS"},
        )
        assert status.returncode == 0, status.stderr
        assert f"(profile {family})" in status.stdout
        assert "warning" not in status.stderr
        assert f"vendor / product   0x{vendor_id:08X} / " in status.stdout
    finally:
        stop(sim)


def test_sim_refuses_an_unknown_family(url: str) -> None:
    argv = [sys.executable, "-m", "tuner", "sim", "-i", "remote", "-c", url, "--emulate", "x"]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "Invalid value for '--emulate'" in res.stderr and "ingenia-everest" in res.stderr
