"""The few ``scipy.signal`` routines identification runs on every capture, without it.

Importing ``scipy.signal`` costs about half a second of CPU (its peak finding pulls in
``scipy.stats``, which formats the docstrings of some hundred distributions), more
than the analysis of a ``tune --sim`` capture. Each function here gives what the
named ``scipy.signal`` call gives for the arguments identification passes (the tests
compare them); the rarely used rest (``chirp``, other windows) imports
``scipy.signal`` where it is called.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sp_fft
from scipy.linalg import expm

FloatArray = NDArray[np.float64]

#: Feedback taps of a maximum-length sequence per register length: scipy's table
#: (``scipy.signal.max_len_seq``), so that a seed gives the same PRBS as before.
_MLS_TAPS = {
    2: [1], 3: [2], 4: [3], 5: [3], 6: [5], 7: [6], 8: [7, 6, 1], 9: [5], 10: [7],
    11: [9], 12: [11, 10, 4], 13: [12, 11, 8], 14: [13, 12, 2], 15: [14],
    16: [15, 13, 4], 17: [14], 18: [11], 19: [18, 17, 14], 20: [17], 21: [19], 22: [21],
    23: [18], 24: [23, 22, 17], 25: [22], 26: [25, 24, 20], 27: [26, 25, 22], 28: [25],
    29: [27], 30: [29, 28, 7], 31: [28], 32: [31, 30, 10],
}  # fmt: skip


def max_len_seq(order: int, state: ArrayLike, length: int) -> NDArray[np.int8]:
    """The first ``length`` bits of a maximum-length sequence, 0/1.

    ``scipy.signal.max_len_seq(order, state=state, length=length)[0]``: a Fibonacci
    register of ``order`` bits started at ``state`` (shape (order,), not all zero).
    The bits obey s[i + n] = s[i] ^ s[i + t1] ^ ... (taps t); squaring the register's
    polynomial over GF(2) spaces that recurrence out (s[i + m n] likewise with the
    taps times m, m a power of 2), so the bits come in numpy blocks that double.
    """
    if order not in _MLS_TAPS:
        raise ValueError(f"order must be between 2 and 32, got {order}")
    n = order
    start = np.asarray(state, dtype=bool).astype(np.int8)
    if start.shape != (n,) or not start.any():
        raise ValueError("state must be order bits, not all zero")
    taps = _MLS_TAPS[n]
    seq = np.zeros(max(length, n), dtype=np.int8)
    seq[:n] = start
    known = n
    while known < length:
        # The largest m (a power of 2) whose spaced-out recurrence reaches back into the
        # known bits; m = 1 is the register itself, one bit at a time.
        m = 1
        while 2 * m * n <= known:
            m *= 2
        block = min(m * (n - max(taps)), length - known)
        lo = known - m * n
        new = seq[lo : lo + block].copy()
        for t in taps:
            new ^= seq[lo + m * t : lo + m * t + block]
        seq[known : known + block] = new
        known += block
    return seq[:length]


def hann(n_samples: int) -> FloatArray:
    """``scipy.signal.get_window("hann", n_samples)``: the periodic Hann window, shape (n,)."""
    if n_samples < 1:
        raise ValueError(f"a window needs at least one sample, got {n_samples}")
    if n_samples == 1:
        return np.ones(1)
    # scipy's general cosine window of n + 1 points less its last, in its order of sums.
    fac = np.linspace(-np.pi, np.pi, n_samples + 1)
    w = np.zeros(n_samples + 1)
    w += 0.5 * np.cos(0 * fac)
    w += 0.5 * np.cos(1 * fac)
    return w[:-1]


def get_window(window: str, n_samples: int) -> FloatArray:
    """A segment window by scipy's name: the Hann window here, any other from scipy."""
    if window == "hann":
        return hann(n_samples)
    from scipy import signal as sps  # the rare window: scipy's import only then

    return np.asarray(sps.get_window(window, n_samples), dtype=np.float64)


def analytic_signal(x: ArrayLike) -> NDArray[np.complex128]:
    """``scipy.signal.hilbert(x)`` of a real signal of shape (n,): x + j H{x}."""
    values = np.asarray(x, dtype=np.float64)
    n = values.shape[0]
    if n <= 0:
        raise ValueError("the signal needs at least one sample")
    spectrum = sp_fft.fft(values, n)
    if n % 2 == 0:
        spectrum[1 : n // 2] *= 2.0
        spectrum[n // 2 + 1 : n] = 0.0
    else:
        spectrum[1 : (n + 1) // 2] *= 2.0
        spectrum[(n + 1) // 2 : n] = 0.0
    return np.asarray(sp_fft.ifft(spectrum), dtype=np.complex128)


def peaks_by_prominence(x: ArrayLike, min_prominence: float) -> tuple[NDArray[np.intp], FloatArray]:
    """Local maxima of ``x`` (shape (n,)) standing at least ``min_prominence`` above their
    bases, and their prominences (in the units of ``x``).

    ``peaks, props = scipy.signal.find_peaks(x, prominence=min_prominence)``;
    ``peaks, props["prominences"]``: a flat top counts once, at its middle (the left
    one of two middles); a top touching either end of ``x`` is no peak; a base is the
    lowest point on each side before ``x`` rises above the peak (or turns NaN), the
    higher of the two sets the prominence.
    """
    values = np.ascontiguousarray(x, dtype=np.float64)
    if values.ndim != 1:
        raise ValueError("x must be one-dimensional")
    n = values.size
    if n < 3:
        return np.zeros(0, dtype=np.intp), np.zeros(0)
    # Runs of equal values (NaN never equals: each one its own run).
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    first = np.concatenate([[0], change])
    last = np.concatenate([change - 1, [n - 1]])
    level = values[first]
    top = np.zeros(first.size, dtype=bool)
    top[1:-1] = (level[:-2] < level[1:-1]) & (level[2:] < level[1:-1])
    peaks = ((first[top] + last[top]) // 2).astype(np.intp)
    prominences = np.empty(peaks.size)
    for k, peak in enumerate(peaks.tolist()):
        height = values[peak]
        # The bases' search stops where x is above the peak or not a number.
        stop_left = np.flatnonzero(~(values[:peak] <= height))
        lo = int(stop_left[-1]) + 1 if stop_left.size else 0
        stop_right = np.flatnonzero(~(values[peak + 1 :] <= height))
        hi = peak + 1 + int(stop_right[0]) if stop_right.size else n
        base = max(float(values[lo : peak + 1].min()), float(values[peak:hi].min()))
        prominences[k] = height - base
    keep = prominences >= min_prominence
    return peaks[keep], prominences[keep]


def companion(num: FloatArray, den: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(A, B, C) of the controllable canonical form of ``num / den``.

    ``den`` monic, the numerator of no higher degree; with D = the numerator's
    leading coefficient at equal degrees (else 0), what ``scipy.signal.tf2ss``
    returns, without its normalisation (the model is built per evaluation of a fit).
    """
    k = den.size
    b = np.concatenate([np.zeros(k - num.size), num])
    a = np.zeros((k - 1, k - 1))
    a[0] = -den[1:]
    a[1:, :-1] = np.eye(k - 2)
    b_in = np.zeros(k - 1)
    b_in[0] = 1.0
    return a, b_in, b[1:] - b[0] * den[1:]


def zoh_tf(
    num: FloatArray, den: FloatArray, sample_period_s: float
) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation of ``num / den`` (``den`` monic, coefficients in s).

    ``scipy.signal.cont2discrete((num, den), dt, method="zoh")[:2]`` with the numerator
    raveled: the canonical state space, one matrix exponential, back to a ratio of
    polynomials in z (numerator of the denominator's degree), shapes (n + 1,).
    """
    a, b, c = companion(num, den)
    n = a.shape[0]
    d = float(num[0]) if num.size == den.size else 0.0
    em = np.zeros((n + 1, n + 1))
    em[:n, :n], em[:n, n] = a, b
    ms = expm(sample_period_s * em)[:n, :]
    ad, bd = ms[:, :n], ms[:, n:]
    den_d: Any = np.poly(ad)
    num_d = np.poly(ad - bd @ c[None, :]) + (d - 1.0) * den_d
    return np.asarray(num_d, dtype=np.float64), np.asarray(den_d, dtype=np.float64)
