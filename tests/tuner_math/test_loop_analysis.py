"""Detuning, compensator choice, gain tuning, measured-FRF margins, bandwidth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import NoCompensator, choose_compensator, design_fir, design_notch
from tuner.design.gains import gain_report, ki_for, tune_gains
from tuner.design.loop import LoopStructure, SpeedGains, detuned, open_loop
from tuner.design.margins import (
    detuning_table,
    is_stable,
    margins,
    margins_from_frf,
    max_relative_gain_p,
    max_stable_gain_multiplier,
)
from tuner.errors import DesignError

from .conftest import BELT


def test_detuned_model_moves_only_the_resonance(paper: TwoMassParams) -> None:
    real = detuned(paper, 0.2)
    assert real.resonance_hz == pytest.approx(1.2 * paper.resonance_hz)
    assert real.resonance_ratio == pytest.approx(paper.resonance_ratio)
    with pytest.raises(DesignError):
        detuned(paper, -1.0)


def test_detuning_table_rows(paper: TwoMassParams, motor_loop: LoopStructure) -> None:
    notch = design_notch(paper, motor_loop)
    table = detuning_table(paper, motor_loop, None, notch, shifts=[-0.25, 0.0, 0.1, 0.25])
    assert [r.shift for r in table.rows] == [-0.25, 0.0, 0.1, 0.25]
    nominal = table.rows[1]
    assert nominal.max_relative_gain == pytest.approx(max_relative_gain_p(paper, motor_loop, notch))
    # A notch tuned to the wrong frequency loses most of its benefit.
    worst = table.worst()
    assert worst.shift != 0.0 and worst.max_relative_gain < 0.5 * nominal.max_relative_gain
    assert table.worst(-0.01, 0.01) == nominal
    with pytest.raises(DesignError):
        table.worst(0.3, 0.4)


def test_detuning_with_pi_gains_reports_stability_at_those_gains(
    paper: TwoMassParams, motor_loop: LoopStructure
) -> None:
    gains = SpeedGains.from_relative_gain(paper, 0.6, ki=20.0)
    table = detuning_table(paper, motor_loop, gains, None, shifts=[-0.25, 0.0, 0.25])
    for row in table.rows:
        real = detuned(paper, row.shift)
        assert row.stable_at_gains == is_stable(real, motor_loop, gains)
        assert row.max_relative_gain == pytest.approx(row.max_gain_multiplier * 0.6)


def test_auto_choice_takes_the_largest_worst_case(paper: TwoMassParams) -> None:
    loop = LoopStructure()
    ci = (156.0, 159.0)
    choice = choose_compensator("auto", paper, loop, None, ci)
    kinds = {r.kind for r in choice.table}
    assert kinds == {"none", "fir", "notch"}
    best = max(choice.table, key=lambda r: r.worst_case_gain)
    assert choice.compensator.kind == best.kind
    assert best.kind in choice.reason and "156.0..159.0 Hz" in choice.reason
    for row in choice.table:
        assert row.worst_case_gain <= row.nominal_gain + 1e-9


def test_forced_choice_and_bad_mode(paper: TwoMassParams) -> None:
    choice = choose_compensator("none", paper, LoopStructure(), None, None)
    assert isinstance(choice.compensator, NoCompensator)
    assert [r.kind for r in choice.table] == ["none"]
    with pytest.raises(DesignError, match="auto, fir, notch or none"):
        choose_compensator("iir", paper, LoopStructure())  # type: ignore[arg-type]
    with pytest.raises(DesignError, match="does not contain"):
        choose_compensator("none", paper, LoopStructure(), None, (10.0, 20.0))


def test_auto_choice_skips_a_compensator_that_cannot_be_designed() -> None:
    # Resonance far above Nyquist: no notch, no FIR (T_osc/2 < one period).
    fast = TwoMassParams.from_modal(0.001, 6000.0, 1.4, 0.01)
    choice = choose_compensator("auto", fast, LoopStructure(), None, None)
    assert choice.compensator.kind == "none"
    skipped = {r.kind: r.note for r in choice.table if math.isnan(r.worst_case_gain)}
    assert set(skipped) == {"fir", "notch"}
    with pytest.raises(DesignError, match="cannot design the notch"):
        choose_compensator("notch", fast, LoopStructure())


@pytest.mark.parametrize("kind", ["none", "notch", "fir"])
def test_tuned_gains_meet_the_margins_and_are_the_largest(
    paper: TwoMassParams, motor_loop: LoopStructure, kind: str
) -> None:
    comp = {
        "none": None,
        "notch": design_notch(paper, motor_loop),
        "fir": design_fir(paper, motor_loop).compensator,
    }[kind]
    gains = tune_gains(paper, motor_loop, comp, min_gm_db=8.0, min_pm_deg=45.0)
    assert gains.ki == pytest.approx(ki_for(paper, gains.kp))
    m = margins(paper, motor_loop, gains, comp)
    assert is_stable(paper, motor_loop, gains, comp)
    assert m.gain_margin_db >= 8.0 and m.phase_margin_deg >= 45.0
    higher = SpeedGains(kp=gains.kp * 1.05, ki=ki_for(paper, gains.kp * 1.05))
    mh = margins(paper, motor_loop, higher, comp)
    assert not mh.meets(8.0, 45.0) or not is_stable(paper, motor_loop, higher, comp)


def test_compensator_buys_bandwidth(paper: TwoMassParams, motor_loop: LoopStructure) -> None:
    notch = design_notch(paper, motor_loop)
    before = gain_report(paper, motor_loop, tune_gains(paper, motor_loop, None), None)
    after = gain_report(paper, motor_loop, tune_gains(paper, motor_loop, notch), notch)
    assert after.bandwidth.crossover_hz > 2.0 * before.bandwidth.crossover_hz
    assert after.bandwidth.closed_loop_3db_hz > after.bandwidth.crossover_hz > 0.0
    assert after.relative_gain > 2.0 * before.relative_gain
    for report in (before, after):
        assert report.margins.meets(8.0, 45.0)
        # The upward gain margin and the pole-based limit say the same.
        assert 20 * math.log10(report.max_gain_multiplier) == pytest.approx(
            report.margins.gain_margin_db, abs=1e-3
        )
    # Bandwidth agrees with a direct look at |L| and |L/(1+L)|.
    ol = open_loop(paper, motor_loop, after.gains, notch)
    assert abs(ol([after.bandwidth.crossover_hz])[0]) == pytest.approx(1.0, abs=1e-6)
    t3 = ol([after.bandwidth.closed_loop_3db_hz])[0]
    assert abs(t3 / (1 + t3)) == pytest.approx(1 / math.sqrt(2), abs=1e-6)


def test_tuning_refuses_impossible_margins(paper: TwoMassParams, load_loop: LoopStructure) -> None:
    with pytest.raises(DesignError, match="relax the margins"):
        tune_gains(paper, load_loop, None, min_gm_db=60.0)


def test_p_controller_rule(paper: TwoMassParams) -> None:
    assert ki_for(paper, 1.0, "none") == 0.0
    gains = tune_gains(BELT, LoopStructure(), None, ki_rule="none")
    assert gains.ki == 0.0
    with pytest.raises(DesignError):
        ki_for(paper, 1.0, "lead")  # type: ignore[arg-type]


def test_measured_frf_margins_match_the_model_and_ignore_bad_bins(
    paper: TwoMassParams, motor_loop: LoopStructure
) -> None:
    gains = SpeedGains.from_relative_gain(paper, 0.5, ki=30.0)
    model_margins = margins(paper, motor_loop, gains)
    f = np.linspace(1.0, 1500.0, 60000)
    L = open_loop(paper, motor_loop, gains)(f)
    coherence = np.ones_like(f)
    rng = np.random.default_rng(6)
    bad = rng.choice(f.size, 300, replace=False)
    L_noisy = L.copy()
    L_noisy[bad] = -rng.uniform(0.5, 2.0, bad.size)  # garbage on the negative real axis
    coherence[bad] = 0.2
    measured = margins_from_frf(f, L_noisy, coherence, coherence_min=0.8)
    assert measured.gain_margin_db == pytest.approx(model_margins.gain_margin_db, abs=0.05)
    assert measured.gm_freq_hz == pytest.approx(model_margins.gm_freq_hz, rel=1e-3)
    assert measured.phase_margin_deg == pytest.approx(model_margins.phase_margin_deg, abs=0.5)
    assert measured.pm_freq_hz == pytest.approx(model_margins.pm_freq_hz, rel=1e-3)
    trusting = margins_from_frf(f, L_noisy, None)
    assert len(trusting.phase_crossings) > len(measured.phase_crossings)


def test_measured_frf_input_errors() -> None:
    f = np.array([1.0, 2.0, 3.0])
    with pytest.raises(DesignError, match="same shape"):
        margins_from_frf(f, np.ones(2), None)
    with pytest.raises(DesignError, match="coherence"):
        margins_from_frf(f, np.ones(3), np.array([0.1, 0.9, 0.1]))


def test_gain_validation_and_multiplier_scaling(paper: TwoMassParams) -> None:
    with pytest.raises(DesignError, match="Kp must be positive"):
        SpeedGains(kp=-1.0)
    # The multiplier is relative to the gains given: G = 5 leaves 1.12/5.
    big = SpeedGains.from_relative_gain(paper, 5.0)
    assert max_stable_gain_multiplier(paper, LoopStructure(), big) == pytest.approx(
        1.1163 / 5.0, rel=1e-3
    )


def test_loop_structure_from_a_drive_profile() -> None:
    class ProfileLoop:  # the attributes of drivers.profile.DriveLoop
        control_period_s = 250e-6
        current_loop_pole_rad_s = 3000.0
        computation_delay_samples = 1
        fir_realisation = "whole-truncated"

    loop = LoopStructure.from_drive(ProfileLoop(), feedback="load")
    assert loop == LoopStructure(250e-6, 3000.0, 1, "load", "truncate")
    assert LoopStructure(fir_realisation="whole-rounded").fir_realisation == "round"  # type: ignore[arg-type]
    with pytest.raises(DesignError, match="fir_realisation"):
        LoopStructure(fir_realisation="spline")  # type: ignore[arg-type]
    with pytest.raises(DesignError, match="lacks"):
        LoopStructure.from_drive(object())


def test_margins_flag_an_unstable_loop(paper: TwoMassParams, motor_loop: LoopStructure) -> None:
    above = SpeedGains.from_relative_gain(paper, 1.3)  # limit 1.12
    m = margins(paper, motor_loop, above)
    assert m.closed_loop_stable is False
    assert not m.meets(0.0, 0.0)
    assert any(c.margin < 0.0 for c in m.phase_crossings)
    assert margins(paper, motor_loop, SpeedGains.from_relative_gain(paper, 0.9)).closed_loop_stable


def test_tuned_gain_criterion_prefers_a_damped_resonance(paper: TwoMassParams) -> None:
    # The stability limit alone picks no compensator on the paper plant over
    # +-5 %; at 8 dB / 45 deg held over that interval a compensator is better.
    ci = (0.95 * paper.resonance_hz, 1.05 * paper.resonance_hz)
    by_limit = choose_compensator("auto", paper, LoopStructure(), None, ci)
    by_tuning = choose_compensator(
        "auto", paper, LoopStructure(), None, ci, robust_fir=True, criterion="tuned_gain"
    )
    assert by_limit.compensator.kind == "none"
    assert by_tuning.compensator.kind == "fir"
    rows = {r.kind: r for r in by_tuning.table}
    assert rows["fir"].tuned_relative_gain > 3 * rows["none"].tuned_relative_gain
    assert rows["fir"].tuned_relative_gain > rows["notch"].tuned_relative_gain
    assert "8 dB / 45 deg" in by_tuning.reason
