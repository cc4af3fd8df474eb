"""``servotune reset``: shows the fault, clears it, exit 0 only in SWITCH ON DISABLED."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.cia402 import Drive, open_drive
from tests.processes import free_port, start_remote_server, start_sim, stop

from .conftest import owned_sim

NODE = 2
ROOT = Path(__file__).resolve().parents[2]


def _lose_the_host(drive: Drive) -> None:
    """Enable, then stop the heartbeat without releasing: the drive faults (0x8130)."""
    drive.enable("velocity")
    drive.stop_heartbeat(release_drive=False)
    deadline = time.monotonic() + 3.0
    while drive.cia402_state != "FAULT" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert drive.cia402_state == "FAULT"


def test_clear_fault_reports_then_clears(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=NODE) as (drive, _):
        _lose_the_host(drive)
        result = drive.clear_fault()
        assert result.state_before == "FAULT" and result.cleared
        assert result.error_code == 0x8130 and "heartbeat" in (result.error_text or "")
        assert [f.code for f in result.faults] == [0x8130]
        assert drive.cia402_state == "SWITCH ON DISABLED"
        again = drive.clear_fault()  # nothing to clear: nothing sent, still fine
        assert again.state_before == "SWITCH ON DISABLED" and again.cleared


@pytest.fixture(scope="module")
def remote_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    server = start_remote_server(port)
    node = None
    try:
        url = f"ws://127.0.0.1:{port}/"
        node = start_sim(url, NODE, tmp_path_factory.mktemp("reset") / "drive.json")
        yield url
    finally:
        stop(node)
        stop(server)


def _reset(url: str, *extra: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "tuner", "reset", "-i", "remote", "-c", url, "-n", str(NODE)]
    return subprocess.run(
        [*argv, *extra],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def test_reset_command_over_a_bus(remote_url: str) -> None:
    with open_drive(interface="remote", channel=remote_url, node=NODE, profile="virtual") as drive:
        _lose_the_host(drive)
    done = _reset(remote_url, "--profile", "virtual")
    assert done.returncode == 0, done.stderr
    assert "error code 0x603F" in done.stdout and "0x8130" in done.stdout
    assert f"fault cleared: node {NODE} is in SWITCH ON DISABLED" in done.stdout
    again = _reset(remote_url, "--json")
    assert again.returncode == 0, again.stderr
    report = json.loads(again.stdout)
    assert report["state_before"] == "SWITCH ON DISABLED" and report["cleared"] is True


def test_reset_exits_3_when_the_drive_does_not_end_disabled(remote_url: str) -> None:
    with open_drive(interface="remote", channel=remote_url, node=NODE, profile="virtual") as drive:
        drive.enable("velocity")
        try:
            done = _reset(remote_url)
        finally:
            drive.disable()
    assert done.returncode == 3
    assert done.stderr.strip() == (
        f"error: node {NODE} is in OPERATION ENABLED, not SWITCH ON DISABLED"
    )
    assert f"no fault to clear: node {NODE} is in OPERATION ENABLED" in done.stdout


def test_reset_is_registered_with_the_bus_options() -> None:
    from click.testing import CliRunner

    from tuner.cli import cli

    out = CliRunner().invoke(cli, ["reset", "--help"]).output
    for option in ("--interface", "--channel", "--node", "--profile", "--sim", "--json"):
        assert option in out
