"""A scripted CANopen node for frame-level tests: answers expedited SDO from a table."""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable

import can

Key = tuple[int, int]


class FakeNode(can.Listener):
    """Answers SDO requests on its own bus from ``objects``; records every download.

    Parameters
    ----------
    bus : can.BusABC
        The node's bus (the host uses another bus on the same virtual channel).
    node_id : int
        Node id.
    objects : dict of (index, subindex) to bytes
        Values returned by uploads; downloads store into it.
    aborts : dict of (index, subindex) to int
        Requests to these objects are answered with this abort code.
    on_sync : callable, optional
        ``on_sync(k) -> [(cob_id, data), ...]`` frames to send on the k-th SYNC.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int,
        objects: dict[Key, bytes],
        aborts: dict[Key, int] | None = None,
        on_sync: Callable[[int], list[tuple[int, bytes]]] | None = None,
    ) -> None:
        self.bus = bus
        self.node_id = node_id
        self.objects = dict(objects)
        self.aborts = dict(aborts or {})
        self.on_sync = on_sync
        self.writes: list[tuple[int, int, bytes]] = []
        self.syncs = 0
        self._lock = threading.Lock()
        self.notifier = can.Notifier(bus, [self], timeout=0.05)

    def close(self) -> None:
        self.notifier.stop()

    def _send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == 0x80 and self.on_sync is not None:
            frames = self.on_sync(self.syncs)
            self.syncs += 1
            for cob, data in frames:
                self._send(cob, data)
            return
        if msg.arbitration_id != 0x600 + self.node_id or len(msg.data) < 8:
            return
        data = bytes(msg.data)
        index, sub = struct.unpack_from("<HB", data, 1)
        head = data[1:4]
        reply = 0x580 + self.node_id
        if (index, sub) in self.aborts:
            self._send(reply, b"\x80" + head + struct.pack("<I", self.aborts[index, sub]))
            return
        ccs = data[0] >> 5
        with self._lock:
            if ccs == 2:  # initiate upload
                value = self.objects.get((index, sub))
                if value is None:
                    self._send(reply, b"\x80" + head + struct.pack("<I", 0x06020000))
                    return
                cmd = 0x43 | ((4 - len(value)) << 2)
                self._send(reply, bytes([cmd]) + head + value.ljust(4, b"\x00"))
            elif ccs == 1 and data[0] & 0x02:  # expedited download
                size = 4 - ((data[0] >> 2) & 0x3) if data[0] & 0x01 else 4
                value = data[4 : 4 + size]
                self.objects[index, sub] = value
                self.writes.append((index, sub, value))
                self._send(reply, b"\x60" + head + b"\x00\x00\x00\x00")

    def written(self, index: int, sub: int) -> list[int]:
        """Values downloaded to one object, as unsigned integers, in order."""
        return [int.from_bytes(v, "little") for i, s, v in self.writes if (i, s) == (index, sub)]


def drive_objects(device_type: int = 0x00020192) -> dict[Key, bytes]:
    """The objects a CiA 402 drive must answer for the drive link to connect."""
    return {
        (0x1000, 0): struct.pack("<I", device_type),
        (0x1018, 1): struct.pack("<I", 0x1234),
        (0x1018, 2): struct.pack("<I", 0x42),
        (0x1018, 3): struct.pack("<I", 0x00010002),
        (0x1017, 0): struct.pack("<H", 100),
        (0x1016, 1): struct.pack("<I", 0),
        (0x1006, 0): struct.pack("<I", 1000),
        (0x6076, 0): struct.pack("<I", 2000),  # 2 N m rated
        (0x6041, 0): struct.pack("<H", 0x0240),
        (0x606C, 0): struct.pack("<i", 0),  # velocity actual value: at rest
    }
