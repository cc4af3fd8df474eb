"""Finding the nodes on a bus: an SDO read of 0x1000 sent to every node id at once,
then 0x1018 of each node that answered, heartbeats noted on the way.

Read-only: nothing is written to any node (no NMT command, no heartbeat request).
On an empty bus a scan takes the answer window (:data:`ANSWER_WINDOW_S`) plus
the time to send 127 frames.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import can

from drivers.errors import BusError
from drivers.profile import match_profile

#: How long every node has to answer the first SDO request, s (CiA 301 leaves the
#: SDO timeout to the application; drives answer within a few ms).
ANSWER_WINDOW_S = 0.3
#: Time allowed for each further SDO answer of a node that answered once, s.
SDO_TIMEOUT_S = 0.5
#: Longest producer heartbeat period (0x1017) waited for to learn the NMT state, s.
MAX_HEARTBEAT_WAIT_S = 1.0
#: Heartbeat byte -> NMT state (CiA 301 7.2.8.3.2.1); a node is pre-operational right
#: after its boot-up message.
NMT_STATES = {
    0x00: "PRE-OPERATIONAL",
    0x04: "STOPPED",
    0x05: "OPERATIONAL",
    0x7F: "PRE-OPERATIONAL",
}
#: NMT state shown for a node that answers SDO but sends no heartbeat.
NO_HEARTBEAT = "no heartbeat (answers SDO: not stopped)"
_ABORT = 0x80


@dataclass(frozen=True)
class ScannedNode:
    """One node that answered on the bus.

    Attributes
    ----------
    node : int
        Node id, 1..127.
    vendor_id, product_code, revision : int or None
        0x1018:1..3 (``None`` where the node refused the read).
    device_type : int
        0x1000.
    nmt_state : str
        From the node's heartbeat (see :data:`NMT_STATES`) or :data:`NO_HEARTBEAT`.
    profile : str or None
        The shipped profile matched from the identity, ``None`` when none matches.
    """

    node: int
    vendor_id: int | None
    product_code: int | None
    revision: int | None
    device_type: int
    nmt_state: str
    profile: str | None

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return asdict(self)


class _Scanner:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.heartbeat: dict[int, str] = {}

    def send(self, can_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        for attempt in range(50):
            try:
                self.bus.send(msg, timeout=0.2)
                return
            except can.CanOperationError as exc:
                # A transmit queue full of the burst (ENOBUFS): let it drain.
                if attempt == 49:
                    raise BusError(f"sending on the bus failed: {exc}") from None
                time.sleep(0.002)
            except can.CanError as exc:
                raise BusError(f"sending on the bus failed: {exc}") from None

    def request(self, node: int, index: int, subindex: int) -> None:
        # SDO initiate upload request (CiA 301 7.2.4.3.5): ccs 2.
        self.send(0x600 + node, struct.pack("<BHB4x", 0x40, index, subindex))

    def receive(self, until: float) -> can.Message | None:
        while True:
            left = until - time.monotonic()
            if left <= 0:
                return None
            try:
                msg = self.bus.recv(timeout=left)
            except can.CanError as exc:
                raise BusError(f"receiving from the bus failed: {exc}") from None
            if msg is None:
                return None
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            can_id = msg.arbitration_id
            if 0x701 <= can_id <= 0x77F and len(msg.data) >= 1:
                state = NMT_STATES.get(msg.data[0] & 0x7F)
                if state is not None:
                    self.heartbeat[can_id - 0x700] = state
                continue
            return msg

    def answer(self, msg: can.Message, index: int, subindex: int) -> tuple[int, int | None] | None:
        """(node, value or None for an abort) when ``msg`` answers that read."""
        if not 0x581 <= msg.arbitration_id <= 0x5FF or len(msg.data) < 8:
            return None
        cmd, idx, sub = struct.unpack_from("<BHB", msg.data)
        if (idx, sub) != (index, subindex):
            return None
        node = msg.arbitration_id - 0x580
        if cmd == _ABORT:
            return node, None
        # Expedited upload response (scs 2, e set); ``n`` unused bytes when s is set.
        if cmd & 0xE0 != 0x40 or not cmd & 0x02:
            return node, None
        size = 4 - ((cmd >> 2) & 0x3) if cmd & 0x01 else 4
        return node, int.from_bytes(bytes(msg.data[4 : 4 + size]), "little")

    def read(self, node: int, index: int, subindex: int) -> int | None:
        self.request(node, index, subindex)
        until = time.monotonic() + SDO_TIMEOUT_S
        while (msg := self.receive(until)) is not None:
            got = self.answer(msg, index, subindex)
            if got is not None and got[0] == node:
                return got[1]
        return None


def scan_bus(bus: can.BusABC, nodes: Iterable[int] = range(1, 128)) -> list[ScannedNode]:
    """Find the nodes on an open bus that answer an SDO read of 0x1000; read their identity.

    Parameters
    ----------
    bus : can.BusABC
        An open bus, used by nothing else meanwhile (its frames are read here).
    nodes : iterable of int
        Node ids to ask, default 1..127.

    Returns
    -------
    list of ScannedNode
        The nodes that answered, by node id.

    Raises
    ------
    BusError
        Sending or receiving failed.
    """
    scanner = _Scanner(bus)
    wanted = sorted(set(nodes))
    for node in wanted:
        scanner.request(node, 0x1000, 0)
    until = time.monotonic() + ANSWER_WINDOW_S
    device_types: dict[int, int] = {}
    while (msg := scanner.receive(until)) is not None:
        got = scanner.answer(msg, 0x1000, 0)
        if got is not None and got[0] in wanted and got[1] is not None:
            device_types[got[0]] = got[1]
    found: list[ScannedNode] = []
    for node, device_type in sorted(device_types.items()):
        vendor, product, revision = (scanner.read(node, 0x1018, sub) for sub in (1, 2, 3))
        if node not in scanner.heartbeat:
            period_ms = scanner.read(node, 0x1017, 0) or 0
            if 0 < period_ms <= MAX_HEARTBEAT_WAIT_S * 1e3:
                deadline = time.monotonic() + 1.5 * period_ms * 1e-3
                while node not in scanner.heartbeat and time.monotonic() < deadline:
                    scanner.receive(deadline)
        profile = None
        if vendor is not None and product is not None:
            profile = match_profile(vendor, product, device_type)
        found.append(
            ScannedNode(
                node=node,
                vendor_id=vendor,
                product_code=product,
                revision=revision,
                device_type=device_type,
                nmt_state=scanner.heartbeat.get(node, NO_HEARTBEAT),
                profile=profile,
            )
        )
    return found
