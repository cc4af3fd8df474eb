"""A measured gain margin scatters as its record allows, and verify's agreement knows it.

A large gain margin is a small loop gain, measured as S_dd/S_du - 1 of two nearly
equal numbers: its scatter is that of S_du magnified by |1 + L| / |L|. The verdict
must not call that scatter a model error (the flaky "disagree by more than 2 dB" of a
28 dB margin read through a coarse sensor), and must still catch a real mismatch.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.signal import lfilter

from identification.frf import closed_loop_frf
from tuner.commissioning.analysis import (
    gain_margin_std_db,
    margins_agree,
    mismatch_tolerance_db,
    phase_margin_std_deg,
)
from tuner.commissioning.options import VerifyOptions
from tuner.commissioning.verify import verdict
from tuner.design.margins import margins_from_frf

from .test_verdict import GOOD_MEASURED, GOOD_MODEL, WIDE

PERIOD_S = 1e-3
POLE = 0.95


def true_gain_margin_db(k: float) -> float:
    """GM of L(z) = k z^-2 / (1 - a z^-1), computed on a dense grid (not by the tool)."""
    z = np.exp(1j * np.linspace(1e-4, math.pi, 400_001))
    loop = k * z**-2 / (1.0 - POLE / z)
    i = int(np.argmin(np.abs(np.angle(loop) + math.pi)))
    return -20.0 * math.log10(abs(loop[i]))


def true_phase_margin_deg(k: float) -> float:
    """PM of the same loop on a dense grid (not by the tool)."""
    z = np.exp(1j * np.linspace(1e-5, math.pi, 400_001))
    loop = k * z**-2 / (1.0 - POLE / z)
    i = int(np.argmin(np.abs(np.abs(loop) - 1.0)))
    return 180.0 + math.degrees(float(np.angle(loop[i])))


def experiment(k: float, noise: float, seed: int, n: int = 16_384):  # type: ignore[no-untyped-def]
    """One injected-offset experiment on that loop: the measured open loop and its margins."""
    rng = np.random.default_rng(seed)
    d = 0.1 * np.sign(rng.standard_normal(n))
    sensor = noise * rng.standard_normal(n)
    # C = k, P = z^-2 / (1 - a z^-1): u = S (d - C n), y = P u + n.
    u = lfilter([1.0, -POLE], [1.0, -POLE, k], d - k * sensor)
    y = lfilter([0.0, 0.0, 1.0], [1.0, -POLE], u) + sensor
    ol = closed_loop_frf(d, u, y, PERIOD_S).open_loop
    return ol, margins_from_frf(ol.freq_hz, ol.response, ol.coherence, 0.8)


def measure(k: float, noise: float, seed: int) -> tuple[float, float]:
    """(measured GM dB, its predicted std dB) of one experiment."""
    ol, m = experiment(k, noise, seed)
    return m.gain_margin_db, gain_margin_std_db(ol, m.gm_freq_hz)


def measure_pm(k: float, noise: float, seed: int) -> tuple[float, float]:
    """(measured PM deg, its predicted std deg) of one experiment."""
    ol, m = experiment(k, noise, seed)
    return m.phase_margin_deg, phase_margin_std_deg(ol, m.pm_freq_hz)


def test_the_predicted_scatter_is_the_scatter_seen_over_repeat_experiments() -> None:
    k = 0.002  # a 54 dB margin: |L| 0.002 at the phase crossover
    truth = true_gain_margin_db(k)
    runs = np.array([measure(k, 0.002, seed) for seed in range(30)])
    assert np.all(np.isfinite(runs))
    seen = float(np.std(runs[:, 0] - truth))
    predicted = float(np.median(runs[:, 1]))
    assert 0.5 * seen <= predicted <= 2.0 * seen, (seen, predicted)
    # Ten times the sensor noise, ten times the scatter: the std follows the record.
    noisy = np.array([measure(k, 0.02, seed)[1] for seed in range(5)])
    assert float(np.median(noisy)) > 5.0 * predicted


def test_the_phase_margin_scatters_as_predicted() -> None:
    # k 0.1: gain crossover at 14 Hz, PM 112 deg; verify shows the measured PM +-1.96 std.
    truth = true_phase_margin_deg(0.1)
    runs = np.array([measure_pm(0.1, 0.05, seed) for seed in range(30)])
    assert np.all(np.isfinite(runs))
    seen = float(np.std(runs[:, 0] - truth))
    predicted = float(np.median(runs[:, 1]))
    assert 0.5 * seen <= predicted <= 2.0 * seen, (seen, predicted)
    noisy = np.array([measure_pm(0.1, 0.2, seed)[1] for seed in range(5)])
    assert float(np.median(noisy)) > 2.5 * predicted


def test_a_small_margin_scatters_far_less_than_a_large_one() -> None:
    # The same noise on the torque demand (C n = k n) at both gains.
    small = np.median([measure(0.4, 0.001, seed)[1] for seed in range(5)])
    large = np.median([measure(0.02, 0.02, seed)[1] for seed in range(5)])
    assert true_gain_margin_db(0.4) < 10.0 < 30.0 < true_gain_margin_db(0.02)
    assert large > 5.0 * small


def test_the_tolerance_adds_the_scatter_to_the_allowed_model_error() -> None:
    assert mismatch_tolerance_db(2.0, math.nan) == 2.0
    assert mismatch_tolerance_db(2.0, 0.0) == 2.0
    tol = mismatch_tolerance_db(2.0, 1.0)
    assert tol == math.hypot(2.0, 1.96)
    # 27.97 measured vs 30.03 as measured: a model error at 2 dB, not at +-1 dB (1 sigma).
    assert not margins_agree(30.03, 27.97, 2.0)
    assert margins_agree(30.03, 27.97, tol)
    # A real mismatch stays one.
    assert not margins_agree(30.03, 24.0, tol)
    # A margin measured no better than +-13 dB cannot vouch for the model: capped at 3x.
    assert mismatch_tolerance_db(2.0, 6.7) == 6.0
    assert not margins_agree(30.0, 16.6, mismatch_tolerance_db(2.0, 6.7))


# The verdict tests' well-margined loop, with a 30 dB model margin measured as 24 dB.
MODEL = dataclasses.replace(GOOD_MODEL, gain_margin_db=30.0)
MEASURED = dataclasses.replace(GOOD_MEASURED, gain_margin_db=24.0)


def test_a_failed_agreement_names_the_tolerance_it_used() -> None:
    opts = VerifyOptions()
    _, reasons, _ = verdict(MODEL, MEASURED, WIDE, False, 0.003, opts, 2.8)
    assert reasons == [
        "model and measurement disagree by more than 2.8 dB in gain margin (2 dB allowed, "
        "widened by the measurement's own scatter)"
    ]
    _, reasons, _ = verdict(MODEL, MEASURED, WIDE, False, 0.003, opts)
    assert reasons == ["model and measurement disagree by more than 2 dB in gain margin"]
