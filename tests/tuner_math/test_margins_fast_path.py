"""The fast margins path against a dense brute-force evaluation of the same loops.

The reference here shares nothing with :mod:`tuner.design.margins` but the
model's continuous state space: its own ZOH (matrix exponential), the plant
and the compensator each solved per frequency from their state spaces, the PI
and the delay written out, on a grid three times denser than the analysis
grid, crossings by linear interpolation. GM, PM and the stability limit
G_max of random loops must agree to 1e-3 (relative).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from identification.twomass import TwoMassParams
from tuner.design.compensators import design_fir, design_notch
from tuner.design.loop import (
    Compensator,
    LoopStructure,
    SpeedGains,
    plant_state_space,
)
from tuner.design.margins import margins, max_relative_gain_p, max_stable_gain_multiplier

POINTS_PER_DECADE = 10_000
RTOL = 1e-3


def _random_case(seed: int) -> tuple[TwoMassParams, LoopStructure, SpeedGains, str]:
    rng = np.random.default_rng(seed)
    jm = float(10.0 ** rng.uniform(-3.5, -2.5))
    jl = jm * float(10.0 ** rng.uniform(-0.3, 0.7))
    resonance_hz = float(10.0 ** rng.uniform(math.log10(40.0), math.log10(400.0)))
    # omega_p^2 = ks (1/jm + 1/jl)
    ks = (2.0 * math.pi * resonance_hz) ** 2 / (1.0 / jm + 1.0 / jl)
    kv = float(rng.uniform(0.002, 0.02)) * 2.0 * math.sqrt(ks * jm * jl / (jm + jl))
    model = TwoMassParams(jm=jm, jl=jl, ks=ks, kv=kv)
    loop = LoopStructure(
        feedback="load" if rng.random() < 0.3 else "motor",
        computation_delay_samples=int(rng.integers(0, 2)),
    )
    kp = float(rng.uniform(0.03, 0.3)) * model.j_total * model.omega_p_rad_s
    gains = SpeedGains(kp=kp, ki=kp * kp / (5.0 * model.j_total))
    kind = ("none", "fir", "notch")[seed % 3]
    return model, loop, gains, kind


def _compensator(kind: str, model: TwoMassParams, loop: LoopStructure) -> Compensator | None:
    if kind == "fir":
        return design_fir(model, loop).compensator
    if kind == "notch":
        return design_notch(model, loop)
    return None


def _ss_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, z: np.ndarray):
    n = A.shape[0]
    if n == 0:
        return np.full(z.shape, D[0, 0], dtype=complex)
    M = z[:, None, None] * np.eye(n)[None] - A[None]
    x = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (z.size, n, 1)))
    return (C @ x)[:, 0, 0] + D[0, 0]


def _impulse_response(A, B, C, D, max_samples: int = 5000) -> np.ndarray:
    """``D, CB, CAB, ...`` until it has died out (an FIR: exactly its taps)."""
    h = [D[0, 0]]
    x = B[:, 0]
    for _ in range(max_samples):
        h.append(float(C[0] @ x))
        x = A @ x
        if not np.any(x) or (len(h) > A.shape[0] + 1 and np.max(np.abs(h[-50:])) < 1e-18):
            break
    return np.asarray(h)


def _brute_force_loop(model, loop, gains, comp, f_hz):
    T = loop.control_period_s
    A, B, C, _ = plant_state_space(model, loop)
    n = A.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n:] = A, B
    phi = scipy.linalg.expm(aug * T)
    z = np.exp(2j * np.pi * f_hz * T)
    plant = _ss_response(phi[:n, :n], phi[:n, n:], C, np.zeros((1, 1)), z)
    pi = gains.kp + gains.ki * T / (1.0 - 1.0 / z)
    if comp is None:
        w = np.ones(z.shape, dtype=complex)
    else:  # the impulse response of its state space, summed
        h = _impulse_response(*comp.state_space(T))
        w = np.polyval(h[::-1], 1.0 / z)
    return pi * w * z ** (-loop.computation_delay_samples) * plant


def _brute_force_margins(model, loop, gains, comp) -> tuple[list[float], float]:
    """Phase-crossing gains |L| (ascending frequency) and the phase margin, deg."""
    f_lo = 1e-3 * min(model.antiresonance_hz, model.resonance_hz)
    f_hi = loop.nyquist_hz * (1.0 - 1e-9)
    n = int(math.log10(f_hi / f_lo) * POINTS_PER_DECADE)
    f = np.logspace(math.log10(f_lo), math.log10(f_hi), n)
    L = _brute_force_loop(model, loop, gains, comp, f)
    l_nyquist = _brute_force_loop(model, loop, gains, comp, np.array([loop.nyquist_hz]))[0]
    crossing_gains = []
    im = L.imag
    for i in np.nonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0)[0]:
        t = im[i] / (im[i] - im[i + 1])
        lc = L[i] + t * (L[i + 1] - L[i])
        if lc.real < -1e-6:
            crossing_gains.append(abs(lc.real))
    if l_nyquist.real < 0.0:  # L is real there
        crossing_gains.append(abs(l_nyquist.real))
    logmag = np.log(np.abs(L))
    pms = []
    for i in np.nonzero(np.sign(logmag[:-1]) * np.sign(logmag[1:]) < 0)[0]:
        t = logmag[i] / (logmag[i] - logmag[i + 1])
        ph = np.angle(L[i]) + t * np.angle(L[i + 1] / L[i])
        pms.append((math.degrees(ph) + 360.0) % 360.0 - 180.0)
    pm = min(pms, key=abs) if pms else math.inf
    return crossing_gains, pm


@pytest.mark.parametrize("seed", range(6))
def test_fast_margins_match_a_dense_brute_force(seed: int) -> None:
    model, loop, gains, kind = _random_case(seed)
    comp = _compensator(kind, model, loop)
    m = margins(model, loop, gains, comp)
    crossing_gains, pm_ref = _brute_force_margins(model, loop, gains, comp)
    assert m.closed_loop_stable, "the random cases are low-gain, stable loops"
    below_one = [g for g in crossing_gains if g < 1.0]
    assert len(m.phase_crossings) == len(crossing_gains)
    gm_ref_gain = max(below_one)  # smallest positive GM = largest |L| below 1
    np.testing.assert_allclose(10.0 ** (-m.gain_margin_db / 20.0), gm_ref_gain, rtol=RTOL)
    np.testing.assert_allclose(m.phase_margin_deg, pm_ref, rtol=RTOL)
    if len(below_one) == len(crossing_gains):
        # No crossing outside -1 at these gains: raising them, the first one to reach
        # -1 is the stability limit.
        k_star = max_stable_gain_multiplier(model, loop, gains, comp)
        np.testing.assert_allclose(k_star, 1.0 / gm_ref_gain, rtol=RTOL)


@pytest.mark.parametrize("seed", range(6, 9))
def test_fast_g_max_of_a_p_controller_matches_the_brute_force(seed: int) -> None:
    model, loop, _, kind = _random_case(seed)
    comp = _compensator(kind, model, loop)
    unit = SpeedGains.from_relative_gain(model, 1.0)
    crossing_gains, _ = _brute_force_margins(model, loop, unit, comp)
    # At G = 1 the crossing furthest out reaches -1 first as the gain rises from zero.
    g_max_ref = 1.0 / max(crossing_gains)
    np.testing.assert_allclose(max_relative_gain_p(model, loop, comp), g_max_ref, rtol=RTOL)
