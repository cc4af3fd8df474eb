"""Issue 10: coming to rest is judged on a window of samples, and said when it fails."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import drivers.cia402.experiment as experiment
from drivers.cia402.experiment import SafetyLimits, brake_to_rest, judge_rest
from drivers.errors import ExperimentError

from .conftest import owned_sim


def test_a_ring_is_told_from_a_drift() -> None:
    # 0.5 s at 1 kHz of a 14.3 Hz ring of +-10 rad/s (7.15 periods) on a 0.4 rad/s drift.
    t = np.arange(500) * 1e-3
    speed = 0.4 + 10.0 * np.sin(2.0 * math.pi * 14.3 * t + 0.7)
    verdict = judge_rest(speed, 1e-3)
    assert abs(verdict.drift_rad_s - 0.4) < 0.05
    assert verdict.ring_hz == pytest.approx(14.3, rel=0.01)
    assert verdict.ring_rad_s == pytest.approx(10.0, rel=0.05)
    # One read lands anywhere on the ring, and the plain mean is off by far more.
    assert abs(float(np.mean(speed)) - 0.4) > 0.1
    assert abs(speed[-1]) > 3.0


def test_a_coasting_axis_is_braked_and_may_be_enabled_again(tmp_path: Path) -> None:
    with owned_sim(tmp_path) as (drive, _):
        drive.write("speed_kp", 0.001)  # the quick stop hardly brakes: the axis coasts
        drive.write("speed_ki", 0.0)
        with drive.experiment("velocity", SafetyLimits(torque_nm=0.5)) as ex:
            ex.run(torque_offset_nm=0.5, n_cycles=100)
        assert abs(drive.read("speed_rad_s")) > 10.0  # refused "not at rest" as it is
        drift = brake_to_rest(drive, SafetyLimits(), 0.5)
        assert abs(drift) <= 1.5
        with drive.experiment("velocity") as ex:  # no longer refused as coasting
            ex.run(n_cycles=10)


def test_an_axis_it_cannot_stop_is_said_with_how_it_moves(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(experiment, "BRAKE_MAX_S", 1.0)
    with owned_sim(tmp_path) as (drive, _):
        drive.write("speed_kp", 0.001)
        drive.write("speed_ki", 0.0)
        with drive.experiment("velocity", SafetyLimits(torque_nm=0.5)) as ex:
            ex.run(torque_offset_nm=0.5, n_cycles=100)
        with pytest.raises(ExperimentError, match=r"could not bring the axis .* drifts at"):
            brake_to_rest(drive, SafetyLimits(), 1e-4)  # far too little torque
        assert drive.cia402_state == "SWITCH ON DISABLED"
        assert drive.rest_verdict is None
