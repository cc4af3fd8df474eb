"""The virtual drive's threads survive exceptions; its state file survives crashes (issue 16)."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from canopen.sdo import SdoAbortedError

from drivers.errors import DriveStateFileError
from drivers.virtual.node import VirtualDrive, write_atomically
from drivers.virtual.state import State
from tests.virtual.conftest import TPDO1, Bench

HOST_ID = 0x7F
SAVE = 0x65766173
BEAT = can.Message(arbitration_id=0x700 + HOST_ID, data=b"\x05", is_extended_id=False)


def _beat_for(bench: Bench, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        bench.host.raw.send(BEAT)
        time.sleep(0.02)


def _wait_state(bench: Bench, state: State, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if bench.drive.state is state:
            return True
        time.sleep(0.01)
    return bench.drive.state is state


def _failing_send(bus: can.BusABC, fails: Callable[[can.Message], bool]) -> list[int]:
    """Make ``bus.send`` raise for frames ``fails`` picks; returns the COB-IDs refused."""
    original = bus.send
    refused: list[int] = []

    def send(msg: can.Message, timeout: float | None = None) -> None:
        if fails(msg):
            refused.append(msg.arbitration_id)
            raise can.CanOperationError("bus server gone")
        original(msg, timeout)

    bus.send = send  # type: ignore[method-assign]
    return refused


def test_the_heartbeat_watchdog_survives_a_failing_send(bench: Bench) -> None:
    sdo = bench.host.node.sdo
    sdo[0x1016][1].raw = HOST_ID << 16 | 100  # 100 ms
    bench.host.enable()
    _beat_for(bench, 0.1)
    # The first heartbeat loss: the EMCY cannot be sent (the bus server was killed).
    refused = _failing_send(bench.node_bus, lambda m: m.arbitration_id == 0x81)
    assert _wait_state(bench, State.FAULT)
    assert 0x81 in refused
    assert bench.drive.fw.operation == 0  # torque off although the EMCY failed
    bench.node_bus.send = type(bench.node_bus).send.__get__(bench.node_bus)  # type: ignore[method-assign]
    # The bus is back: clear the fault, enable, lose the host a second time.
    sdo[0x6040].raw = 0x80
    _beat_for(bench, 0.1)
    bench.host.enable()
    _beat_for(bench, 0.1)
    assert bench.drive.state is State.OPERATION_ENABLED
    # Before the fix the watchdog thread had died with the first exception: no FAULT now.
    assert _wait_state(bench, State.FAULT)
    assert bench.drive._watchdog is not None and bench.drive._watchdog.is_alive()


def test_a_sync_that_cannot_be_handled_faults_the_drive(bench: Bench) -> None:
    bench.host.enable()
    bench.host.run(5)
    refused = _failing_send(bench.node_bus, lambda m: m.arbitration_id == TPDO1)
    bench.host.raw.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    assert _wait_state(bench, State.FAULT)
    assert refused == [TPDO1]
    assert bench.drive.fw.operation == 0
    bench.host.drain()
    assert bench.host.node.sdo[0x603F].raw == 0x6100
    assert 0x6100 in bench.host.emcy_codes()


def test_a_store_writes_a_new_file_and_renames_it(
    make_bench: Callable[..., Bench], tmp_path: Path
) -> None:
    state = tmp_path / "drive.json"
    state.write_text('{"2000:01": "0000a03f"}')
    inode = state.stat().st_ino
    sdo = make_bench(state_file=state).host.node.sdo
    sdo[0x2000][1].raw = 2.0
    sdo[0x1010][1].raw = SAVE
    assert state.stat().st_ino != inode  # replaced, not rewritten in place
    assert struct.unpack("<f", bytes.fromhex(json.loads(state.read_text())["2000:01"]))[0] == 2.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.json"]  # no temp file left


def test_a_failed_store_keeps_the_old_file(
    make_bench: Callable[..., Bench], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    state = tmp_path / "drive.json"
    sdo = make_bench(state_file=state).host.node.sdo
    sdo[0x1010][1].raw = SAVE
    before = state.read_bytes()

    def disk_full(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    sdo[0x2000][1].raw = 3.0
    with pytest.raises(SdoAbortedError) as info:
        sdo[0x1010][1].raw = SAVE
    assert info.value.code == 0x08000020  # data cannot be stored
    assert state.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.json"]


_KILLER = """
import sys, threading
from pathlib import Path
from drivers.virtual.node import write_atomically
path = Path(sys.argv[1])
data = b'{"2000:01": "0000a03f"}' * 20000
print("ready", flush=True)
while True:
    write_atomically(path, data)
"""


def test_kill_9_during_stores_never_leaves_a_broken_file(tmp_path: Path) -> None:
    state = tmp_path / "drive.json"
    write_atomically(state, b'{"2000:01": "0000a03f"}' * 20000)
    good = state.read_bytes()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    for i in range(8):
        proc = subprocess.Popen(
            [sys.executable, "-c", _KILLER, str(state)], stdout=subprocess.PIPE, env=env
        )
        assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
        time.sleep(0.02 + 0.013 * i)
        proc.kill()
        proc.wait()
        assert state.read_bytes() == good


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "is empty"),
        (b'{"2000:01": "00', "is not valid JSON"),
        (b"\xff\xfe\x00garbage", "is not valid JSON"),
        (b"[1, 2]", "is not a JSON object"),
    ],
)
def test_a_corrupt_state_file_is_one_clear_error(
    tmp_path: Path, content: bytes, problem: str
) -> None:
    state = tmp_path / "drive.json"
    state.write_bytes(content)
    bus = can.Bus(interface="virtual", channel=f"corrupt-{tmp_path.name}")
    try:
        with pytest.raises(DriveStateFileError, match=problem) as info:
            VirtualDrive(bus, 1, state_file=state)
    finally:
        bus.shutdown()
    assert str(state) in str(info.value)
    assert "\n" not in str(info.value)


def test_sim_with_a_corrupt_state_file_exits_2_without_traceback(tmp_path: Path) -> None:
    state = tmp_path / "drive.json"
    state.write_bytes(b"")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tuner",
            "sim",
            "-i",
            "virtual",
            "-c",
            "x",
            "--state-file",
            str(state),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"error: state file {state} is empty; delete it to start from the defaults, "
        "or restore it from a backup"
    ]
