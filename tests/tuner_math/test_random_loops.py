"""Random plants, gains and FIR detuning: the model's stability verdict, and the sign of
the gain margin it reports, against the independent RK4 simulation of the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import margins, max_stable_gain_multiplier

from .simulation import SimPlant, growth_ratio, simulate

T = 125e-6


def _case(seed: int) -> tuple[TwoMassParams, SpeedGains, float]:
    rng = np.random.default_rng(seed)
    f = 10 ** rng.uniform(math.log10(30.0), math.log10(300.0))
    jm = 10 ** rng.uniform(-4.0, -2.5)
    jl = rng.uniform(0.3, 5.0) * jm
    w = 2.0 * math.pi * f
    ks = w * w * jm * jl / (jm + jl)
    zeta = 10 ** rng.uniform(-3.0, -1.5)
    kv = 2.0 * zeta * math.sqrt(ks * jm * jl / (jm + jl))
    model = TwoMassParams(jm, jl, ks, kv)
    n = 1.0 / (2.0 * model.resonance_hz) / T * rng.uniform(0.95, 1.1)  # a detuned FIR
    fir = FirCompensator(delay_s=n * T, delay_samples=n, sample_period_s=T)
    g0 = SpeedGains.from_relative_gain(model, 1.0)
    k_star = max_stable_gain_multiplier(model, LoopStructure(), g0, fir)
    kp = g0.scaled(k_star * rng.uniform(0.3, 1.7)).kp
    return model, SpeedGains(kp=kp, ki=kp * kp / (5.0 * model.j_total)), n


@pytest.mark.parametrize("seed", range(8))
def test_stability_and_gain_margin_sign_agree_with_the_simulation(seed: int) -> None:
    model, gains, n = _case(seed)
    fir = FirCompensator(delay_s=n * T, delay_samples=n, sample_period_s=T)
    m = margins(model, LoopStructure(), gains, fir)
    decay_samples = 40.0 / (model.zeta_p * model.omega_p_rad_s) / T
    speed = simulate(
        SimPlant(jm=model.jm, jl=model.jl, ks=model.ks, kv=model.kv),
        gains.kp,
        gains.ki,
        fir_delay_samples=n,
        samples=int(min(30000, max(6000, decay_samples))),
    )
    with np.errstate(all="ignore"):
        grows = not growth_ratio(speed) < 1.0  # nan: the simulation overflowed
    assert m.closed_loop_stable is (not grows)
    assert (m.gain_margin_db > 0.0) is (not grows)
