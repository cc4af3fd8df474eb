"""``servotune scan``: every node that answers 0x1000, its 0x1018 and the matched profile."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import can
import pytest

from drivers.scan import NO_HEARTBEAT, scan_bus
from drivers.virtual.node import VirtualDrive
from tests.commissioning.conftest import CliRunner


@pytest.fixture
def channel() -> Iterator[str]:
    yield f"scan-{uuid.uuid4().hex}"


def test_scan_finds_virtual_drives_with_identity_profile_and_heartbeat_state(
    channel: str,
) -> None:
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    drives = [VirtualDrive(buses[0], node_id=7), VirtualDrive(buses[1], node_id=3)]
    try:
        for drive in drives:
            drive.start()
        buses.append(can.Bus(interface="virtual", channel=channel))  # after the boot-ups
        # Node 7 produces a heartbeat (as a drive configured for one does): its NMT state shows.
        drives[0].local.nmt.start_heartbeat(100)
        found = scan_bus(buses[2])
    finally:
        for drive in drives:
            drive.stop()
        for bus in buses:
            bus.shutdown()
    assert [n.node for n in found] == [3, 7]
    for n in found:
        assert (n.vendor_id, n.product_code, n.revision) == (0, 0x5354, 0x00010000)
        assert n.device_type == 0x00020192 and n.profile == "virtual"
    assert found[0].nmt_state == NO_HEARTBEAT
    assert found[1].nmt_state == "PRE-OPERATIONAL"
    assert set(found[0].as_dict()) == {
        "node",
        "vendor_id",
        "product_code",
        "revision",
        "device_type",
        "nmt_state",
        "profile",
    }


def test_an_empty_bus_is_scanned_in_under_a_second(channel: str) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        start = time.monotonic()
        assert scan_bus(bus) == []
        assert time.monotonic() - start < 1.0
    finally:
        bus.shutdown()


def test_scan_command_on_an_empty_bus_says_so_in_one_line_exit_3(
    channel: str, cli: CliRunner
) -> None:
    out = cli("scan", "-i", "virtual", "-c", channel, with_archive=False)
    assert out.code == 3
    assert out.err.startswith("error: no node answered on interface=virtual")
    assert out.err.count("\n") == 1 and out.out == ""


def test_scan_command_prints_a_table_and_json(channel: str, cli: CliRunner) -> None:
    node_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with VirtualDrive(node_bus, node_id=12):
            table = cli("scan", "-i", "virtual", "-c", channel, with_archive=False)
            as_json = cli("scan", "-i", "virtual", "-c", channel, "--json", with_archive=False)
    finally:
        node_bus.shutdown()
    assert table.code == 0, table.err
    header, row = table.out.splitlines()[:2]
    assert header.split()[:2] == ["node", "vendor"]
    assert row.split()[:5] == ["12", "0x00000000", "0x00005354", "0x00010000", "0x00020192"]
    assert row.split()[-1] == "virtual"
    assert as_json.code == 0
    (obj,) = as_json.json()
    assert obj["node"] == 12 and obj["profile"] == "virtual" and obj["product_code"] == 0x5354
