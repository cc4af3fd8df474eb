"""What SocketCAN needs that the virtual and remote buses hid, checked without kernel CAN.

The interface checks read a sysfs tree (a fake one here) and iproute2's JSON; the
receive filters and the bus-off watch run on python-can's virtual bus. The same
code runs for real on vcan0 in the VM (tests/vm/vcan-e2e.sh).
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import can
import pytest

from drivers.bus import check_socketcan, grow_receive_buffer, open_bus, parse_ip_link
from drivers.cia402.connect import CAN_ERR_BUSOFF, node_filters
from drivers.errors import BusError, DriveError
from tests.drivers.conftest import owned_sim

ARPHRD_CAN = 280


def _fake_interface(sysfs: Path, name: str, *, up: bool, arphrd: int = ARPHRD_CAN) -> None:
    dev = sysfs / name
    dev.mkdir(parents=True)
    (dev / "type").write_text(f"{arphrd}\n")
    (dev / "flags").write_text("0x1c1\n" if up else "0x80\n")


def test_missing_interface_names_how_to_create_it(tmp_path: Path) -> None:
    with pytest.raises(BusError, match=r"no SocketCAN interface 'vcan7'.*ip link add dev vcan7"):
        check_socketcan("vcan7", None, sysfs=tmp_path)


def test_interface_that_is_down_is_refused_with_the_command_to_raise_it(tmp_path: Path) -> None:
    _fake_interface(tmp_path, "can0", up=False)
    with pytest.raises(
        BusError, match=r"can0 is down: ip link set can0 type can bitrate 500000 && ip link set"
    ):
        check_socketcan("can0", 500000, sysfs=tmp_path)


def test_a_network_interface_that_is_not_can_is_refused(tmp_path: Path) -> None:
    _fake_interface(tmp_path, "eth0", up=True, arphrd=1)
    with pytest.raises(BusError, match="'eth0' is not a CAN interface"):
        check_socketcan("eth0", None, sysfs=tmp_path)


def test_an_up_interface_passes(tmp_path: Path) -> None:
    _fake_interface(tmp_path, "vcan0", up=True)
    check_socketcan("vcan0", None, sysfs=tmp_path)  # vcan: no bit rate to compare


def _ip_json(kind: str, **info_data: object) -> str:
    return json.dumps([{"ifname": "can0", "linkinfo": {"info_kind": kind, "info_data": info_data}}])


def test_ip_link_bitrate_and_state_are_read() -> None:
    out = _ip_json("can", state="BUS-OFF", bittiming={"bitrate": 250000, "sample_point": "0.875"})
    assert parse_ip_link(out) == (250000, "BUS-OFF")
    assert parse_ip_link(_ip_json("vcan")) == (None, None)
    with pytest.raises(ValueError):
        parse_ip_link("[]")


def test_receive_filters_pass_only_this_nodes_link() -> None:
    channel = "filters-test"
    sender = can.Bus(interface="virtual", channel=channel)
    host = open_bus("virtual", channel, None, can_filters=node_filters(4))
    try:
        ids = [0x000, 0x080, 0x084, 0x184, 0x204, 0x584, 0x604, 0x704, 0x77F, 0x083, 0x185, 0x703]
        for can_id in ids:
            sender.send(can.Message(arbitration_id=can_id, data=b"\x01", is_extended_id=False))
        sender.send(can.Message(arbitration_id=0x184, data=b"\x02", is_extended_id=True))
        got = []
        while (msg := host.recv(0.2)) is not None:
            got.append((msg.arbitration_id, msg.is_extended_id))
    finally:
        host.shutdown()
        sender.shutdown()
    # other nodes' frames (3, 5) and extended ids stay out; the host's heartbeat (127) is in
    kept = (0x000, 0x080, 0x084, 0x184, 0x204, 0x584, 0x604, 0x704, 0x77F)
    assert got == [(i, False) for i in kept]


@pytest.mark.parametrize("own_echo", [False, True], ids=["plain", "own-echo"])
def test_bus_off_error_frame_turns_a_silent_drive_into_a_bus_error(
    tmp_path: Path, own_echo: bool
) -> None:
    # own-echo: one listener records the frames, watches for bus-off and feeds canopen
    # (drivers/cia402/connect.py), as on SocketCAN.
    recorded: list[can.Message] = []
    recorder = can.BufferedReader()
    with (
        pytest.raises(BusError, match=r"went bus-off on .*: "),
        owned_sim(tmp_path, node=3, own_echo=own_echo, listeners=(recorder,)) as (
            drive,
            virtual,
        ),
    ):
        assert drive.identity.device_type & 0xFFFF == 402
        channel = drive.network.bus.channel_info.removeprefix("Virtual bus channel ")  # type: ignore[union-attr]
        controller = can.Bus(interface="virtual", channel=channel)
        try:
            error = can.Message(
                arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8), dlc=8
            )
            controller.send(error)
            time.sleep(0.2)
        finally:
            controller.shutdown()
        virtual.stop()  # nothing answers any more, as after a real bus-off
        while (msg := recorder.get_message(0.0)) is not None:
            recorded.append(msg)
        assert any(m.is_error_frame for m in recorded)
        assert any(m.arbitration_id == 0x583 and m.is_rx for m in recorded)  # SDO answers
        assert any(m.arbitration_id == 0x603 and not m.is_rx for m in recorded)  # requests
        drive.read("cycle_period_s")


def test_without_bus_off_a_silent_drive_stays_a_drive_error(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=3) as (drive, virtual):
        virtual.stop()
        with pytest.raises(DriveError) as info:
            drive.read("cycle_period_s")
    assert not isinstance(info.value, BusError)


def test_receive_buffer_is_grown_on_a_socket_bus() -> None:
    class SocketBus:  # the attribute python-can's SocketcanBus has
        def __init__(self) -> None:
            self.socket, self.peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)

    bus = SocketBus()
    try:
        before = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = grow_receive_buffer(bus, 4 * 1024 * 1024)  # type: ignore[arg-type]
        assert granted > before
        assert granted == bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    finally:
        bus.socket.close()
        bus.peer.close()
