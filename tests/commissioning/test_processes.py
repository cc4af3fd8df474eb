"""The commands against `servotune sim` in another process, over python-can-remote."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.commissioning.conftest import CliRunner
from tests.processes import free_port, start_remote_server, start_sim, stop
from tuner.archive.reader import list_runs, read_run

NODE = 3


@pytest.fixture
def remote(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    port = free_port()
    server = start_remote_server(port)
    url = f"ws://127.0.0.1:{port}/"
    try:
        yield url, tmp_path / "drive-flash.json"
    finally:
        stop(server)


def bus_args(url: str, node: int = NODE) -> list[str]:
    return ["--interface", "remote", "--channel", url, "--node", str(node), "--profile", "virtual"]


def test_three_commands_then_status_after_a_restart(
    remote: tuple[str, Path], cli: CliRunner
) -> None:
    url, flash = remote
    sim = start_sim(url, NODE, flash)
    try:
        ident = cli("identify", *bus_args(url), "--yes", "--json")
        assert ident.code == 0, ident.err
        assert ident.json()["resonance_hz"] == pytest.approx(157.65, rel=0.005)
        applied = cli("apply", *bus_args(url), "--compensator", "fir", "--store", "--json")
        assert applied.code == 0, applied.err
        assert applied.json()["stored"] is True
        verified = cli("verify", *bus_args(url), "--yes", "--json")
        # The paper plant with the drive's gains and the default FIR passes.
        assert verified.code == 0, verified.out + verified.err
        v = verified.json()
        assert v["compensator"] == "fir" and v["passed"] is True
        assert v["identification"] == ident.json()["run"] and v["reasons"] == []
        assert v["measured"]["phase_margin_deg"] >= 45.0
    finally:
        stop(sim)
    sim = start_sim(url, NODE, flash)  # a power cycle: only stored values survive
    try:
        status = cli("status", *bus_args(url), "--json", with_archive=False)
        assert status.code == 0, status.err
        comp = status.json()["compensator"]
        assert comp["compensator_type"] == 1  # FIR, from the drive's flash
        assert comp["fir_delay_s"] == pytest.approx(applied.json()["fir_delay_s"], rel=1e-6)
        wrong = cli("status", *bus_args(url, node=9), with_archive=False)
        assert wrong.code == 3
        assert "no response from node 9" in wrong.err
    finally:
        stop(sim)


def test_ctrl_c_during_identify_disables_the_drive_and_keeps_the_run(
    remote: tuple[str, Path], cli: CliRunner, archive: Path
) -> None:
    url, flash = remote
    sim = start_sim(url, NODE, flash)
    try:
        host = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tuner",
                "identify",
                *bus_args(url),
                "--yes",
                "--duration",
                "8",
                "--archive",
                str(archive),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # Interrupted once its run file exists (connected, moving): not after a fixed
        # sleep, which a loaded machine spends importing.
        deadline = time.monotonic() + 60.0
        while not list(archive.glob("*.mcap")) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        host.send_signal(signal.SIGINT)
        _, err = host.communicate(timeout=20)
        assert host.returncode == 130, err
        assert "Traceback" not in err
        status = cli("status", *bus_args(url), "--json", with_archive=False)
        assert status.code == 0, status.err
        assert status.json()["cia402_state"] != "OPERATION ENABLED"
        (summary,) = list_runs(archive)
        assert summary.result == "interrupted"
        run = read_run(summary.path)
        assert run.end is not None and run.end["exit_code"] == 130
    finally:
        stop(sim)
