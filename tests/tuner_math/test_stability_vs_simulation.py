"""The pole-based stability limit against an independent time-domain simulation.

Just below the computed largest stable gain the simulated loop must decay,
just above it grow.
"""

from __future__ import annotations

import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator, NotchCompensator, design_notch
from tuner.design.loop import LoopStructure, SpeedGains, detuned
from tuner.design.margins import max_relative_gain_p, max_stable_gain_multiplier

from .conftest import BELT, PAPER
from .simulation import SimPlant, growth_ratio, simulate


def _sim_plant(model: TwoMassParams) -> SimPlant:
    return SimPlant(jm=model.jm, jl=model.jl, ks=model.ks, kv=model.kv)


CASES = [
    # (model, loop, gains as relative gain G and Ki, compensator kind, FIR delay)
    pytest.param(PAPER, LoopStructure(), 1.0, 0.0, None, None, id="paper-motor-P"),
    pytest.param(PAPER, LoopStructure(), 1.0, 0.0, "notch", None, id="paper-motor-notch"),
    pytest.param(
        PAPER, LoopStructure(feedback="load"), 0.3, 0.0, "fir", 25.0, id="paper-load-fir25"
    ),
    pytest.param(PAPER, LoopStructure(), 0.5, 40.0, "fir", 25.37, id="paper-motor-PI-fir-frac"),
    pytest.param(
        PAPER,
        LoopStructure(computation_delay_samples=2),
        0.5,
        20.0,
        None,
        None,
        id="paper-delay2-PI",
    ),
    pytest.param(BELT, LoopStructure(), 1.0, 0.0, "fir", 50.0, id="belt-motor-fir50"),
    # The FIR designed for 157.6 Hz on a plant whose real resonance is 5 % lower:
    # the cliff of the detuning table (G limit 1.34 -> 0.19) is real.
    pytest.param(
        detuned(PAPER, -0.05), LoopStructure(), 0.2, 0.0, "fir", 25.37, id="paper-detuned-fir"
    ),
]


@pytest.mark.parametrize(("model", "loop", "g", "ki", "kind", "fir_delay"), CASES)
def test_limit_separates_decay_from_growth(
    model: TwoMassParams,
    loop: LoopStructure,
    g: float,
    ki: float,
    kind: str | None,
    fir_delay: float | None,
) -> None:
    compensator: FirCompensator | NotchCompensator | None = None
    if kind == "notch":
        compensator = design_notch(model, loop)
    elif kind == "fir":
        assert fir_delay is not None
        compensator = FirCompensator(
            delay_s=fir_delay * loop.control_period_s,
            delay_samples=fir_delay,
            sample_period_s=loop.control_period_s,
        )
    gains = SpeedGains.from_relative_gain(model, g, ki=ki)
    k_star = max_stable_gain_multiplier(model, loop, gains, compensator)
    assert 0.0 < k_star < 100.0
    ratios = []
    for factor in (0.95, 1.05):
        speed = simulate(
            _sim_plant(model),
            gains.kp * k_star * factor,
            gains.ki * k_star * factor,
            sample_period_s=loop.control_period_s,
            feedback=loop.feedback,
            fir_delay_samples=fir_delay if kind == "fir" else None,
            notch=compensator.coefficients if isinstance(compensator, NotchCompensator) else None,
            computation_delay_samples=loop.computation_delay_samples,
            samples=4000,
        )
        ratios.append(growth_ratio(speed))
    assert ratios[0] < 1.0 < ratios[1], f"growth below/above the limit {k_star:.4g}: {ratios}"


def test_detuned_fir_limit_is_far_below_the_nominal_one() -> None:
    # Checked against the simulation by the "paper-detuned-fir" case above.
    fir = FirCompensator(delay_s=25.37 * 125e-6, delay_samples=25.37, sample_period_s=125e-6)
    nominal = max_relative_gain_p(PAPER, LoopStructure(), fir)
    real = detuned(PAPER, -0.05)
    limit = (
        max_relative_gain_p(real, LoopStructure(), fir) * real.omega_p_rad_s / PAPER.omega_p_rad_s
    )
    assert nominal > 1.3 and limit < 0.2 * nominal
