"""The paper plant's stability limits (issue 6, 'Checks'), from the closed-loop poles."""

from __future__ import annotations

import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator, design_notch
from tuner.design.loop import LoopStructure, detuned
from tuner.design.margins import max_relative_gain_p


def test_continuous_time_limit_matches_the_paper(paper: TwoMassParams) -> None:
    g = max_relative_gain_p(paper, LoopStructure(control_period_s=0.0))
    assert g == pytest.approx(1.46, abs=0.01)
    assert g == pytest.approx(1.45, rel=0.02)  # the paper's measured limit


def test_sampled_loop_without_compensator(paper: TwoMassParams, motor_loop: LoopStructure) -> None:
    assert max_relative_gain_p(paper, motor_loop) == pytest.approx(1.12, rel=0.01)


def test_matched_notch_raises_the_limit(paper: TwoMassParams, motor_loop: LoopStructure) -> None:
    notch = design_notch(paper, motor_loop, zeta_p=0.5)
    assert max_relative_gain_p(paper, motor_loop, notch) == pytest.approx(2.97, rel=0.01)


def test_load_side_feedback(paper: TwoMassParams, load_loop: LoopStructure) -> None:
    assert max_relative_gain_p(paper, load_loop) == pytest.approx(0.024, rel=0.03)
    fir = FirCompensator(delay_s=25 * 125e-6, delay_samples=25.0, sample_period_s=125e-6)
    assert max_relative_gain_p(paper, load_loop, fir) == pytest.approx(0.71, rel=0.01)


def test_computation_delay_lowers_the_limit(paper: TwoMassParams) -> None:
    none = max_relative_gain_p(paper, LoopStructure())
    delayed = max_relative_gain_p(paper, LoopStructure(computation_delay_samples=1))
    assert 0.0 < delayed < none


# The claims of the paper as the README's "The seed paper" section states them.
_T = 125e-6
_HALF_PERIOD = 1.0 / (2.0 * 157.6504) / _T  # nT = T_osc / 2 of the paper plant, samples
_FIR = FirCompensator(delay_s=_HALF_PERIOD * _T, delay_samples=_HALF_PERIOD, sample_period_s=_T)


def test_the_fir_raises_the_limit_a_little_motor_side_and_far_load_side(
    paper: TwoMassParams, motor_loop: LoopStructure, load_loop: LoopStructure
) -> None:
    motor = max_relative_gain_p(paper, motor_loop, _FIR) / max_relative_gain_p(paper, motor_loop)
    load = max_relative_gain_p(paper, load_loop, _FIR) / max_relative_gain_p(paper, load_loop)
    assert motor == pytest.approx(1.20, abs=0.01)
    assert load == pytest.approx(29.6, rel=0.02)


def test_load_side_feedback_costs_far_more_than_four_times(
    paper: TwoMassParams, motor_loop: LoopStructure, load_loop: LoopStructure
) -> None:
    factor = max_relative_gain_p(paper, motor_loop) / max_relative_gain_p(paper, load_loop)
    assert factor == pytest.approx(46.1, rel=0.02)


@pytest.mark.parametrize(
    ("feedback", "shift", "g_max"),
    [
        # Motor side: a real resonance below the design one is a cliff, above it is not.
        ("motor", -0.25, 0.086),
        ("motor", -0.05, 0.198),
        ("motor", 0.25, 0.92),
        # Load side: the mirror image.
        ("load", -0.25, 0.536),
        ("load", 0.05, 0.186),
        ("load", 0.25, 0.033),
    ],
)
def test_the_fir_is_robust_to_detuning_on_one_side_only(
    paper: TwoMassParams, feedback: str, shift: float, g_max: float
) -> None:
    loop = LoopStructure(feedback=feedback)  # type: ignore[arg-type]
    assert max_relative_gain_p(detuned(paper, shift), loop, _FIR) == pytest.approx(g_max, rel=0.02)
