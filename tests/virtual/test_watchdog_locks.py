"""The heartbeat watchdog of the in-process virtual drive cannot deadlock the host.

On the --sim link a frame is handled in the sender's thread under the bus's delivery
lock, and a received RPDO takes the node's lock. The watchdog, on a missed heartbeat,
took the node's lock and then sent its EMCY, which needs the delivery lock: a host
thread sending an RPDO at that moment waited for the node, the watchdog for the bus,
forever (a ``tune --sim`` seen hung for minutes on a loaded machine).
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import can

from drivers.bus import InProcessBus
from drivers.virtual.node import VirtualDrive
from drivers.virtual.plant import default_plant

HOST_ID = 0x7F


def test_a_missed_heartbeat_trips_while_the_host_holds_the_bus(tmp_path: Path) -> None:
    node_bus, host_bus = InProcessBus.pair("watchdog-locks")
    heard: list[can.Message] = []
    host_bus._receivers = [heard.append]
    drive = VirtualDrive(node_bus, plant=default_plant(), state_file=tmp_path / "state.json")
    drive.start()
    try:
        # The host's heartbeat watched for 100 ms (0x1016:1), one beat, then none.
        drive.local.sdo.download(0x1016, 1, struct.pack("<I", HOST_ID << 16 | 100))
        host_bus.send(
            can.Message(arbitration_id=0x700 + HOST_ID, data=b"\x05", is_extended_id=False)
        )
        # A host thread in the middle of a send: it holds the delivery lock and is about
        # to need the node's lock (as an RPDO's handler does).
        with host_bus._lock:
            time.sleep(0.5)  # the watch time passes: the watchdog trips now
            got_node = drive._lock.acquire(timeout=5.0)
            if got_node:
                drive._lock.release()
        assert got_node, "the watchdog kept the node's lock while it waited for the bus"
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not any(m.arbitration_id == 0x81 for m in heard):
            time.sleep(0.01)
        emcy = [m for m in heard if m.arbitration_id == 0x81]
        assert emcy and struct.unpack_from("<H", emcy[0].data)[0] == 0x8130
        assert drive.state.name == "FAULT"
    finally:
        drive.stop()
        node_bus.shutdown()
        host_bus.shutdown()
