"""FIR and notch: coefficients, frequency responses, whole-sample delay choice, fixed point."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import (
    FirCompensator,
    FixedPointFormat,
    design_fir,
    design_notch,
    notch_coefficients,
)
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import max_relative_gain_p
from tuner.errors import DesignError

from .conftest import BELT, STIFF

T = 125e-6


def test_notch_dc_gain_is_exactly_one_and_depth_is_zeta_ratio(
    paper: TwoMassParams, motor_loop: LoopStructure
) -> None:
    notch = design_notch(paper, motor_loop, zeta_p=0.5)
    assert notch.frequency_response([0.0], T)[0] == pytest.approx(1.0, abs=1e-12)
    assert notch.dc_gain() == pytest.approx(1.0, abs=1e-14)
    # The continuous notch is zeta_z/zeta_p deep at w_n; matched mapping keeps that.
    assert notch.depth_db() == pytest.approx(20 * math.log10(paper.zeta_p / 0.5), abs=0.5)
    f = np.linspace(20.0, 600.0, 116001)
    mag = np.abs(notch.frequency_response(f, T))
    assert f[np.argmin(mag)] == pytest.approx(paper.resonance_hz, rel=1e-3)
    # Width: the -3 dB band of a second-order notch is about 2 zeta_p f_n wide.
    band = f[mag < 1 / math.sqrt(2)]
    assert band[-1] - band[0] == pytest.approx(2 * 0.5 * paper.resonance_hz, rel=0.15)


def test_notch_coefficients_are_the_matched_mapping(paper: TwoMassParams) -> None:
    k1, k2, k3, k4, k5 = notch_coefficients(paper.resonance_hz, paper.zeta_p, 0.5, T)
    zeros = np.roots([k3, -k4, k5])
    poles = np.roots([1.0, -k1, k2])
    w = paper.omega_p_rad_s
    s_zero = -paper.zeta_p * w + 1j * w * math.sqrt(1 - paper.zeta_p**2)
    s_pole = -0.5 * w + 1j * w * math.sqrt(1 - 0.25)
    assert np.min(np.abs(zeros - np.exp(s_zero * T))) < 1e-12
    assert np.min(np.abs(poles - np.exp(s_pole * T))) < 1e-12


def test_notch_difference_equation_matches_its_frequency_response(
    paper: TwoMassParams, motor_loop: LoopStructure
) -> None:
    notch = design_notch(paper, motor_loop)
    f_in = 120.0
    n = np.arange(20000)
    x = np.sin(2 * np.pi * f_in * n * T)
    y = np.zeros_like(x)
    for k in range(2, n.size):
        y[k] = (
            notch.k1 * y[k - 1] - notch.k2 * y[k - 2]
            + notch.k3 * x[k] - notch.k4 * x[k - 1] + notch.k5 * x[k - 2]
        )  # fmt: skip
    amp = np.max(np.abs(y[-4000:]))
    assert amp == pytest.approx(abs(notch.frequency_response([f_in], T)[0]), rel=1e-3)


def test_fixed_point_q14_passes_and_coarse_format_is_refused(
    paper: TwoMassParams, motor_loop: LoopStructure
) -> None:
    notch = design_notch(paper, motor_loop, fixed_point=FixedPointFormat(16, 14))
    check = notch.fixed_point_check
    assert check is not None and check.ok
    assert check.pole_radius < 1.0
    assert abs(check.quantised_depth_db - check.depth_db) <= 1.0
    assert notch.coefficients == check.coefficients  # the drive runs the quantised ones
    with pytest.raises(DesignError, match="fixed point"):
        design_notch(paper, motor_loop, fixed_point=FixedPointFormat(16, 8))
    with pytest.raises(DesignError, match="does not fit"):
        design_notch(paper, motor_loop, fixed_point=FixedPointFormat(16, 15))


def test_notch_above_nyquist_is_refused() -> None:
    with pytest.raises(DesignError, match="Nyquist"):
        notch_coefficients(5000.0, 0.005, 0.5, T)


def test_whole_sample_fir_cancels_its_own_frequency() -> None:
    fir = FirCompensator(delay_s=25 * T, delay_samples=25.0, sample_period_s=T)
    f0 = 1.0 / (2 * 25 * T)  # 160 Hz: the step's two halves in antiphase
    assert fir.attenuation_db_at(f0) > 200.0 or math.isinf(fir.attenuation_db_at(f0))
    assert fir.frequency_response([0.0], T)[0] == pytest.approx(1.0)
    # Below the zero the FIR is a pure half-delay: lag = pi f n T.
    assert fir.phase_lag_deg_at(50.0) == pytest.approx(180 * 50.0 * 25 * T, rel=1e-9)


def test_interpolated_fir_realises_the_fractional_delay(paper: TwoMassParams) -> None:
    design = design_fir(paper, LoopStructure())
    fir = design.compensator
    assert fir.delay_s == pytest.approx(paper.t_osc_s / 2)
    assert fir.delay_samples == pytest.approx(paper.t_osc_s / 2 / T)
    taps = fir.taps()
    assert taps.sum() == pytest.approx(1.0)
    assert np.count_nonzero(taps) == 3  # w0 and the two interpolated neighbours
    # Linear interpolation leaves a finite but deep notch at f_osc.
    assert 40.0 < design.attenuation_db < 100.0


@pytest.mark.parametrize("feedback", ["motor", "load"])
def test_whole_sample_delay_maximises_the_worst_case(paper: TwoMassParams, feedback: str) -> None:
    loop = LoopStructure(feedback=feedback, fir_realisation="round")  # type: ignore[arg-type]
    design = design_fir(paper, loop, resonance_ci_hz=(155.0, 160.0))
    n = design.compensator.delay_samples
    assert n == int(n)
    best = max(c.worst_case_gain for c in design.candidates)
    assert [c.worst_case_gain for c in design.candidates if c.delay_samples == n] == [best]
    # The cliff: too short hurts motor-side feedback, too long load-side feedback.
    exact = paper.t_osc_s / 2 / T
    if feedback == "motor":
        assert n >= math.ceil(exact)
    else:
        assert n <= math.floor(exact)
    assert design.attenuation_db > 15.0


@pytest.mark.parametrize("samples", [25, 26, 100, 333])
def test_whole_sample_delay_survives_real32(samples: int) -> None:
    # The drive gets the delay in seconds as REAL32 and truncates or rounds it.
    t_osc = 2 * samples * T
    trunc = design_fir(t_osc, LoopStructure(fir_realisation="truncate")).compensator
    assert trunc.delay_samples == samples
    assert math.floor(float(np.float32(trunc.delay_s)) / T) == samples
    rnd = design_fir(t_osc, LoopStructure(fir_realisation="round")).compensator
    assert round(float(np.float32(rnd.delay_s)) / T) == samples


def test_fir_from_the_period_alone_rounds_towards_the_safe_side() -> None:
    t_osc = 2 * 25.4 * T
    up = design_fir(t_osc, LoopStructure(fir_realisation="round")).compensator
    down = design_fir(t_osc, LoopStructure(fir_realisation="round", feedback="load")).compensator
    assert (up.delay_samples, down.delay_samples) == (26.0, 25.0)
    with pytest.raises(DesignError, match="shorter than one control period"):
        design_fir(1.5 * T, LoopStructure())


def test_fir_reports_phase_lag_at_crossover(paper: TwoMassParams) -> None:
    gains = SpeedGains.from_relative_gain(paper, 0.3, ki=10.0)
    design = design_fir(paper, LoopStructure(), gains=gains)
    assert design.crossover_hz is not None and design.phase_lag_deg_at_crossover is not None
    assert design.phase_lag_deg_at_crossover == pytest.approx(
        180 * design.crossover_hz * design.compensator.delay_samples * T, rel=1e-3
    )


def test_fir_on_the_soft_belt_with_load_feedback() -> None:
    # T_osc/2 = 100 samples: a long delay line; with the load-side sensor it
    # lifts the limit from almost nothing to the order of G = 1.
    loop = LoopStructure(feedback="load")
    fir = design_fir(BELT, loop).compensator
    assert fir.delay_samples == pytest.approx(BELT.t_osc_s / 2 / T)
    assert max_relative_gain_p(BELT, loop, fir) > 10 * max_relative_gain_p(BELT, loop)


def test_robust_interpolated_delay_trades_nominal_for_worst_case() -> None:
    loop = LoopStructure()
    exact = design_fir(STIFF, loop)
    robust = design_fir(STIFF, loop, robust=True)
    assert robust.compensator.delay_samples > exact.compensator.delay_samples
    first = robust.candidates[0]
    assert first.delay_samples == pytest.approx(exact.compensator.delay_samples)
    best = max(robust.candidates, key=lambda c: c.worst_case_gain)
    assert best.worst_case_gain > 1.5 * first.worst_case_gain
    assert robust.compensator.delay_samples == best.delay_samples
