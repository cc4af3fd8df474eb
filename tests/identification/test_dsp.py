"""identification._dsp gives what the scipy.signal calls it stands in for give."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy import signal as sps

from identification import _dsp
from identification._models import plant_tf


@pytest.mark.parametrize("order", range(2, 25))
def test_max_len_seq_is_scipys_sequence(order: int) -> None:
    rng = np.random.default_rng(order)
    state = rng.integers(0, 2, order).astype(np.int8)
    state[0] = 1
    length = min(2**order - 1, 300_000)
    for n in (1, order, length // 3 + 1, length):
        expected, _ = sps.max_len_seq(order, state=state, length=n)
        np.testing.assert_array_equal(_dsp.max_len_seq(order, state, n), expected)


def test_max_len_seq_refuses_an_empty_register() -> None:
    with pytest.raises(ValueError, match="not all zero"):
        _dsp.max_len_seq(5, np.zeros(5), 10)


@pytest.mark.parametrize("n", [1, 2, 7, 256, 1001])
def test_hann_is_scipys_window(n: int) -> None:
    np.testing.assert_array_equal(_dsp.get_window("hann", n), sps.get_window("hann", n))
    np.testing.assert_array_equal(_dsp.get_window("hamming", n), sps.get_window("hamming", n))


def test_a_window_of_no_samples_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one sample"):
        _dsp.get_window("hann", 0)


@pytest.mark.parametrize("n", [1, 2, 9, 1000, 1001])
def test_analytic_signal_is_scipys_hilbert(n: int) -> None:
    x = np.random.default_rng(n).normal(size=n)
    np.testing.assert_array_equal(_dsp.analytic_signal(x), sps.hilbert(x))


def _scipy_peaks(x: np.ndarray, p: float) -> tuple[np.ndarray, np.ndarray]:
    peaks, props = sps.find_peaks(x, prominence=p)
    return peaks, props["prominences"]


@pytest.mark.parametrize("seed", range(6))
def test_peaks_are_scipys_on_noise_plateaus_and_nans(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.round(rng.normal(size=2000) * 3.0) / 3.0  # many flat tops and flat bases
    x[rng.integers(0, x.size, 5)] = np.nan
    x[:3] = 5.0  # a top at the start is no peak
    x[-4:] = 4.0  # nor one at the end
    x = x + np.where(np.arange(x.size) % 500 == 250, 20.0, 0.0)
    for p in (0.0, 0.5, 3.0, 15.0):
        with np.errstate(invalid="ignore"):
            expected = _scipy_peaks(x, p)
        got = _dsp.peaks_by_prominence(x, p)
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])


def test_peaks_of_a_resonance_curve() -> None:
    f = np.linspace(1.0, 500.0, 4000)
    level_db = 20 * np.log10(np.abs(1.0 / (1.0 - (f / 150.0) ** 2 + 0.02j * f / 150.0)))
    peaks, prom = _dsp.peaks_by_prominence(level_db, 6.0)
    assert f[peaks] == pytest.approx([150.0], abs=0.2)
    np.testing.assert_array_equal(prom, _scipy_peaks(level_db, 6.0)[1])
    assert _dsp.peaks_by_prominence([1.0, 2.0], 0.0)[0].size == 0


@pytest.mark.parametrize("feedback", ["motor", "load"])
@pytest.mark.parametrize("lag", [None, 3000.0])
def test_zoh_is_scipys_cont2discrete(feedback: str, lag: float | None) -> None:
    num, den = plant_tf(6e-4, 8e-4, 350.0, 4e-3, feedback, lag, 2e-4)
    numd, dend, _ = sps.cont2discrete((num, den), 1e-3, method="zoh")
    got_num, got_den = _dsp.zoh_tf(num, den, 1e-3)
    np.testing.assert_array_equal(got_num, np.ravel(numd))
    np.testing.assert_array_equal(got_den, dend)


def test_companion_is_scipys_tf2ss() -> None:
    num, den = np.array([0.5, 0.0, 0.5]), np.array([1.0, 0.0, 0.0])
    a, b, c = _dsp.companion(num, den)
    sa, sb, sc, sd = sps.tf2ss(num, den)
    np.testing.assert_array_equal(a, sa)
    np.testing.assert_array_equal(b, sb[:, 0])
    np.testing.assert_array_equal(c, sc[0])
    assert sd[0, 0] == num[0]


def test_identification_imports_no_scipy_signal() -> None:
    # The point of the module: a command that identifies does not pay scipy.signal's
    # import (scipy.stats with it).
    code = (
        "import sys, identification.identify, identification.uncertainty, tuner.cli.tune;"
        "print(sorted(m for m in ('scipy.signal', 'scipy.stats') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
