"""Several virtual drives on one bus connection (the hub of ``sim --node 1,2,3``)."""

from __future__ import annotations

import struct
import time
import uuid
from pathlib import Path

import can
import canopen
import pytest

from drivers.scan import scan_bus
from drivers.virtual.hub import BusHub
from drivers.virtual.node import EDS_PATH, VirtualDrive
from tuner.cli.sim import _state_file_of


def test_three_drives_on_one_connection_answer_each_for_itself() -> None:
    channel = f"hub-{uuid.uuid4().hex}"
    node_side = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    hub = BusHub(node_side)
    drives = [VirtualDrive(hub.tap(), node_id=n) for n in (1, 2, 3)]
    network = canopen.Network(host_bus)
    try:
        for drive in drives:
            drive.start()
        hub.start()
        assert [n.node for n in scan_bus(host_bus)] == [1, 2, 3]
        network.connect()
        nodes = {n: canopen.RemoteNode(n, str(EDS_PATH)) for n in (1, 2, 3)}
        for node in nodes.values():
            network.add_node(node)
        # Each drive its own state: a gain written into node 2 is node 2's alone.
        nodes[2].sdo.download(0x2000, 1, struct.pack("<f", 0.25))
        kp = {n: struct.unpack("<f", node.sdo.upload(0x2000, 1))[0] for n, node in nodes.items()}
        assert kp == {1: 0.5, 2: 0.25, 3: 0.5}
        # A SYNC reaches every node through the hub: each simulates its own plant.
        before = [d.sync_count for d in drives]
        for _ in range(5):
            network.sync.transmit()
        deadline = time.monotonic() + 5.0
        while any(d.sync_count < b + 5 for d, b in zip(drives, before, strict=True)):
            assert time.monotonic() < deadline, [d.sync_count for d in drives]
            time.sleep(0.02)
    finally:
        network.disconnect()
        for drive in drives:
            drive.stop()
        hub.stop()
        node_side.shutdown()


def test_a_failing_bus_under_the_hub_faults_every_drive() -> None:
    channel = f"hub-{uuid.uuid4().hex}"
    node_side = can.Bus(interface="virtual", channel=channel)
    hub = BusHub(node_side)
    drives = [VirtualDrive(hub.tap(), node_id=n) for n in (4, 5)]
    try:
        for drive in drives:
            drive.start()
        hub.start()
        node_side.shutdown()  # the connection goes away under the nodes
        deadline = time.monotonic() + 5.0
        while any(d.bus_error is None for d in drives) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(d.bus_error is not None for d in drives)
    finally:
        for drive in drives:
            drive.stop()
        hub.stop()


@pytest.mark.parametrize(
    ("several", "expected"), [(False, "flash.json"), (True, "flash.node7.json")]
)
def test_each_node_of_several_keeps_its_own_state_file(several: bool, expected: str) -> None:
    assert _state_file_of(Path("/x/flash.json"), 7, several) == Path("/x") / expected
    assert _state_file_of(None, 7, several) is None
