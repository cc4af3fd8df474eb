"""servotune's SocketCAN bus builds the frames python-can builds, and reads a backlog
without waiting in select() (drivers/interfaces/socketcan.py).

This kernel has no CAN: the ``recvmsg()`` results are made here (python-can's own
``capture_message`` reads them through a stand-in socket), and the bus reads from an
``AF_UNIX`` datagram socket, which carries the same ``SO_TIMESTAMPNS`` stamp.
``tests/vm/`` runs the bus on vcan0.
"""

from __future__ import annotations

import select
import socket
import struct
from typing import Any

import can
import pytest
from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import capture_message

from drivers.interfaces.socketcan import SocketcanBus, frame_message

_HEADER = struct.Struct("=IBBBB")
FIELDS = [
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
    "dlc",
    "data",
    "channel",
]


def _frame(can_id: int, data: bytes, *, fd: bool = False, flags: int = 0, len8: int = 0) -> bytes:
    size = 64 if fd else 8
    return _HEADER.pack(can_id, len(data), flags, 0, len8) + data.ljust(size, b"\0")


def _stamp(seconds: int, nanoseconds: int) -> list[tuple[int, int, bytes]]:
    return [(socket.SOL_SOCKET, constants.SO_TIMESTAMPNS, struct.pack("@ll", seconds, nanoseconds))]


class _Given:
    """A socket whose recvmsg() returns one prepared result."""

    def __init__(self, result: tuple[Any, ...]) -> None:
        self.result = result

    def recvmsg(self, *args: int) -> tuple[Any, ...]:
        return self.result


FRAMES = [
    _frame(0x080, b""),  # SYNC
    _frame(0x181, bytes(range(8))),
    _frame(0x701, b"\x05"),
    _frame(0x1ABCDEF0 | constants.CAN_EFF_FLAG, b"\x01\x02\x03"),
    _frame(0x601 | constants.CAN_RTR_FLAG, b""),
    _frame(0x040 | constants.CAN_ERR_FLAG, bytes(8)),  # a bus-off error frame
    _frame(0x201, bytes(8), len8=12),  # classic frame with a raw DLC above 8
    _frame(0x181, bytes(range(12)), fd=True, flags=constants.CANFD_BRS),
    _frame(0x18DAF110 | constants.CAN_EFF_FLAG, bytes(64), fd=True, flags=constants.CANFD_ESI),
]


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("msg_flags", [0, socket.MSG_DONTROUTE])
def test_the_message_is_the_one_python_can_builds(frame: bytes, msg_flags: int) -> None:
    # MSG_DONTROUTE: sent on this machine (the host's own frames come back flagged so).
    result = (frame, _stamp(1_797_000_000, 123_456_789), int(msg_flags), ("vcan0", 0))
    theirs = capture_message(_Given(result), get_channel=True)  # type: ignore[arg-type]
    ours = frame_message(result[0], result[1], result[2], "vcan0")
    assert theirs is not None
    assert {f: getattr(ours, f) for f in FIELDS} == {f: getattr(theirs, f) for f in FIELDS}
    assert ours.is_rx == (not msg_flags)


def test_a_frame_without_its_kernel_stamp_is_an_error() -> None:
    with pytest.raises(can.CanOperationError, match="time stamp"):
        frame_message(FRAMES[1], [], 0, "vcan0")
    with pytest.raises(can.CanOperationError, match="out of range"):
        frame_message(FRAMES[1], _stamp(1, 1_000_000_000), 0, "vcan0")


@pytest.fixture
def unix_bus() -> Any:
    """The bus reading an AF_UNIX datagram socket (time-stamped like a CAN_RAW one)."""
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    ours.setsockopt(socket.SOL_SOCKET, constants.SO_TIMESTAMPNS, 1)
    bus = SocketcanBus.__new__(SocketcanBus)  # no CAN socket on this kernel
    bus.socket, bus.channel, bus._is_filtered, bus._filters = ours, "vcan0", True, None
    yield bus, theirs
    ours.close()
    theirs.close()


def test_a_backlog_is_read_without_select(unix_bus: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    bus, peer = unix_bus
    for frame in FRAMES[:4]:
        peer.send(frame)

    def no_select(*args: Any) -> Any:
        raise AssertionError("select() with frames queued")

    monkeypatch.setattr(select, "select", no_select)
    # recv() is what python-can's notifier calls; _recv_internal() what BusABC.recv calls.
    got = [bus.recv(1.0), bus.recv(1.0), *(bus._recv_internal(1.0)[0] for _ in range(2))]
    assert [m.arbitration_id for m in got] == [0x080, 0x181, 0x701, 0x1ABCDEF0]
    assert [bytes(m.data) for m in got] == [b"", bytes(range(8)), b"\x05", b"\x01\x02\x03"]
    assert all(m.channel == "vcan0" and m.timestamp > 1e9 for m in got)


def test_an_empty_socket_waits_for_the_timeout_then_reads(unix_bus: Any) -> None:
    bus, peer = unix_bus
    assert bus.recv(0.01) is None  # python-can's select() path
    assert bus._recv_internal(0.01) == (None, True)
    peer.send(FRAMES[1])
    msg = bus.recv(0.01)
    assert msg is not None and msg.arbitration_id == 0x181
