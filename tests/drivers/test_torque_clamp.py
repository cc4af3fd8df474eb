"""``SafetyLimits.torque_nm`` bounds the torque demand: 0x6072 set, checked, restored."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.cia402.experiment import DEFAULT_TORQUE_FRACTION, SafetyLimits
from drivers.errors import ExperimentError, SafetyAbortError

from .conftest import owned_sim

#: A speed step of 10 rad/s at Kp 0.5 N m s/rad asks for about 5 N m.
STEP = np.concatenate([np.zeros(50), np.full(400, 10.0)])


def test_the_clamp_bounds_the_torque_demand_and_is_restored(tmp_path: Path) -> None:
    with owned_sim(tmp_path) as (drive, _virtual):
        before = drive.read("max_torque_nm")
        with drive.experiment("velocity", SafetyLimits(torque_nm=0.6)) as ex:
            assert drive.read("max_torque_nm") == pytest.approx(0.6, abs=6e-3)
            cap = ex.run(target_velocity_rad_s=STEP)
        peak = float(np.max(np.abs(cap.torque_demand_nm)))
        # The loop asked for more and the drive held it at the clamp.
        assert 0.55 <= peak <= 0.6 * 1.02 + 0.012
        assert drive.read("max_torque_nm") == pytest.approx(before)
        # Without the clamp the same step asks for several N m (the test can fail).
        with drive.experiment("velocity", SafetyLimits(torque_nm=20.0)) as ex:
            ex.run(target_velocity_rad_s=0.0, n_cycles=800)  # come to rest at zero
            wide = ex.run(target_velocity_rad_s=STEP)
        assert float(np.max(np.abs(wide.torque_demand_nm))) > 2.0


def test_the_clamp_is_restored_when_the_experiment_fails(tmp_path: Path) -> None:
    with owned_sim(tmp_path) as (drive, _virtual):
        before = drive.read("max_torque_nm")
        with (
            pytest.raises(RuntimeError, match="boom"),
            drive.experiment("velocity", SafetyLimits(torque_nm=0.5)),
        ):
            raise RuntimeError("boom")
        assert drive.read("max_torque_nm") == pytest.approx(before)
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_the_default_clamp_is_a_fraction_of_rated_torque(tmp_path: Path) -> None:
    with owned_sim(tmp_path) as (drive, _virtual):
        with drive.experiment("velocity") as ex:
            set_nm = drive.read("max_torque_nm")
            assert ex.torque_limit_nm == pytest.approx(DEFAULT_TORQUE_FRACTION * 5.7)
        assert set_nm == pytest.approx(DEFAULT_TORQUE_FRACTION * 5.7, abs=6e-3)


def test_a_drive_that_ignores_its_max_torque_is_stopped_by_the_host(tmp_path: Path) -> None:
    with owned_sim(tmp_path) as (drive, virtual):
        with (
            pytest.raises(SafetyAbortError, match=r"torque demand .* above .*clamp of 0\.6 N m"),
            drive.experiment("velocity", SafetyLimits(torque_nm=0.6)) as ex,
        ):
            virtual.fw.max_torque_nm = 24.0  # firmware that does not hold 0x6072
            ex.run(target_velocity_rad_s=STEP)
        assert drive.cia402_state == "SWITCH ON DISABLED"


def test_a_drive_that_does_not_take_the_clamp_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with owned_sim(tmp_path) as (drive, _virtual):
        real = drive.write

        def write(name: str, value: float) -> None:
            real(name, 10.0 if name == "max_torque_nm" and value < 5.0 else value)

        monkeypatch.setattr(drive, "write", write)
        with (
            pytest.raises(ExperimentError, match=r"did not take the torque clamp"),
            drive.experiment("velocity", SafetyLimits(torque_nm=0.6)),
        ):
            pass
        assert drive.cia402_state == "SWITCH ON DISABLED"
