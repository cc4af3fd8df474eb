"""SocketCAN: python-can's bus, reading a backlog of frames one system call each.

python-can's :class:`can.interfaces.socketcan.SocketcanBus` waits in ``select()``
before every ``recvmsg()``, and tells a frame's direction with an ``enum.IntFlag``
operation. A host that fell behind the bus (a slow or emulated machine: the VM
of ``tests/vm/``) has frames queued in the socket, where the ``select()`` only
doubles the system calls: in the VM that and the flag operation were a third of
the host's receive thread. Here a queued frame is read at once (``MSG_DONTWAIT``);
only an empty queue waits, in python-can's own code. The frames are the same
:class:`can.Message` objects python-can builds (``tests/drivers/test_socketcan.py``
compares the two).
"""

from __future__ import annotations

import socket
import struct

import can
from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import (
    RECEIVED_ANCILLARY_BUFFER_SIZE,
    RECEIVED_TIMESTAMP_STRUCT,
    dissect_can_frame,
)
from can.interfaces.socketcan.socketcan import SocketcanBus as _PythonCanSocketcanBus

# Plain ints: the socket module's are IntFlag members, whose "&" runs in Python.
_MSG_DONTWAIT = int(socket.MSG_DONTWAIT)
_MSG_DONTROUTE = int(socket.MSG_DONTROUTE)
_EFF, _RTR = int(constants.CAN_EFF_FLAG), int(constants.CAN_RTR_FLAG)
_ERR = int(constants.CAN_ERR_FLAG)
_BRS, _ESI = int(constants.CANFD_BRS), int(constants.CANFD_ESI)
#: sizeof(struct can_frame) (python-can names only the CAN FD one).
CAN_MTU = 16
#: struct can_frame's head: can_id, len, (pad, res0), len8_dlc.
_CLASSIC = struct.Struct("=IB2xB")


def frame_message(
    frame: bytes,
    ancillary: list[tuple[int, int, bytes]],
    msg_flags: int,
    channel: str | None,
) -> can.Message:
    """The :class:`can.Message` of one ``recvmsg()`` result, as python-can builds it.

    Parameters
    ----------
    frame : bytes
        The ``struct can_frame`` (16 bytes) or ``struct canfd_frame`` (72 bytes).
    ancillary : list of (level, type, data)
        The ancillary data: one ``SO_TIMESTAMPNS`` time stamp (the kernel's).
    msg_flags : int
        ``recvmsg()``'s flags: ``MSG_DONTROUTE`` marks a frame sent on this machine.
    channel : str or None
        The channel to name in the message.

    Raises
    ------
    can.CanOperationError
        No kernel time stamp, or an invalid one.
    """
    if len(frame) == CAN_MTU and frame[4] <= constants.CAN_MAX_DLEN:
        # A classic frame (python-can's dissect_can_frame, without its CAN FD cases)
        can_id, dlc, len8_dlc = _CLASSIC.unpack_from(frame)
        data = frame[8 : 8 + dlc]
        flags = 0
        if dlc == 8 and 8 < len8_dlc <= constants.CAN_MAX_RAW_DLC:
            dlc = len8_dlc
    else:
        can_id, dlc, flags, data = dissect_can_frame(frame)
    if len(ancillary) != 1 or ancillary[0][1] != constants.SO_TIMESTAMPNS:
        raise can.CanOperationError("received a frame without its kernel time stamp")
    seconds, nanoseconds = RECEIVED_TIMESTAMP_STRUCT.unpack_from(ancillary[0][2])
    if nanoseconds >= 1_000_000_000:
        raise can.CanOperationError(
            f"Timestamp nanoseconds field was out of range: {nanoseconds} not less than 1e9"
        )
    extended = bool(can_id & _EFF)
    return can.Message(
        timestamp=seconds + nanoseconds * 1e-9,
        channel=channel,
        arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
        is_extended_id=extended,
        is_remote_frame=bool(can_id & _RTR),
        is_error_frame=bool(can_id & _ERR),
        is_fd=len(frame) == constants.CANFD_MTU,
        is_rx=not msg_flags & _MSG_DONTROUTE,
        bitrate_switch=bool(flags & _BRS),
        error_state_indicator=bool(flags & _ESI),
        dlc=dlc,
        data=data,
    )


class SocketcanBus(_PythonCanSocketcanBus):
    """python-can's SocketCAN bus; a frame already queued is read without ``select()``."""

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, as :meth:`can.BusABC.recv`; a queued one without waiting.

        With the filters in the kernel (or none) a queued frame is the answer:
        python-can's loop (time keeping, the software filters, a log call) is
        skipped for it.
        """
        if self._is_filtered or self._filters is None:
            msg = self._read_queued()
            if msg is not None:
                return msg
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._read_queued()
        if msg is None:
            return super()._recv_internal(timeout)  # nothing queued: wait as python-can does
        return msg, self._is_filtered

    def _read_queued(self) -> can.Message | None:
        """The frame at the head of the socket's queue; ``None`` when it is empty."""
        try:
            frame, ancillary, msg_flags, addr = self.socket.recvmsg(
                constants.CANFD_MTU, RECEIVED_ANCILLARY_BUFFER_SIZE, _MSG_DONTWAIT
            )
        except BlockingIOError:
            return None
        except OSError as error:
            raise can.CanOperationError(
                f"Error receiving: {error.strerror}", error.errno
            ) from error
        if self.channel == "":
            channel = addr[0] if isinstance(addr, tuple) else addr
        else:
            channel = self.channel
        return frame_message(frame, ancillary, msg_flags, channel)
