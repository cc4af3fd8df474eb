"""Honest margins: no positive margin for an unstable loop; the drift range a loop tolerates.

Both are checked against the independent RK4 simulation of tests/tuner_math/simulation.py,
not against the analysis that produced them.
"""

from __future__ import annotations

import math

import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator
from tuner.design.loop import LoopStructure, SpeedGains, detuned
from tuner.design.margins import drift_range, margins

from .conftest import PAPER
from .simulation import SimPlant, growth_ratio, simulate

LOOP = LoopStructure()
# The virtual drive's delivered gains.
GAINS = SpeedGains(kp=0.5, ki=5.0)
# The paper's FIR: nT = T_osc / 2 of the identified 157.6 Hz.
HALF_PERIOD_SAMPLES = 1.0 / (2.0 * PAPER.resonance_hz) / LOOP.control_period_s
FIR = FirCompensator(
    delay_s=HALF_PERIOD_SAMPLES * LOOP.control_period_s,
    delay_samples=HALF_PERIOD_SAMPLES,
    sample_period_s=LOOP.control_period_s,
)


def _grows(model: TwoMassParams, gains: SpeedGains, samples: int = 6000) -> float:
    speed = simulate(
        SimPlant(jm=model.jm, jl=model.jl, ks=model.ks, kv=model.kv),
        gains.kp,
        gains.ki,
        fir_delay_samples=HALF_PERIOD_SAMPLES,
        samples=samples,
    )
    return growth_ratio(speed)


def test_an_unstable_loop_has_no_positive_margin() -> None:
    # The FIR designed for 157.6 Hz with the real resonance 10 % lower (issue: the
    # model reported GM 11.3 dB for this loop).
    real = detuned(PAPER, -0.10)
    m = margins(real, LOOP, GAINS, FIR)
    assert m.closed_loop_stable is False
    assert m.gain_margin_db < 0.0
    assert math.isnan(m.phase_margin_deg)
    assert not m.meets(0.0, 0.0)
    # The simulation agrees that it grows ...
    assert _grows(real, GAINS) > 1.5
    # ... and the negative gain margin is the reduction that makes it stable.
    k_star = 10.0 ** (m.gain_margin_db / 20.0)
    assert _grows(real, GAINS.scaled(0.8 * k_star)) < 1.0
    assert _grows(real, GAINS.scaled(1.25 * k_star)) > 1.0


def test_a_stable_loop_keeps_its_margins() -> None:
    m = margins(PAPER, LOOP, GAINS, FIR)
    assert m.closed_loop_stable is True
    assert 8.0 < m.gain_margin_db < 20.0
    assert 30.0 < m.phase_margin_deg < 90.0


def test_drift_range_edges_separate_decay_from_growth() -> None:
    d = drift_range(PAPER, LOOP, GAINS, FIR, min_gm_db=8.0, min_pm_deg=45.0)
    lo, hi = d.stable
    # The FIR's one-sided cliff: a lower real resonance soon destabilises the loop,
    # a higher one does not within the searched +-30 %.
    assert -0.06 < lo < -0.005
    assert hi == pytest.approx(d.limit)
    assert _grows(detuned(PAPER, lo + 0.01), GAINS) < 1.0
    assert _grows(detuned(PAPER, lo - 0.01), GAINS) > 1.0
    # The margins hold over a narrower range, inside the stable one.
    m_lo, m_hi = d.margins
    assert lo <= m_lo < 0.0 < m_hi <= hi
    assert margins(detuned(PAPER, m_lo + 0.005), LOOP, GAINS, FIR).meets(8.0, 45.0)
    assert not margins(detuned(PAPER, m_lo - 0.005), LOOP, GAINS, FIR).meets(8.0, 45.0)
    assert not d.covers(0.05)


def test_lower_gains_widen_the_drift_range() -> None:
    wide = drift_range(PAPER, LOOP, GAINS.scaled(0.4), FIR, min_gm_db=8.0, min_pm_deg=45.0)
    narrow = drift_range(PAPER, LOOP, GAINS, FIR, min_gm_db=8.0, min_pm_deg=45.0)
    assert wide.stable[0] < narrow.stable[0]
    assert wide.margins[0] < narrow.margins[0]


def test_no_margin_range_when_the_identified_plant_misses_them() -> None:
    d = drift_range(PAPER, LOOP, GAINS.scaled(3.0), FIR, min_gm_db=8.0, min_pm_deg=45.0)
    assert all(math.isnan(x) for x in d.margins)
    assert not d.covers(0.0)
