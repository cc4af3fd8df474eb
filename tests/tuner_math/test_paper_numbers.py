"""The paper plant's stability limits (issue 6, 'Checks'), from the closed-loop poles."""

from __future__ import annotations

import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator, design_notch
from tuner.design.loop import LoopStructure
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
