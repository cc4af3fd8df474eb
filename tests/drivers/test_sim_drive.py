"""The drive link against the virtual drive in the same process (lockstep)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cia402 import open_drive
from drivers.cia402.experiment import SafetyLimits
from drivers.errors import (
    DriveFaultError,
    DriveStateUnknownError,
    ProfileError,
    SafetyAbortError,
    SdoError,
)
from drivers.profile import load_profile

from .conftest import Recorder, owned_sim

NODE = 3


def test_connect_reads_identity_and_drive_loop() -> None:
    with open_drive(sim=True, node=NODE) as drive:
        assert drive.identity.device_type & 0xFFFF == 402
        assert drive.identity.product_code is not None
        assert drive.nmt_state == "PRE-OPERATIONAL"
        assert drive.cia402_state == "SWITCH ON DISABLED"
        assert drive.rated_torque_nm == pytest.approx(5.7)
        assert drive.sample_period_s == pytest.approx(1e-3)
        loop = drive.loop
        assert loop.control_period_s == pytest.approx(125e-6)
        assert loop.current_loop_pole_rad_s == pytest.approx(2000.0)
        assert loop.fir_realisation == "interpolated"


def test_state_machine_round_trips() -> None:
    with open_drive(sim=True, node=NODE) as drive:
        for mode, display in (("velocity", "velocity"), ("torque", "torque")):
            drive.enable(mode)
            assert drive.cia402_state == "OPERATION ENABLED"
            assert display in drive.mode
            drive.disable()
            assert drive.cia402_state == "SWITCH ON DISABLED"
        drive.enable("velocity")
        drive.quick_stop()
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_parameters_by_name_with_scaling(recorder: Recorder) -> None:
    with open_drive(sim=True, node=NODE, listeners=[recorder]) as drive:
        drive.write("speed_kp", 0.8)
        drive.write("fir_delay_s", 3.2e-3)
        drive.write("max_torque_nm", 2.85)  # per mille of 5.7 N m: raw 500
        got = drive.read_many(["speed_kp", "fir_delay_s", "max_torque_nm"])
        assert got["speed_kp"] == pytest.approx(0.8, rel=1e-6)
        assert got["fir_delay_s"] == pytest.approx(3.2e-3, rel=1e-6)
        assert got["max_torque_nm"] == pytest.approx(2.85)
        assert drive.read_raw("max_torque_nm") == 500
        # Both directions were handed to the listener.
        assert recorder.sent(0x600 + NODE) and recorder.received(0x580 + NODE)


def test_range_and_name_refusals_send_nothing(recorder: Recorder) -> None:
    with open_drive(sim=True, node=NODE, listeners=[recorder]) as drive:
        before = len(recorder.sent(0x600 + NODE))
        with pytest.raises(ProfileError, match=r"speed_kp = 50 .* outside the allowed range"):
            drive.write("speed_kp", 50.0)
        with pytest.raises(ProfileError, match="read-only"):
            drive.write("control_period_s", 1e-4)
        with pytest.raises(ProfileError, match="no object for 'no_such_gain'"):
            drive.read("no_such_gain")
        with pytest.raises(ProfileError, match="fit I16"):
            drive.write("torque_offset_nm", 500.0)  # 87719 per mille
        assert len(recorder.sent(0x600 + NODE)) == before


def test_sdo_abort_carries_code_and_meaning() -> None:
    profile = load_profile("virtual")
    statusword = profile.parameter("statusword")
    writable = dataclasses.replace(statusword, name="sw_rw", access="rw")
    with (
        open_drive(sim=True, node=NODE, profile=profile.with_parameter(writable)) as drive,
        pytest.raises(SdoError, match=r"0x06010002 \(attempt to write a read only") as info,
    ):
        drive.write("sw_rw", 6)
    assert info.value.abort_code == 0x06010002


def test_generic_profile_names_missing_compensator_objects() -> None:
    with open_drive(sim=True, node=NODE, profile="generic-cia402") as drive:
        assert drive.read("speed_rad_s") == 0.0
        with pytest.raises(ProfileError, match="lacks the objects for fir_delay_s, compensator"):
            drive.read_many(["fir_delay_s", "compensator_type"])


def test_2000_cycle_experiment_without_lost_cycles() -> None:
    rng = np.random.default_rng(7)
    offset = rng.normal(0.0, 0.3, 2000)
    with open_drive(sim=True, node=NODE) as drive:
        seen: list[int] = []
        with drive.experiment("velocity", SafetyLimits(torque_nm=0.5)) as ex:
            cap = ex.run(
                target_velocity_rad_s=np.full(2000, 5.0),
                torque_offset_nm=offset,
                progress=lambda done, total: seen.append(done),
            )
        assert drive.cia402_state == "SWITCH ON DISABLED"
    assert len(cap) == 2000 and cap.lost_count == 0
    assert cap.sample_period_s == pytest.approx(1e-3)
    np.testing.assert_allclose(cap.torque_offset_nm, np.clip(offset, -0.5, 0.5))
    # The speed loop follows the 5 rad/s target; position integrates it.
    assert np.mean(cap.speed_rad_s[1000:]) == pytest.approx(5.0, abs=0.2)
    assert cap.position_rad is not None and cap.position_rad[-1] == pytest.approx(
        np.sum(cap.speed_rad_s) * 1e-3, rel=0.05
    )
    assert cap.load_speed_rad_s is not None
    assert np.all(cap.statusword & 0x6F == 0x27)
    assert seen[-1] == 2000


def test_dropped_tpdo_is_counted_as_lost(tmp_path: Path) -> None:
    dropped: list[float] = []

    def drop_one(msg: can.Message) -> bool:
        # The 500th statusword TPDO never reaches the host.
        if msg.arbitration_id == 0x180 + NODE:
            dropped.append(msg.timestamp)
            return len(dropped) != 500
        return True

    with (
        owned_sim(tmp_path, node=NODE, host_recv_filter=drop_one) as (drive, _),
        drive.experiment("velocity") as ex,
    ):
        cap = ex.run(target_velocity_rad_s=1.0, n_cycles=1000)
    assert cap.lost_count == 1
    (k,) = np.flatnonzero(cap.lost)
    assert np.isnan(cap.speed_rad_s[k]) and cap.statusword[k] == 0
    assert not np.isnan(cap.speed_rad_s[k + 1])


def test_overspeed_trip_ends_in_fault_with_the_emcy_text() -> None:
    with open_drive(sim=True, node=NODE) as drive:
        drive.write("max_speed_rad_s", 3.0)
        with (
            pytest.raises(DriveFaultError, match=r"0x8400 \(velocity speed controller"),
            drive.experiment("velocity") as ex,
        ):
            ex.run(target_velocity_rad_s=10.0, n_cycles=2000)
        assert drive.cia402_state == "FAULT"
        assert drive.faults[-1].code == 0x8400
        drive.fault_reset()
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_speed_window_aborts_with_quick_stop() -> None:
    with open_drive(sim=True, node=NODE) as drive:
        with (
            pytest.raises(SafetyAbortError, match="speed window"),
            drive.experiment("velocity", SafetyLimits(speed_rad_s=5.0)) as ex,
        ):
            ex.run(target_velocity_rad_s=8.0, n_cycles=100)
        assert drive.cia402_state == "SWITCH ON DISABLED"
        with (
            pytest.raises(SafetyAbortError, match=r"speed .* left the window"),
            drive.experiment("torque", SafetyLimits(speed_rad_s=5.0, torque_nm=0.5)) as ex,
        ):
            ex.run(target_torque_nm=0.5, n_cycles=3000)
        assert drive.cia402_state == "SWITCH ON DISABLED"
        assert abs(drive.read("speed_rad_s")) < 2.5  # braked from > 5 rad/s by the quick stop


def test_interrupt_inside_an_experiment_disables_the_drive() -> None:
    def interrupt(done: int, total: int) -> None:
        if done > 300:
            raise KeyboardInterrupt

    with open_drive(sim=True, node=NODE) as drive, pytest.raises(KeyboardInterrupt):
        with drive.experiment("velocity") as ex:
            ex.run(target_velocity_rad_s=5.0, n_cycles=2000, progress=interrupt)
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_host_heartbeat_stopping_makes_the_drive_disable_itself() -> None:
    with open_drive(sim=True, node=NODE) as drive:
        drive.enable("velocity")
        drive.stop_heartbeat(release_drive=False)  # the host "dies"
        deadline = time.monotonic() + 3.0
        while drive.cia402_state != "FAULT" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert drive.cia402_state == "FAULT"
        assert any(f.code == 0x8130 for f in drive.faults)


def test_stored_parameters_survive_a_restart(tmp_path: Path) -> None:
    state = tmp_path / "drive.json"
    with open_drive(sim=True, node=NODE, sim_state_file=state) as drive:
        drive.write("fir_delay_s", 3.0e-3)
        drive.store_parameters()
        assert drive.read_raw("consumer_heartbeat") != 0  # watched again after storing
    # The session's heartbeat settings are not in the drive's "flash".
    stored = json.loads(state.read_text())
    assert int(stored["1016:01"], 16) == 0 and int(stored["1017:00"], 16) == 0
    with open_drive(sim=True, node=NODE, sim_state_file=state) as drive:
        assert drive.read("fir_delay_s") == pytest.approx(3.0e-3)
        drive.stop_heartbeat(release_drive=True)
        assert drive.read_raw("consumer_heartbeat") == 0


def test_a_drive_that_goes_silent_ends_the_experiment_quickly(tmp_path: Path) -> None:
    with owned_sim(tmp_path, node=NODE) as (drive, virtual):

        def vanish(done: int, total: int) -> None:
            if done > 100:
                virtual.stop()

        started = time.monotonic()
        with (
            # The drive's state after the stop is unknown: that is the news, with the cause.
            pytest.raises(
                DriveStateUnknownError,
                match=r"could not confirm the drive is disabled: .* no TPDO from node 3 .* "
                r"drive or bus lost",
            ),
            drive.experiment("velocity") as ex,
        ):
            ex.run(target_velocity_rad_s=1.0, n_cycles=5000, progress=vanish)
        assert time.monotonic() - started < 4.0
