"""Margins and crossings against python-control on the same loops (built independently)."""

from __future__ import annotations

import math
import warnings

import control
import numpy as np
import pytest

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator, NotchCompensator, design_notch
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import Margins, margins, max_stable_gain_multiplier

from .conftest import BELT, PAPER, STIFF


def _control_loop(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: FirCompensator | NotchCompensator | None,
) -> control.TransferFunction:
    """The open loop from python-control's own ZOH (c2d) and transfer functions."""
    a = loop.current_loop_pole_rad_s
    lag = control.tf([a * a], [1.0, 2.0 * a, a * a])
    num = [model.jl, model.kv, model.ks] if loop.feedback == "motor" else [model.kv, model.ks]
    den = [model.jm * model.jl, model.kv * model.j_total, model.ks * model.j_total, 0.0]
    plant = lag * control.tf(num, den)
    T = loop.control_period_s
    if T == 0.0:
        return control.tf([gains.kp, gains.ki], [1.0, 0.0]) * plant
    kit = gains.ki * T
    ctrl = control.tf([gains.kp + kit, -gains.kp], [1.0, -1.0], T) if gains.ki else gains.kp
    L = control.c2d(plant, T, method="zoh") * ctrl
    if isinstance(compensator, FirCompensator):
        h = compensator.taps()
        L = L * control.tf(list(h), [1.0] + [0.0] * (h.size - 1), T)
    elif isinstance(compensator, NotchCompensator):
        k1, k2, k3, k4, k5 = compensator.coefficients
        L = L * control.tf([k3, -k4, k5], [1.0, -k1, k2], T)
    if loop.computation_delay_samples:
        L = L * control.tf([1.0], [1.0] + [0.0] * loop.computation_delay_samples, T)
    return L


def _fir(model: TwoMassParams, loop: LoopStructure, samples: float | None = None) -> FirCompensator:
    d = samples if samples is not None else model.t_osc_s / 2 / loop.control_period_s
    return FirCompensator(
        delay_s=d * loop.control_period_s, delay_samples=d, sample_period_s=loop.control_period_s
    )


LOOPS = [
    pytest.param(PAPER, LoopStructure(), 0.5, 0.0, None, id="paper-P"),
    pytest.param(PAPER, LoopStructure(), 0.5, 30.0, None, id="paper-PI"),
    pytest.param(
        PAPER, LoopStructure(control_period_s=0.0), 0.7, 30.0, None, id="paper-continuous"
    ),
    pytest.param(PAPER, LoopStructure(), 1.0, 60.0, "notch", id="paper-notch"),
    pytest.param(PAPER, LoopStructure(), 0.8, 40.0, "fir", id="paper-fir-frac"),
    pytest.param(PAPER, LoopStructure(feedback="load"), 0.2, 2.0, "fir25", id="paper-load-fir25"),
    pytest.param(PAPER, LoopStructure(computation_delay_samples=1), 0.5, 20.0, None, id="delay1"),
    pytest.param(STIFF, LoopStructure(), 0.5, 30.0, "notch", id="stiff-notch"),
    pytest.param(BELT, LoopStructure(), 1.0, 5.0, "fir", id="belt-fir"),
]


def _compensator(kind: str | None, model: TwoMassParams, loop: LoopStructure):  # type: ignore[no-untyped-def]
    if kind == "notch":
        return design_notch(model, loop)
    if kind == "fir":
        return _fir(model, loop)
    if kind == "fir25":
        return _fir(model, loop, 25.0)
    return None


def _response(L: control.TransferFunction, loop: LoopStructure, freq_hz: float) -> complex:
    w = 2.0 * math.pi * freq_hz
    return complex(L(1j * w if loop.is_continuous else np.exp(1j * w * loop.control_period_s)))


def _pair(ours_hz: np.ndarray, theirs_hz: np.ndarray) -> None:
    """Each python-control crossing has its own one of ours within 1 %.

    Ours may hold more (python-control's grid misses some next to lightly
    damped modes); the caller checks every one of ours on python-control's L.
    """
    used: set[int] = set()
    for f in np.sort(theirs_hz):
        free = [i for i in range(ours_hz.size) if i not in used]
        assert free, (ours_hz, theirs_hz)
        i = min(free, key=lambda j: abs(ours_hz[j] - f))
        assert abs(ours_hz[i] - f) <= 1e-2 * f, (f, ours_hz)
        used.add(i)


@pytest.mark.parametrize(("model", "loop", "g", "ki", "kind"), LOOPS)
def test_every_crossing_agrees_with_python_control(
    model: TwoMassParams, loop: LoopStructure, g: float, ki: float, kind: str | None
) -> None:
    gains = SpeedGains.from_relative_gain(model, g, ki=ki)
    comp = _compensator(kind, model, loop)
    ours: Margins = margins(model, loop, gains, comp)
    L = _control_loop(model, loop, gains, comp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # its 'frd' fallback notice
        gm, pm, _sm, w180, wc, _ws = control.stability_margins(L, returnall=True)
    w180 = np.asarray(w180, dtype=float)
    f180 = w180 / (2.0 * math.pi)
    fc = np.asarray(wc, dtype=float) / (2.0 * math.pi)
    # python-control's lists need choosing: its 'frd' fallback also reports
    # positive-real crossings (phase 0, e.g. at the antiresonance), and it may add
    # a near-DC one in loops with two integrators, and passes through the origin
    # (whole-sample FIR zeros). Keep negative-real crossings above a tenth of the
    # lowest plant frequency, then compare every one.
    s = 1j * w180 if loop.is_continuous else np.exp(1j * w180 * loop.control_period_s)
    response = np.array([complex(L(x)) for x in s])
    f_min = 0.1 * min(model.antiresonance_hz, model.resonance_hz)
    keep = (f180 > f_min) & (response.real < 0.0) & (np.abs(response) > 1e-5)
    f180, gm_db = f180[keep], 20.0 * np.log10(np.asarray(gm, dtype=float)[keep])
    # python-control's 'frd' fallback interpolates on its own grid, a little off
    # next to a lightly damped resonance: pair the sorted crossings one to one
    # (within 1 %), compare its margin where it found the same frequency, and
    # check each of ours exactly on python-control's own transfer function.
    assert ours.phase_crossings or ours.gain_crossings
    _pair(np.array([c.freq_hz for c in ours.phase_crossings]), f180)
    for c in ours.phase_crossings:
        lo = _response(L, loop, c.freq_hz * (1 - 1e-6))
        hi = _response(L, loop, c.freq_hz * (1 + 1e-6))
        at = _response(L, loop, c.freq_hz)
        assert at.real < 0.0 and (
            (lo.imag < 0.0) != (hi.imag < 0.0) or c.freq_hz == loop.nyquist_hz
        )
        assert c.margin == pytest.approx(-20.0 * math.log10(abs(at)), abs=1e-4)
    for f, g_db in zip(f180, gm_db, strict=True):
        close = [c for c in ours.phase_crossings if abs(c.freq_hz - f) < 1e-5 * f]
        if close and g_db < 40.0:  # deeper ones sit on a steep slope of |L|
            assert close[0].margin == pytest.approx(g_db, abs=0.05)
    _pair(np.array([c.freq_hz for c in ours.gain_crossings]), fc)
    for c in ours.gain_crossings:
        lc = _response(L, loop, c.freq_hz)
        assert abs(lc) == pytest.approx(1.0, abs=1e-6)
        assert c.margin == pytest.approx(
            math.remainder(math.degrees(np.angle(lc)) + 180, 360), abs=1e-4
        )
    for f, p_deg in zip(fc, np.asarray(pm, dtype=float), strict=True):
        close = [c for c in ours.gain_crossings if abs(c.freq_hz - f) < 1e-5 * f]
        if close:
            assert close[0].margin == pytest.approx(p_deg, abs=0.05)


@pytest.mark.parametrize(("model", "loop", "g", "ki", "kind"), LOOPS[:6])
def test_gain_margin_agrees_with_the_poles(
    model: TwoMassParams, loop: LoopStructure, g: float, ki: float, kind: str | None
) -> None:
    # For these loops (stable at the given gains) the upward gain margin is the
    # largest stable multiplier: the Nyquist and the pole analysis must agree.
    gains = SpeedGains.from_relative_gain(model, g, ki=ki)
    comp = _compensator(kind, model, loop)
    m = margins(model, loop, gains, comp)
    k = max_stable_gain_multiplier(model, loop, gains, comp)
    assert k > 1.0
    assert m.gain_margin_db == pytest.approx(20.0 * math.log10(k), abs=1e-3)


@pytest.mark.parametrize(("model", "loop", "g", "ki", "kind"), LOOPS[:6])
def test_stability_limit_agrees_with_python_control_poles(
    model: TwoMassParams, loop: LoopStructure, g: float, ki: float, kind: str | None
) -> None:
    gains = SpeedGains.from_relative_gain(model, g, ki=ki)
    comp = _compensator(kind, model, loop)
    k = max_stable_gain_multiplier(model, loop, gains, comp)
    L = _control_loop(model, loop, gains, comp)

    def worst_pole(factor: float) -> float:
        poles = control.feedback(L * (k * factor), 1).poles()
        return float(np.max(poles.real if loop.is_continuous else np.abs(poles) - 1.0))

    assert worst_pole(0.99) < 0.0 < worst_pole(1.01)
