"""Issue 10: a speed loop delivered at 0.8x its stability limit hides no resonance.

At such gains the loop suppresses the torque at the resonance (the sensitivity has
a deep notch there), so the Welch plant estimate loses its coherence on the peak; the
closed-loop record fit must still find the mode. The truth is computed here from the
plant's parameters by the textbook formula, independently of the code under test.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from identification.excitation import prbs
from identification.frf import closed_loop_frf
from identification.identify import identify
from identification.resonance import closed_loop_inertia, rigid_body_inertia
from identification.twomass import SpeedLoop, TwoMassParams
from tests.identification.plant_sim import plant, simulate
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import max_stable_gain_multiplier

DT = 1e-3
LAG = 2000.0


def near_limit_gains(params, fraction: float) -> tuple[float, float]:
    """(Kp, Ki) at ``fraction`` of the loop's stability limit (PI corner at 1/10 of 10 Hz)."""
    j = params.jm + params.jl
    base = SpeedGains(kp=j * 2 * math.pi * 10.0, ki=j * 2 * math.pi * 10.0 * 2 * math.pi)
    k = max_stable_gain_multiplier(params, LoopStructure(), base)
    gains = base.scaled(fraction * k)
    return gains.kp, gains.ki


def true_resonance_hz(jm: float, jl: float, ks: float) -> float:
    return math.sqrt(ks * (jm + jl) / (jm * jl)) / (2.0 * math.pi)


def near_limit_capture(params: TwoMassParams, kp: float, ki: float) -> Any:
    """The closed-loop PRBS capture both tests read: 4 s at 0.3 N m."""
    # A good encoder: at Kp near the limit a coarse one swamps the torque with its noise.
    return simulate(
        params,
        prbs(0.3, DT, 4.0, seed=2).samples,
        gains=(kp, ki),
        seed=4,
        quantum_rad_s=0.01,
        noise_rad_s=0.005,
    )


@pytest.mark.parametrize(
    ("resonance_hz", "zeta", "ratio"),
    [
        (80.0, 0.01, 1.4),
        (230.0, 0.005, 2.0),
        # No Welch peak (the loop suppresses the torque at the mode) and S_dy / S_du reads
        # J 2x high: J from d->y through the known loop, the search tied to the notch.
        (35.0, 0.02, 1.2),
    ],
)
def test_gains_at_0_8_of_the_limit_give_the_resonance_within_half_a_percent(
    resonance_hz: float, zeta: float, ratio: float
) -> None:
    params = plant(resonance_hz, zeta, ratio)
    kp, ki = near_limit_gains(params, 0.8)
    cap = near_limit_capture(params, kp, ki)
    result = identify(
        cap.torque_nm[:, 0],
        cap.speed_rad_s[:, 0],
        DT,
        injected_nm=cap.injected_nm[:, 0],
        speed_loop=SpeedLoop(kp, ki),
        lag_pole_rad_s=LAG,
    )
    truth = true_resonance_hz(params.jm, params.jl, params.ks)
    assert result.resonance_hz == pytest.approx(truth, rel=0.005)
    lo, hi = result.resonance_ci_hz
    assert lo <= result.resonance_hz <= hi


def test_inertia_of_a_stiff_loop_comes_from_the_injected_torque_not_the_sampled_demand() -> None:
    # Kp / J * T_sync is about 1.8 here: the PI cancels most of each injected step
    # within one SYNC, which the torque demand sampled once per SYNC does not show.
    params = plant(35.0, 0.02, 1.2)
    kp, ki = near_limit_gains(params, 0.8)
    cap = near_limit_capture(params, kp, ki)
    both = closed_loop_frf(cap.injected_nm[:, 0], cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT)
    rigid_band = (2.0, 14.0)  # below half the antiresonance (29 Hz)
    from_demand = rigid_body_inertia(both.plant, band_hz=rigid_band)
    assert both.speed_per_injected is not None
    from_loop = closed_loop_inertia(
        both.speed_per_injected,
        SpeedLoop(kp, ki),
        band_hz=rigid_band,
        initial_j=from_demand,
        lag_pole_rad_s=LAG,
    )
    assert from_demand > 1.5 * params.j_total  # what the plant estimate reads
    assert from_loop == pytest.approx(params.j_total, rel=0.1)
