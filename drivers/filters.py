"""Biquad filters of drives' torque references: the RBJ audio EQ cookbook formulas.

Pure maths (numpy only), one home for the host's design and margins and for
the virtual drive's firmware, which may import nothing else of the drivers.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

#: Biquad types and their usual drive enumeration (Ingenia: CL_CUR_REF_FILTERn_TYPE).
BIQUAD_TYPES = (
    "off",
    "low_pass",
    "high_pass",
    "band_pass",
    "peak",
    "notch",
    "low_shelf",
    "high_shelf",
)


def biquad_coefficients(
    type_name: str, frequency_hz: float, q: float, gain_db: float, rate_hz: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Coefficients of one biquad by the RBJ audio EQ cookbook (bilinear, warped at f0).

    Parameters
    ----------
    type_name : str
        One of :data:`BIQUAD_TYPES`; ``"off"`` is the identity filter.
    frequency_hz : float
        Centre / corner frequency, Hz, in (0, rate_hz / 2).
    q : float
        Quality factor (> 0).
    gain_db : float
        Gain of ``peak``, ``low_shelf`` and ``high_shelf``, dB (ignored by the others).
    rate_hz : float
        Rate at which the filter runs, Hz.

    Returns
    -------
    b, a : numpy.ndarray
        Numerator and denominator in powers of z^-1, three each, ``a[0] == 1``.

    Raises
    ------
    ValueError
        Unknown type, or a frequency, Q or rate out of range (not finite, <= 0, above Nyquist).
    """
    if type_name not in BIQUAD_TYPES:
        raise ValueError(f"unknown biquad type {type_name!r} (one of {', '.join(BIQUAD_TYPES)})")
    if type_name == "off":
        return np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    for name, value in (("frequency", frequency_hz), ("Q", q), ("rate", rate_hz)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"biquad {name} must be a positive number, got {value!r}")
    if not math.isfinite(gain_db):
        raise ValueError(f"biquad gain must be finite, got {gain_db!r} dB")
    if frequency_hz >= rate_hz / 2.0:
        raise ValueError(
            f"biquad frequency {frequency_hz:g} Hz is not below the Nyquist frequency "
            f"{rate_hz / 2.0:g} Hz"
        )
    w0 = 2.0 * math.pi * frequency_hz / rate_hz
    cw, sw = math.cos(w0), math.sin(w0)
    alpha = sw / (2.0 * q)
    big_a = 10.0 ** (gain_db / 40.0)
    if type_name == "low_pass":
        b = [(1.0 - cw) / 2.0, 1.0 - cw, (1.0 - cw) / 2.0]
        a = [1.0 + alpha, -2.0 * cw, 1.0 - alpha]
    elif type_name == "high_pass":
        b = [(1.0 + cw) / 2.0, -(1.0 + cw), (1.0 + cw) / 2.0]
        a = [1.0 + alpha, -2.0 * cw, 1.0 - alpha]
    elif type_name == "band_pass":  # constant 0 dB peak gain
        b = [alpha, 0.0, -alpha]
        a = [1.0 + alpha, -2.0 * cw, 1.0 - alpha]
    elif type_name == "notch":
        b = [1.0, -2.0 * cw, 1.0]
        a = [1.0 + alpha, -2.0 * cw, 1.0 - alpha]
    elif type_name == "peak":
        b = [1.0 + alpha * big_a, -2.0 * cw, 1.0 - alpha * big_a]
        a = [1.0 + alpha / big_a, -2.0 * cw, 1.0 - alpha / big_a]
    else:
        root = 2.0 * math.sqrt(big_a) * alpha
        ap, am = big_a + 1.0, big_a - 1.0
        if type_name == "low_shelf":
            b = [
                big_a * (ap - am * cw + root),
                2.0 * big_a * (am - ap * cw),
                big_a * (ap - am * cw - root),
            ]
            a = [ap + am * cw + root, -2.0 * (am + ap * cw), ap + am * cw - root]
        else:  # high_shelf
            b = [
                big_a * (ap + am * cw + root),
                -2.0 * big_a * (am + ap * cw),
                big_a * (ap + am * cw - root),
            ]
            a = [ap - am * cw + root, 2.0 * (am - ap * cw), ap - am * cw - root]
    a0 = a[0]
    return np.array(b, dtype=float) / a0, np.array(a, dtype=float) / a0
