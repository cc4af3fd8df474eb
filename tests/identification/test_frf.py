"""Welch FRF and coherence, open loop and closed loop through the injected signal."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal as sps

from identification.errors import InsufficientDataError, InvalidSignalError
from identification.frf import closed_loop_frf, estimate_frf

DT = 1e-3
# A discrete resonant filter (its exact response is known at every frequency).
B, A = sps.cheby1(2, 3.0, [0.1, 0.3], btype="bandpass")


def test_h1_matches_a_known_filter_within_its_confidence() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal(40_000)
    y = sps.lfilter(B, A, x) + 0.05 * rng.standard_normal(x.size)
    frf = estimate_frf(x, y + 7.0, DT, resolution_hz=2.0)  # offset: a speed setpoint
    assert frf.resolution_hz == pytest.approx(2.0, rel=0.01)
    assert frf.n_averages > 30
    _, truth = sps.freqz(B, A, worN=frf.freq_hz, fs=1.0 / DT)
    strong = np.abs(truth) > 0.3
    err = np.abs(frf.response - truth) / np.abs(truth)
    assert np.median(err[strong]) < 0.05
    assert np.all(frf.coherence[strong] > 0.9)
    low, high = frf.magnitude_ci95()
    inside = (np.abs(truth) >= low * 0.97) & (np.abs(truth) <= high * 1.03)
    assert inside[strong].mean() > 0.85


def simulate_discrete_loop(kp: float, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """u = d - kp (y + noise); y = G(q) u with G a lightly damped discrete plant."""
    b, a = sps.cheby1(2, 3.0, 0.2)
    rng = np.random.default_rng(seed)
    d = rng.standard_normal(n)
    noise = 0.3 * rng.standard_normal(n)
    zi = np.zeros(max(len(a), len(b)) - 1)
    y = np.zeros(n)
    u = np.zeros(n)
    y_prev = 0.0
    for k in range(n):
        u[k] = d[k] - kp * (y_prev + noise[k - 1] if k else 0.0)
        out, zi = sps.lfilter(b, a, [u[k]], zi=zi)
        # One-sample delay around the loop keeps it causal.
        y_prev = out[0]
        y[k] = out[0] + noise[k]
    return d, u, y, b, a


def test_closed_loop_plant_is_unbiased_where_the_direct_estimate_is_not() -> None:
    kp = 0.8
    d, u, y, b, a = simulate_discrete_loop(kp, 30_000, seed=2)
    both = closed_loop_frf(d, u, y, DT, resolution_hz=4.0)
    _, g = sps.freqz(b, a, worN=both.plant.freq_hz, fs=1.0 / DT)
    direct = estimate_frf(u, y, DT, resolution_hz=4.0)
    band = (both.plant.freq_hz > 20) & (both.plant.freq_hz < 150)
    err_cl = np.median(np.abs(both.plant.response[band] / g[band] - 1.0))
    err_direct = np.median(np.abs(direct.response[band] / g[band] - 1.0))
    assert err_cl < 0.05
    assert err_direct > 2 * err_cl
    # L = S_dd / S_du - 1: the loop kp * G * z^-1 at the injection point.
    z = np.exp(2j * np.pi * both.open_loop.freq_hz * DT)
    loop = kp * g / z
    assert np.median(np.abs(both.open_loop.response[band] / loop[band] - 1.0)) < 0.05


def test_frf_refuses_unusable_input() -> None:
    x = np.random.default_rng(0).standard_normal(1000)
    with pytest.raises(InvalidSignalError, match="NaN"):
        estimate_frf(x, np.r_[x[:-1], np.inf], DT)
    with pytest.raises(InvalidSignalError, match="different lengths"):
        estimate_frf(x, x[:-5], DT)
    with pytest.raises(InvalidSignalError, match="constant"):
        estimate_frf(x, np.ones_like(x), DT)
    with pytest.raises(InsufficientDataError, match=r"resolution of 0\.5 Hz"):
        estimate_frf(x, x, DT, resolution_hz=0.5)
    with pytest.raises(InsufficientDataError, match="segment"):
        estimate_frf(x, x, DT, resolution_hz=1.1)
    with pytest.raises(InvalidSignalError, match="sample period"):
        estimate_frf(x, x, 0.0)
