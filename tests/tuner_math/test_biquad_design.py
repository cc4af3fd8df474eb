"""The notch designed in a drive's biquad family, quantised, and the margins it really gives.

Independent checks: the designed stage's poles and zeros from numpy's roots of
its coefficients; the margins against an open loop assembled here from scipy
(cont2discrete, freqz) and scanned on a dense grid; the largest stable gain
against the RK4 time-domain simulation running the same biquad difference
equations (at the speed-loop rate and at twice it, as a current-loop filter).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from identification.twomass import TwoMassParams
from tuner.design.compensators import (
    BiquadCompensator,
    BiquadFilterSpec,
    BiquadStage,
    NoTorqueFilter,
    choose_compensator,
    design_biquad_notch,
    matched_biquad_stage,
    rbj_biquad,
)
from tuner.design.gains import design_gains_only, ki_for
from tuner.design.loop import LoopStructure, SpeedGains, detuned
from tuner.design.margins import (
    detuning_table,
    margins,
    max_relative_gain_p,
    max_stable_gain_multiplier,
)
from tuner.errors import DesignError, exit_code_for

from .conftest import BELT
from .simulation import SimPlant, growth_ratio, simulate

LOOP = LoopStructure()  # 8 kHz speed loop, motor feedback
SPEC = BiquadFilterSpec(rate_hz=8000.0, frequency_resolution_hz=1.0)


@pytest.mark.parametrize("f_hz", [40.0, 157.6, 1500.0])
@pytest.mark.parametrize("kind", ["peak", "notch"])
def test_matched_stage_decays_like_the_continuous_design(f_hz: float, kind: str) -> None:
    zeta_z, zeta_p = 0.02, 0.5
    stage = matched_biquad_stage(f_hz, zeta_z, zeta_p, 8000.0, kind)
    b, a = rbj_biquad(stage.type_name, stage.frequency_hz, stage.q, stage.gain_db, 8000.0)
    w = 2.0 * math.pi * f_hz / 8000.0
    assert np.abs(np.roots(a)) == pytest.approx([math.exp(-zeta_p * w)] * 2, rel=1e-9)
    zeros = np.abs(np.roots(b))
    expected = 1.0 if kind == "notch" else math.exp(-zeta_z * w)
    assert zeros == pytest.approx([expected] * 2, rel=1e-9)
    if kind == "peak":
        # A peak with negative gain: its depth is zeta_z / zeta_p (-28 dB); at 1.5 kHz of
        # an 8 kHz filter the bilinear map moves the poles' angle off w0: 1 dB shallower.
        tol = 0.05 if f_hz < 200.0 else 1.0
        assert stage.gain_db == pytest.approx(20.0 * math.log10(zeta_z / zeta_p), abs=tol)
        h = scipy.signal.freqz(b, a, worN=[f_hz], fs=8000.0)[1][0]
        assert 20.0 * math.log10(abs(h)) == pytest.approx(stage.gain_db, abs=1e-9)


def test_a_40_hz_resonance_gets_a_whole_hz_centre_with_the_best_margins() -> None:
    model = BELT
    assert 39.9 < model.resonance_hz < 40.0
    design = design_biquad_notch(model, LOOP, SPEC)
    (stage,) = design.compensator.active_stages
    assert stage.frequency_hz == round(stage.frequency_hz)
    assert stage.frequency_hz in (39.0, 40.0, 41.0, 42.0)
    # The reported numbers are those of the quantised filter, recomputed here...
    best = design.candidates[0]
    assert best.stages == (stage,)
    table = detuning_table(model, LOOP, None, design.compensator, [-0.1, 0.0, 0.1])
    assert best.nominal_gain == pytest.approx(table.rows[1].max_gain_multiplier, rel=1e-9)
    # ...and no whole-Hz neighbour of either type does better over the interval.
    for cand in design.candidates:
        assert cand.worst_case_gain <= best.worst_case_gain
        for s in cand.stages:
            assert s.frequency_hz == round(s.frequency_hz)
    # A continuous frequency object would put the centre exactly on the resonance.
    free = design_biquad_notch(
        model, LOOP, BiquadFilterSpec(rate_hz=8000.0, frequency_resolution_hz=None)
    )
    assert any(s.frequency_hz == model.resonance_hz for c in free.candidates for s in c.stages)
    assert f"{stage.frequency_hz:g} Hz" in design.reason


def test_the_best_step_need_not_be_the_nearest() -> None:
    # 40.45 Hz: round() says 40; the design compares 39..42 and takes the best.
    model = detuned(BELT, 40.45 / BELT.resonance_hz - 1.0)
    design = design_biquad_notch(model, LOOP, SPEC)
    nearest = [
        c for c in design.candidates if len(c.stages) == 1 and c.stages[0].frequency_hz == 40.0
    ]
    assert nearest
    assert design.candidates[0].worst_case_gain >= max(c.worst_case_gain for c in nearest)


def test_q_is_quantised_to_its_step() -> None:
    spec = BiquadFilterSpec(rate_hz=8000.0, q_resolution=0.5, gain_resolution_db=1.0)
    design = design_biquad_notch(BELT, LOOP, spec)
    for cand in design.candidates:
        for s in cand.stages:
            assert s.q / 0.5 == pytest.approx(round(s.q / 0.5), abs=1e-9)
            assert s.gain_db == round(s.gain_db)


def _direct_open_loop(
    model: TwoMassParams, gains: SpeedGains, comp: BiquadCompensator, f: np.ndarray
) -> np.ndarray:
    """PI * biquads (freqz) * ZOH{lag * plant} (scipy cont2discrete): built independently."""
    T, a = LOOP.control_period_s, LOOP.current_loop_pole_rad_s
    jm, jl, ks, kv = model.jm, model.jl, model.ks, model.kv
    A = np.array(
        [
            [-a, 0, 0, 0, 0],
            [a, -a, 0, 0, 0],
            [0, 1 / jm, -kv / jm, kv / jm, -ks / jm],
            [0, 0, kv / jl, -kv / jl, ks / jl],
            [0, 0, 1, -1, 0],
        ]
    )
    B = np.array([[a], [0], [0], [0], [0]])
    C = np.array([[0, 0, 1.0, 0, 0]])
    Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((A, B, C, np.zeros((1, 1))), T, method="zoh")
    z = np.exp(2j * np.pi * f * T)
    # Cd (zI - Ad)^-1 Bd by direct solves (the current loop's double pole makes Ad defective).
    plant = np.empty(f.shape, dtype=complex)
    eye = np.eye(Ad.shape[0])
    for lo in range(0, f.size, 20_000):
        zc = z[lo : lo + 20_000]
        M = zc[:, None, None] * eye[None] - Ad[None]
        x = np.linalg.solve(M, np.broadcast_to(Bd.astype(complex), (zc.size, *Bd.shape)))
        plant[lo : lo + 20_000] = (Cd @ x)[:, 0, 0]
    pi = gains.kp + gains.ki * T * z / (z - 1.0)
    filt = np.ones(f.shape, dtype=complex)
    for b, aa in comp.coefficients():
        filt *= scipy.signal.freqz(b, aa, worN=f, fs=comp.rate_hz)[1]
    return pi * filt * plant


def test_margins_with_the_quantised_biquad_match_a_direct_open_loop() -> None:
    model = BELT
    design = design_biquad_notch(model, LOOP, SPEC)
    kp = 1.0 * model.j_total * model.omega_p_rad_s
    gains = SpeedGains(kp=kp, ki=ki_for(model, kp))
    m = margins(model, LOOP, gains, design.compensator)
    assert m.closed_loop_stable
    f = np.linspace(0.5, 0.5 / LOOP.control_period_s - 0.5, 100_000)
    L = _direct_open_loop(model, gains, design.compensator, f)
    im = L.imag
    idx = np.nonzero((np.signbit(im[:-1]) != np.signbit(im[1:])) & (L.real[:-1] < 0))[0]
    gms = [-20 * math.log10(abs(L[i].real)) for i in idx]
    gm = min(g for g in gms if g > 0)
    assert m.gain_margin_db == pytest.approx(gm, abs=0.02)
    mag = np.log(np.abs(L))
    cross = np.nonzero(np.signbit(mag[:-1]) != np.signbit(mag[1:]))[0]
    pms = [(180.0 + math.degrees(np.angle(L[i])) + 180.0) % 360.0 - 180.0 for i in cross]
    assert m.phase_margin_deg == pytest.approx(min(pms, key=abs), abs=0.1)
    # The ideal K1..K5 notch is not what the drive runs: the numbers differ.
    assert design.compensator.kind == "biquad"


def _random_plant(rng: np.random.Generator) -> TwoMassParams:
    jm = float(rng.uniform(3e-4, 3e-3))
    jl = jm * float(rng.uniform(0.5, 4.0))
    wp = 2 * math.pi * float(rng.uniform(30.0, 250.0))
    inv = 1.0 / jm + 1.0 / jl
    zeta = float(rng.uniform(0.01, 0.04))
    return TwoMassParams(jm=jm, jl=jl, ks=wp * wp / inv, kv=2.0 * zeta * wp / inv)


@pytest.mark.parametrize(("seed", "steps"), [(11, 1), (12, 1), (13, 2), (14, 2)])
def test_largest_stable_gain_with_the_biquad_against_the_simulation(seed: int, steps: int) -> None:
    model = _random_plant(np.random.default_rng(seed))
    spec = BiquadFilterSpec(rate_hz=steps * 8000.0)
    design = design_biquad_notch(model, LOOP, spec)
    comp = design.compensator
    g_max = max_relative_gain_p(model, LOOP, comp)
    assert 0.05 < g_max < 50.0
    plant = SimPlant(jm=model.jm, jl=model.jl, ks=model.ks, kv=model.kv)
    ratios = []
    for factor in (0.9, 1.1):
        kp = factor * g_max * model.j_total * model.omega_p_rad_s
        speed = simulate(
            plant,
            kp,
            0.0,
            biquads=comp.coefficients(),
            filter_steps_per_period=steps,
            samples=4000,
        )
        ratios.append(growth_ratio(speed))
    assert ratios[0] < 1.0 < ratios[1], f"G_max {g_max:.4g}: growth {ratios}"


def test_auto_never_picks_what_the_drive_cannot_run() -> None:
    ci = (36.0, 44.0)
    choice = choose_compensator("auto", BELT, LOOP, None, ci, filters=SPEC)
    assert {r.kind for r in choice.table} == {"none", "biquad"}
    assert choice.compensator.kind in ("none", "biquad")
    bare = choose_compensator("auto", BELT, LOOP, None, ci, filters=NoTorqueFilter())
    assert [r.kind for r in bare.table] == ["none"] and bare.compensator.kind == "none"
    for mode in ("fir", "notch"):
        with pytest.raises(DesignError) as err:
            choose_compensator(mode, BELT, LOOP, None, ci, filters=NoTorqueFilter())  # type: ignore[arg-type]
        assert exit_code_for(err.value) == 2
        assert str(err.value).startswith(f"--compensator {mode}: this drive has no ")
    # "notch" on a biquad drive is the notch in its biquad family.
    asked = choose_compensator("notch", BELT, LOOP, None, ci, filters=SPEC)
    assert isinstance(asked.compensator, BiquadCompensator)


def test_gains_only_is_the_largest_that_keeps_the_margins_uncompensated() -> None:
    model = BELT
    kp = 0.2 * model.j_total * model.omega_p_rad_s
    present = SpeedGains(kp=kp, ki=ki_for(model, kp))
    ci = (36.0, 44.0)
    d = design_gains_only(model, LOOP, present, 8.0, 45.0, ci)
    plants = [detuned(model, f / model.resonance_hz - 1.0) for f in (36.0, 40.0, 44.0)]
    assert all(margins(p, LOOP, d.gains, None).meets(8.0, 45.0) for p in plants)
    above = d.gains.scaled(1.05)
    assert not all(margins(p, LOOP, above, None).meets(8.0, 45.0) for p in plants)
    assert d.gains.kp / d.gains.ki == pytest.approx(present.kp / present.ki)  # PI zero kept
    assert d.relative_gain == pytest.approx(d.gains.relative_gain(model))
    limit = d.relative_gain * max_stable_gain_multiplier(model, LOOP, d.gains, None)
    assert d.limit_relative_gain == pytest.approx(limit) and limit > d.relative_gain
    assert d.reason.startswith(
        "this drive has no torque-reference filter: gains tuned with the resonance "
        f"uncompensated, G {d.relative_gain:.2f} of the {limit:.2f}"
    )


def test_two_stages_for_a_second_mode() -> None:
    design = design_biquad_notch(BELT, LOOP, SPEC, second_mode=(310.4, 0.01))
    stages = design.compensator.active_stages
    assert len(stages) == 2 and stages[1].frequency_hz in (309.0, 310.0, 311.0, 312.0)
    one = design_biquad_notch(BELT, LOOP, BiquadFilterSpec(rate_hz=8000.0, n_stages=1))
    assert len(one.compensator.stages) == 1
    assert BiquadStage("off", 0, 0).type_code == 0
