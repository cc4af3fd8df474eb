"""The RBJ cookbook biquads against an independent computation: scipy's bilinear
transform of the cookbook's analog prototypes, pre-warped at the centre frequency, and
the analytic gains the cookbook states."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from drivers.filters import BIQUAD_TYPES
from drivers.profile import biquad_coefficients

RATE_HZ = 8000.0


def _analog_prototype(kind: str, q: float, gain_db: float) -> tuple[list[float], list[float]]:
    """H(s) of the cookbook for a normalised frequency (s in units of w0)."""
    a = 10.0 ** (gain_db / 40.0)
    r = math.sqrt(a)
    return {
        "low_pass": ([1.0], [1.0, 1.0 / q, 1.0]),
        "high_pass": ([1.0, 0.0, 0.0], [1.0, 1.0 / q, 1.0]),
        "band_pass": ([1.0 / q, 0.0], [1.0, 1.0 / q, 1.0]),
        "notch": ([1.0, 0.0, 1.0], [1.0, 1.0 / q, 1.0]),
        "peak": ([1.0, a / q, 1.0], [1.0, 1.0 / (a * q), 1.0]),
        "low_shelf": ([a, a * r / q, a * a], [a, r / q, 1.0]),
        "high_shelf": ([a * a, a * r / q, a], [1.0, r / q, a]),
    }[kind]


def _reference(kind: str, f_hz: float, q: float, gain_db: float) -> tuple[np.ndarray, np.ndarray]:
    # Pre-warped so that the bilinear map puts the analog w0 at the digital f0.
    w_warped = 2.0 * RATE_HZ * math.tan(math.pi * f_hz / RATE_HZ)
    b, a = _analog_prototype(kind, q, gain_db)
    n = max(len(b), len(a)) - 1
    b_s = [c / w_warped ** (len(b) - 1 - i) for i, c in enumerate(b)]
    a_s = [c / w_warped ** (len(a) - 1 - i) for i, c in enumerate(a)]
    bz, az = signal.bilinear(b_s, a_s, fs=RATE_HZ)
    bz = np.concatenate([np.zeros(n + 1 - len(bz)), bz]) if len(bz) < n + 1 else bz
    return bz / az[0], az / az[0]


@pytest.mark.parametrize("kind", [t for t in BIQUAD_TYPES if t != "off"])
@pytest.mark.parametrize(("f_hz", "q", "gain_db"), [(40.0, 0.7, -20.0), (157.0, 3.0, 6.0)])
def test_coefficients_equal_the_bilinear_transform_of_the_prototype(
    kind: str, f_hz: float, q: float, gain_db: float
) -> None:
    b, a = biquad_coefficients(kind, f_hz, q, gain_db, RATE_HZ)
    b_ref, a_ref = _reference(kind, f_hz, q, gain_db)
    assert a[0] == 1.0
    np.testing.assert_allclose(a, a_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b, b_ref, rtol=1e-9, atol=1e-12)


def _gain_at(b: np.ndarray, a: np.ndarray, f_hz: float) -> complex:
    _, h = signal.freqz(b, a, worN=[f_hz], fs=RATE_HZ)
    return complex(h[0])


def test_analytic_gains_of_the_cookbook() -> None:
    f0 = 200.0
    # Notch: zero at f0, unity at DC; its numerator is scipy's iirnotch numerator.
    b, a = biquad_coefficients("notch", f0, 5.0, 0.0, RATE_HZ)
    assert abs(_gain_at(b, a, f0)) < 1e-9
    assert abs(_gain_at(b, a, 0.0)) == pytest.approx(1.0)
    b_scipy, _ = signal.iirnotch(f0, 5.0, fs=RATE_HZ)
    np.testing.assert_allclose(b / b[0], b_scipy / b_scipy[0], rtol=1e-12)
    # Peak: 10^(gain/20) at f0, unity far away.
    b, a = biquad_coefficients("peak", f0, 2.0, -12.0, RATE_HZ)
    assert abs(_gain_at(b, a, f0)) == pytest.approx(10 ** (-12.0 / 20.0), rel=1e-9)
    assert abs(_gain_at(b, a, 0.0)) == pytest.approx(1.0)
    # Band pass (0 dB peak): 1 at f0, 0 at DC.
    b, a = biquad_coefficients("band_pass", f0, 2.0, 0.0, RATE_HZ)
    assert abs(_gain_at(b, a, f0)) == pytest.approx(1.0, rel=1e-9)
    assert abs(_gain_at(b, a, 0.0)) < 1e-12
    # Low pass: Q at f0 (the cookbook's resonance), 1 at DC, 0 at Nyquist.
    b, a = biquad_coefficients("low_pass", f0, 0.7071, 0.0, RATE_HZ)
    assert abs(_gain_at(b, a, f0)) == pytest.approx(0.7071, rel=1e-9)
    assert abs(_gain_at(b, a, RATE_HZ / 2)) < 1e-9
    # Shelves: 10^(gain/20) on their side, 1 on the other.
    b, a = biquad_coefficients("low_shelf", f0, 0.7071, 6.0, RATE_HZ)
    assert abs(_gain_at(b, a, 0.0)) == pytest.approx(10 ** (6.0 / 20.0), rel=1e-9)
    assert abs(_gain_at(b, a, RATE_HZ / 2)) == pytest.approx(1.0, rel=1e-9)
    b, a = biquad_coefficients("high_shelf", f0, 0.7071, 6.0, RATE_HZ)
    assert abs(_gain_at(b, a, 0.0)) == pytest.approx(1.0, rel=1e-9)
    assert abs(_gain_at(b, a, RATE_HZ / 2)) == pytest.approx(10 ** (6.0 / 20.0), rel=1e-9)


def test_off_is_the_identity_and_bad_settings_are_refused() -> None:
    b, a = biquad_coefficients("off", 1.0, 1.0, 0.0, RATE_HZ)
    assert list(b) == [1.0, 0.0, 0.0] and list(a) == [1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="unknown biquad type 'comb'"):
        biquad_coefficients("comb", 100.0, 1.0, 0.0, RATE_HZ)
    with pytest.raises(ValueError, match="not below the Nyquist frequency 4000 Hz"):
        biquad_coefficients("notch", 4000.0, 1.0, 0.0, RATE_HZ)
    with pytest.raises(ValueError, match="Q must be a positive number"):
        biquad_coefficients("notch", 100.0, 0.0, 0.0, RATE_HZ)
    with pytest.raises(ValueError, match="gain must be finite"):
        biquad_coefficients("peak", 100.0, 1.0, math.inf, RATE_HZ)
