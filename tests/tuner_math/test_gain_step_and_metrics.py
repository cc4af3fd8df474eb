"""The gain multiplier tune sets, and load-step metrics that mean something."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tuner.design.compensators import FirCompensator, design_notch
from tuner.design.gains import largest_gain_multiplier
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import drift_range, margins
from tuner.design.metrics import step_metrics

from .conftest import PAPER, STIFF

T = 125e-6


def test_gains_that_pass_are_never_lowered_even_when_tiny_gains_fail() -> None:
    # Load-side sensor, delivered gains G 0.007 with a slow PI zero (Ki/Kp = 2 /s):
    # much lower gains lose their phase margin too, which used to end the scan there
    # (x0.026 "possible" for a loop that passes with room).
    loop = LoopStructure(feedback="load")
    gains = SpeedGains(kp=0.01, ki=0.02)
    fir = FirCompensator(delay_s=24.1 * T, delay_samples=24.1, sample_period_s=T)
    assert margins(PAPER, loop, gains, fir).meets(8.0, 45.0)
    f0 = PAPER.resonance_hz
    k = largest_gain_multiplier(PAPER, loop, gains, fir, 9.0, 48.0, (0.95 * f0, 1.05 * f0))
    assert k > 10.0
    assert margins(PAPER, loop, gains.scaled(k), fir).meets(9.0, 48.0)
    assert not margins(PAPER, loop, gains.scaled(1.1 * k), fir).meets(9.0, 48.0) or (
        drift_range(PAPER, loop, gains.scaled(1.1 * k), fir, 9.0, 48.0).margins[0] > -0.05
    )


def test_gains_that_miss_the_drift_allowance_get_the_largest_lower_multiplier() -> None:
    loop = LoopStructure()
    gains = SpeedGains(kp=0.4, ki=4.0)
    notch = design_notch(STIFF, loop)
    f0 = STIFF.resonance_hz
    assert not drift_range(STIFF, loop, gains, notch, 8.0, 45.0).covers(0.05)
    k = largest_gain_multiplier(STIFF, loop, gains, notch, 9.0, 48.0, (0.95 * f0, 1.05 * f0))
    assert 0.5 < k < 1.0
    assert drift_range(STIFF, loop, gains.scaled(k), notch, 8.0, 45.0).covers(0.05)


def _second_order(n: int, i_step: int, wn: float, zeta: float, final: float) -> np.ndarray:
    t = np.arange(n - i_step) * T
    wd = wn * math.sqrt(1 - zeta * zeta)
    env = np.exp(-zeta * wn * t)
    y = final * (1 - env * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta * zeta) * np.sin(wd * t)))
    return np.concatenate([np.zeros(i_step), y])


def test_a_speed_step_has_its_overshoot_and_settling_time() -> None:
    zeta, wn = 0.4, 2 * math.pi * 40.0
    y = _second_order(8000, 1000, wn, zeta, 10.5)
    m = step_metrics(y, T, 1000, 10.5, 157.6)
    assert m.overshoot == pytest.approx(
        math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)), rel=0.02
    )
    # 5 % band of a second-order step: about 3 / (zeta wn), within the averaging window.
    assert m.recovery_s == pytest.approx(3.0 / (zeta * wn), rel=0.35)


def test_a_load_step_reports_the_dip_and_recovery_never_a_ratio_to_a_tiny_change() -> None:
    # The speed dips by 1.7 rad/s and the PI loop brings it back: net change ~0.
    i_step, n = 1000, 5000
    t = np.arange(n - i_step) * T
    tau = 0.02
    dip = -1.7 * (t / tau) * np.exp(1 - t / tau)
    y = 15.0 + np.concatenate([np.zeros(i_step), dip])
    m = step_metrics(y, T, i_step, 0.57, 157.6, kind="load")
    assert math.isnan(m.overshoot)
    assert m.peak_deviation == pytest.approx(1.7, rel=0.01)
    # Back within 10 % of the dip: (t/tau) e^(1 - t/tau) = 0.1 at t = 4.9 tau.
    assert m.recovery_s == pytest.approx(4.9 * tau, rel=0.1)
    # A load step that never recovers within the capture says so.
    ramp = 15.0 - np.concatenate([np.zeros(i_step), np.linspace(0, 3, n - i_step)])
    assert math.isnan(step_metrics(ramp, T, i_step, 0.57, 157.6, kind="load").recovery_s)


def test_a_speed_that_does_not_follow_the_step_has_no_overshoot_ratio() -> None:
    y = 15.0 + 0.05 * np.random.default_rng(1).standard_normal(4000)
    m = step_metrics(y, T, 1000, 10.5, 157.6)
    assert math.isnan(m.overshoot)


def _belt_step(period_s: float, ring_rad_s: float) -> tuple[np.ndarray, int]:
    """A speed step (10.5 rad/s) of a 6 Hz loop with a 40 Hz mode ringing from 60 ms on.

    The slow loop's edge lasts tens of ms; the ring (zeta 0.02) is the residual.
    """
    t = np.arange(round(1.5 / period_s)) * period_s
    i_step = round(0.5 / period_s)
    ts = np.clip(t - t[i_step], 0.0, None)
    wn, zeta = 2 * math.pi * 6.0, 0.7
    wd = wn * math.sqrt(1 - zeta**2)
    edge = 1 - np.exp(-zeta * wn * ts) * (np.cos(wd * ts) + zeta * wn / wd * np.sin(wd * ts))
    w = 2 * math.pi * 40.0
    tr = np.clip(ts - 0.06, 0.0, None)
    ring = ring_rad_s * np.exp(-0.02 * w * tr) * np.sin(w * tr) * (ts > 0.06)
    # The loop's steepest part: a fast edge (a first-order 2 ms lag) on top.
    fast = 1 - np.exp(-ts / 0.002)
    return 5.0 + 10.5 * (0.5 * edge + 0.5 * fast) * (ts > 0) + ring, i_step


@pytest.mark.parametrize("ring_rad_s", [0.0, 0.5])
def test_the_residual_oscillation_does_not_depend_on_the_capture_rate(ring_rad_s: float) -> None:
    # A 40 Hz mode after a step read every 1 ms and every 6 ms (a slow SYNC): the
    # residual is the ring's, not the step's edge weighed by the sampling.
    residual = {}
    for period_s in (1e-3, 6e-3):
        y, i_step = _belt_step(period_s, ring_rad_s)
        residual[period_s] = step_metrics(y, period_s, i_step, 10.5, 40.0).residual_oscillation
    assert residual[6e-3] == pytest.approx(residual[1e-3], abs=0.004)
    if ring_rad_s == 0.0:
        assert residual[1e-3] < 0.005
    else:  # the ring's amplitude over the window, relative to the step: a few per cent
        assert 0.02 < residual[1e-3] < 0.05
