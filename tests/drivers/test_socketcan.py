"""The same drive link over a real SocketCAN channel (e.g. ``vcan0`` on a Linux box).

Runs only when ``SERVOTUNE_TEST_CAN`` names a channel, as python-can's own
socketcan tests do; this machine has no kernel CAN, so it skips here.
``tests/vm/run-vcan.sh`` runs it in a VM with vcan0 (see tests/vm/vcan-e2e.sh).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.bus import SOCKETCAN_RCVBUF_BYTES
from drivers.cia402 import open_drive
from tests.processes import stop
from tuner.cli import run

CHANNEL = os.environ.get("SERVOTUNE_TEST_CAN")
#: Communication cycle (SYNC period) to set first, s; the drive's default (1 ms) if unset.
CYCLE_S = os.environ.get("SERVOTUNE_TEST_CAN_CYCLE_S")
#: Plant file of the virtual drive; its default (the paper's bench) if unset.
PLANT = os.environ.get("SERVOTUNE_TEST_CAN_PLANT")
NODE = 4

pytestmark = pytest.mark.skipif(
    not CHANNEL, reason="set SERVOTUNE_TEST_CAN to a SocketCAN channel (e.g. vcan0)"
)


@pytest.fixture(scope="module")
def sim_on_socketcan(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    # One drive process for the module: in the emulated VM each start is 30-45 s of imports.
    assert CHANNEL is not None
    tmp_path = tmp_path_factory.mktemp("sim")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tuner",
            "sim",
            "-i",
            "socketcan",
            "-c",
            CHANNEL,
            "-n",
            str(NODE),
            "--state-file",
            str(tmp_path / "flash.json"),
            *(["--plant", PLANT] if PLANT else []),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    assert "servotune sim: node" in proc.stdout.readline()
    try:
        if CYCLE_S:  # a slower SYNC where the machine cannot keep up (the VM, software-emulated)
            with open_drive(
                interface="socketcan", channel=CHANNEL, node=NODE, profile="virtual"
            ) as drive:
                drive.write("cycle_period_s", float(CYCLE_S))
                drive.store_parameters()
        yield CHANNEL
    finally:
        stop(proc)


def test_fixed_period_experiment_over_socketcan(sim_on_socketcan: str) -> None:
    with open_drive(
        interface="socketcan", channel=sim_on_socketcan, node=NODE, profile="virtual"
    ) as drive:
        assert drive.identity.device_type & 0xFFFF == 402
        # room for seconds of frames while Python is busy (the default holds some 300)
        sock = drive.network.bus.socket  # type: ignore[union-attr]
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= SOCKETCAN_RCVBUF_BYTES
        with drive.experiment("velocity") as ex:
            capture = ex.run(target_velocity_rad_s=np.full(1000, 2.0))
    assert capture.lost_fraction < 0.01
    assert np.nanmean(capture.speed_rad_s[-200:]) == pytest.approx(2.0, abs=0.3)


def test_tune_over_socketcan(sim_on_socketcan: str, tmp_path: Path) -> None:
    code = run(
        [
            "tune",
            "--yes",
            "-i",
            "socketcan",
            "-c",
            sim_on_socketcan,
            "-n",
            str(NODE),
            "--profile",
            "virtual",
            "--archive",
            str(tmp_path / "runs"),
        ]
    )
    assert code == 0
