"""Stopping ends in a confirmed state, coasting axes and second masters are refused (issue 16)."""

from __future__ import annotations

import math
import threading
import time
import uuid
from pathlib import Path

import can
import canopen
import pytest

from drivers.cia402 import connect_drive
from drivers.cia402.experiment import SafetyLimits
from drivers.errors import DriveError, LimitsError, SecondMasterError
from drivers.virtual.node import EDS_PATH, VirtualDrive
from tuner.errors import EXIT_USAGE, exit_code_for

from .conftest import owned_sim

NODE = 4


def test_the_stop_removes_the_excitation_before_braking(tmp_path: Path) -> None:
    # A very low loop gain: the speed loop hardly brakes, only the setpoints matter.
    with owned_sim(tmp_path, node=NODE) as (drive, _):
        drive.write("speed_kp", 0.001)
        drive.write("speed_ki", 0.0)
        with drive.experiment("velocity", SafetyLimits(torque_nm=0.5)) as ex:
            cap = ex.run(torque_offset_nm=0.5, n_cycles=100)
        speed_at_end = float(cap.speed_rad_s[-1])
        assert speed_at_end > 20.0  # the excitation did accelerate the axis
        # Before the fix the quick stop kept the 0.5 N m for a second: ~350 rad/s more.
        assert abs(drive.read("speed_rad_s")) <= speed_at_end + 1.0
        assert drive.cia402_state == "SWITCH ON DISABLED"
        for name in ("torque_offset_nm", "target_torque_nm", "target_velocity_rad_s"):
            assert drive.read(name) == 0.0
        assert drive.read("load_torque_nm") == 0.0


def test_an_experiment_on_a_coasting_axis_is_refused(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=NODE) as (drive, _):
        drive.write("speed_kp", 0.001)
        drive.write("speed_ki", 0.0)
        with drive.experiment("velocity", SafetyLimits(torque_nm=0.5)) as ex:
            ex.run(torque_offset_nm=0.5, n_cycles=100)
        # The axis still turns (the virtual time stands still without SYNC).
        with (
            pytest.raises(DriveError, match=r"not at rest \(\d+\.\d rad/s.*not enabled"),
            drive.experiment("velocity"),
        ):
            pass
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_a_second_sdo_client_on_the_node_is_refused(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=NODE) as (drive, virtual):
        channel = virtual.bus.channel_id  # type: ignore[attr-defined]
        other = canopen.Network()
        other.connect(interface="virtual", channel=channel)
        try:
            intruder = other.add_node(NODE, str(EDS_PATH))
            assert intruder.sdo.upload(0x1000, 0)  # the other master reads the device type
            time.sleep(0.1)  # our receive thread has seen its request (and the response)
            with (
                pytest.raises(SecondMasterError, match=r"SDO request 40001000.* COB-ID 0x604"),
                drive.experiment("velocity"),
            ):
                pass
        finally:
            other.disconnect()
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_a_second_nmt_master_is_refused(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=NODE) as (drive, virtual):
        other = canopen.Network()
        other.connect(interface="virtual", channel=virtual.bus.channel_id)  # type: ignore[attr-defined]
        try:
            other.send_message(0x000, bytes([0x80, NODE]))  # NMT pre-operational, not ours
            drive.read("statusword")  # the frame has arrived once an SDO round trip is done
            with (
                pytest.raises(SecondMasterError, match=r"NMT command 8004"),
                drive.experiment("velocity"),
            ):
                pass
        finally:
            other.disconnect()


def test_one_master_alone_is_not_refused(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=NODE) as (drive, _):
        drive.set_nmt("PRE-OPERATIONAL")  # our own NMT commands are not foreign
        with drive.experiment("velocity") as ex:
            cap = ex.run(target_velocity_rad_s=1.0, n_cycles=50)
        assert cap.lost_count == 0


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("speed_rad_s", math.nan),
        ("speed_rad_s", math.inf),
        ("speed_rad_s", 0.0),
        ("speed_rad_s", -5.0),
        ("torque_nm", math.nan),
        ("torque_nm", -1.0),
        ("travel_rad", math.inf),
        ("travel_rad", 0.0),
    ],
)
def test_non_physical_safety_limits_are_input_errors(field: str, value: float) -> None:
    with pytest.raises(
        LimitsError, match=f"safety limit {field} must be a positive finite"
    ) as info:
        SafetyLimits(**{field: value})
    assert exit_code_for(info.value) == EXIT_USAGE


def test_another_heartbeat_consumer_that_is_alive_is_refused(tmp_path: Path) -> None:
    channel = f"test-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    other_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    virtual = VirtualDrive(node_bus, node_id=NODE, state_file=tmp_path / "state.json").start()
    other = canopen.Network(other_bus)
    other.connect()
    stop = threading.Event()

    def beat() -> None:  # the other master's heartbeat, node id 0x50
        while not stop.wait(0.02):
            other.send_message(0x750, b"\x05")

    beating = threading.Thread(target=beat, daemon=True)
    try:
        other.add_node(NODE, str(EDS_PATH)).sdo[0x1016][1].raw = 0x50 << 16 | 500
        beating.start()
        with connect_drive(host_bus, node=NODE, profile="virtual", lockstep=True) as drive:
            time.sleep(0.1)
            with (
                pytest.raises(SecondMasterError, match=r"heartbeat of node 80"),
                drive.experiment("velocity"),
            ):
                pass
    finally:
        stop.set()
        beating.join()
        other.bus = None
        other.disconnect()
        virtual.stop()
        for bus in (other_bus, host_bus, node_bus):
            bus.shutdown()


def _host_leaves(tmp_path: Path, *, disable: bool) -> VirtualDrive:
    """A host enables the drive (and disables it, or not), then leaves; the drive runs on."""
    channel = f"test-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    virtual = VirtualDrive(node_bus, node_id=NODE, state_file=tmp_path / "state.json")
    virtual.start()
    with connect_drive(host_bus, node=NODE, profile="virtual") as drive:
        drive.enable("velocity")
        assert virtual.state.name == "OPERATION_ENABLED"
        if disable:
            drive.disable()
    host_bus.shutdown()
    return virtual


def test_a_drive_left_enabled_keeps_watching_the_host_and_disables_itself(
    tmp_path: Path,
) -> None:
    # A host that leaves without confirming the drive disabled (here: it never disables
    # it; on a slow drive: its SDOs time out) must not switch off the drive's heartbeat
    # watch on its way out, so that the silence after it stops the axis.
    virtual = _host_leaves(tmp_path, disable=False)
    try:
        assert virtual.local.sdo[0x1016][1].raw != 0  # still watched
        deadline = time.monotonic() + 5.0
        while virtual.state.name != "FAULT" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert virtual.state.name == "FAULT"
    finally:
        virtual.stop()


def test_a_drive_confirmed_disabled_is_released(tmp_path: Path) -> None:
    virtual = _host_leaves(tmp_path, disable=True)
    try:
        assert virtual.local.sdo[0x1016][1].raw == 0
        time.sleep(1.5)  # longer than the watch time: nobody watches, nothing trips
        assert virtual.state.name == "SWITCH_ON_DISABLED"
    finally:
        virtual.stop()
