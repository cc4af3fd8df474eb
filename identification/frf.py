"""Frequency response and coherence by Welch averaging, closed-loop aware.

API
---
``estimate_frf(excitation, output, sample_period_s, *, resolution_hz=None,
window="hann", overlap=0.5) -> Frf``
    H1 = S_xy / S_xx and coherence of ``output`` against ``excitation``.
``closed_loop_frf(injected_nm, torque_nm, speed_rad_s, sample_period_s, *,
resolution_hz=None, ...) -> ClosedLoopFrf``
    Plant P = S_dy / S_du (speed per torque, through the injected offset d,
    unbiased by the loop's feedback of noise), open loop L = S_dd / S_du - 1 and
    the closed loop's speed per injected torque T_dy = S_dy / S_dd.

:class:`Frf` (frozen): ``freq_hz`` (n,), ``response`` complex (n,),
``coherence`` (n,), ``n_averages``, ``relative_std`` (n,) (standard deviation of
the complex estimate over its magnitude), ``sample_period_s``; helpers
``magnitude_db``, ``phase_deg``, ``magnitude_ci95()``, ``band(f1, f2)``.
The DC bin is dropped. Signals are detrended per segment (speed setpoint and
drift do not leak into the estimate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from identification._dsp import get_window
from identification._signals import as_signal, check_period, same_length
from identification.errors import InsufficientDataError

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

#: Fewest Welch segments accepted: below this the coherence means nothing.
MIN_AVERAGES = 2
#: Samples of the segments transformed at once (about 2 MB of float64 per signal).
_BATCH_SAMPLES = 1 << 18


@dataclass(frozen=True, eq=False)
class Frf:
    """A measured frequency response with its per-frequency uncertainty.

    Attributes
    ----------
    freq_hz : ndarray of float, shape (n,)
        Frequencies, Hz (DC excluded).
    response : ndarray of complex, shape (n,)
        Response, output unit per input unit ((rad/s)/(N m) for a plant).
    coherence : ndarray of float, shape (n,)
        Magnitude-squared coherence, 0..1, of the estimate.
    n_averages : int
        Number of Welch segments averaged.
    relative_std : ndarray of float, shape (n,)
        Standard deviation of ``response`` over ``abs(response)`` (from
        coherence and averages: sqrt((1 - g2) / (2 n g2))). ``inf`` where the
        coherence is zero.
    sample_period_s : float
        Sample period of the data, s.
    """

    freq_hz: FloatArray
    response: ComplexArray
    coherence: FloatArray
    n_averages: int
    relative_std: FloatArray
    sample_period_s: float

    @property
    def resolution_hz(self) -> float:
        """Bin spacing, Hz."""
        return float(self.freq_hz[1] - self.freq_hz[0]) if self.freq_hz.size > 1 else math.nan

    @property
    def magnitude_db(self) -> FloatArray:
        """20 log10 |response|, dB, shape (n,)."""
        return np.asarray(20.0 * np.log10(np.abs(self.response) + 1e-300), dtype=np.float64)

    @property
    def phase_deg(self) -> FloatArray:
        """Unwrapped phase, degrees, shape (n,)."""
        return np.asarray(np.degrees(np.unwrap(np.angle(self.response))), dtype=np.float64)

    def magnitude_ci95(self) -> tuple[FloatArray, FloatArray]:
        """Approximate 95% interval of |response| per bin, shape (n,) each."""
        mag = np.abs(self.response)
        half = 1.96 * self.relative_std * mag
        return np.maximum(mag - half, 0.0), mag + half

    def band(self, low_hz: float, high_hz: float) -> Frf:
        """The bins with ``low_hz <= freq_hz <= high_hz``."""
        keep = (self.freq_hz >= low_hz) & (self.freq_hz <= high_hz)
        return Frf(
            self.freq_hz[keep],
            self.response[keep],
            self.coherence[keep],
            self.n_averages,
            self.relative_std[keep],
            self.sample_period_s,
        )


@dataclass(frozen=True, eq=False)
class ClosedLoopFrf:
    """The two responses of a closed-loop experiment.

    Attributes
    ----------
    plant : Frf
        P = S_dy / S_du, speed per total torque demand, (rad/s)/(N m).
    open_loop : Frf
        L = S_dd / S_du - 1 (dimensionless) at the injection point.
    speed_per_injected : Frf or None
        T_dy = S_dy / S_dd, the closed loop's speed per injected torque, (rad/s)/(N m),
        with the coherence of d->y: it stays coherent where the loop suppresses the
        torque at a resonance (which ``plant`` then measures poorly).
    """

    plant: Frf
    open_loop: Frf
    speed_per_injected: Frf | None = None


def _segment_length(n: int, sample_period_s: float, resolution_hz: float | None) -> int:
    if resolution_hz is None:
        # About eight 50%-overlapped Hann segments: a fair variance/resolution compromise.
        return max(16, n // 4)
    if not (math.isfinite(resolution_hz) and resolution_hz > 0.0):
        raise InsufficientDataError(f"resolution must be positive, got {resolution_hz!r} Hz")
    nperseg = math.ceil(1.0 / (resolution_hz * sample_period_s))
    if nperseg > n:
        raise InsufficientDataError(
            f"a resolution of {resolution_hz:g} Hz needs at least {nperseg * sample_period_s:g} s "
            f"of data; the record is {n * sample_period_s:g} s"
        )
    return nperseg


def _welch_setup(
    n: int, sample_period_s: float, resolution_hz: float | None, overlap: float
) -> tuple[int, int, int]:
    nperseg = _segment_length(n, sample_period_s, resolution_hz)
    noverlap = min(nperseg - 1, round(overlap * nperseg))
    n_seg = 1 + (n - nperseg) // (nperseg - noverlap)
    if n_seg < MIN_AVERAGES:
        raise InsufficientDataError(
            f"only {n_seg} segment(s) of {nperseg * sample_period_s:g} s fit in the "
            f"{n * sample_period_s:g} s record; record longer or ask for a coarser resolution"
        )
    return nperseg, noverlap, n_seg


def _segments_fft(
    x: FloatArray, nperseg: int, noverlap: int, window: FloatArray
) -> NDArray[np.complex128]:
    """FFT of every linearly detrended, windowed segment, shape (segments, bins)."""
    step = nperseg - noverlap
    n_seg = 1 + (x.size - nperseg) // step
    seg = np.lib.stride_tricks.sliding_window_view(x, nperseg)[::step][:n_seg]
    t = np.arange(nperseg, dtype=np.float64) - 0.5 * (nperseg - 1)
    mean = seg.mean(axis=1, keepdims=True)
    slope = (seg @ t)[:, None] / float(t @ t)
    return np.asarray(np.fft.rfft((seg - mean - slope * t) * window, axis=1))


def _spectra(
    x: FloatArray,
    ys: list[FloatArray],
    sample_period_s: float,
    nperseg: int,
    noverlap: int,
    window: str,
) -> tuple[FloatArray, FloatArray, list[ComplexArray], list[FloatArray]]:
    # One FFT pass per signal (scipy's csd would redo the input's for every output).
    win = get_window(window, nperseg)
    step = nperseg - noverlap
    n_seg = 1 + (x.size - nperseg) // step
    n_bins = nperseg // 2 + 1
    sxx = np.zeros(n_bins)
    sxy = [np.zeros(n_bins, dtype=np.complex128) for _ in ys]
    syy = [np.zeros(n_bins) for _ in ys]
    # Segments a batch at a time: a long record's thousands of segments would otherwise
    # hold several copies of the whole record in temporaries (memory, cache misses).
    batch = max(1, _BATCH_SAMPLES // nperseg)
    for first in range(0, n_seg, batch):
        count = min(batch, n_seg - first)
        span = slice(first * step, (first + count - 1) * step + nperseg)
        fx = _segments_fft(x[span], nperseg, noverlap, win)
        sxx += np.sum(fx.real**2 + fx.imag**2, axis=0)
        for i, y in enumerate(ys):
            fy = _segments_fft(y[span], nperseg, noverlap, win)
            sxy[i] += np.sum(np.conj(fx) * fy, axis=0)
            syy[i] += np.sum(fy.real**2 + fy.imag**2, axis=0)
    freq = np.asarray(np.fft.rfftfreq(nperseg, sample_period_s), dtype=np.float64)
    # Common scale factors cancel in every ratio below; keep a density scale anyway.
    scale = 2.0 * sample_period_s / float(win @ win) / n_seg
    sxx = sxx * scale
    sxy = [v * scale for v in sxy]
    syy = [v * scale for v in syy]
    # Drop DC: detrending empties it and a speed loop's integrator makes it meaningless.
    return freq[1:], sxx[1:], [v[1:] for v in sxy], [v[1:] for v in syy]


def _coherence(sxy: ComplexArray, sxx: FloatArray, syy: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore", invalid="ignore"):
        g2 = np.abs(sxy) ** 2 / (sxx * syy)
    return np.asarray(np.clip(np.nan_to_num(g2, nan=0.0), 0.0, 1.0), dtype=np.float64)


def _relative_var(g2: FloatArray, n_avg: int) -> FloatArray:
    with np.errstate(divide="ignore"):
        return np.asarray((1.0 - g2) / (2.0 * n_avg * g2), dtype=np.float64)


def estimate_frf(
    excitation: ArrayLike,
    output: ArrayLike,
    sample_period_s: float,
    *,
    resolution_hz: float | None = None,
    window: str = "hann",
    overlap: float = 0.5,
) -> Frf:
    """H1 estimate and coherence of ``output`` per ``excitation``.

    Parameters
    ----------
    excitation : array_like, shape (n,)
        Input signal (for an open-loop plant the torque demand), N m.
    output : array_like, shape (n,)
        Output signal (speed), rad/s; its mean and trend are removed.
    sample_period_s : float
        Sample period, s.
    resolution_hz : float, optional
        Wanted bin spacing, Hz; sets the segment length (default: a quarter of
        the record, about eight averages).
    window : str
        scipy window name for the segments.
    overlap : float
        Segment overlap fraction, 0..1.

    Returns
    -------
    Frf

    Raises
    ------
    InvalidSignalError
        NaN/inf, constant signals, mismatched lengths.
    InsufficientDataError
        The record cannot give the resolution with at least two averages.
    """
    period = check_period(sample_period_s)
    x = as_signal(excitation, "excitation", copy=False)
    y = as_signal(output, "output", copy=False)
    n = same_length(excitation=x, output=y)
    nperseg, noverlap, n_seg = _welch_setup(n, period, resolution_hz, overlap)
    freq, sxx, (sxy,), (syy,) = _spectra(x, [y], period, nperseg, noverlap, window)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = sxy / sxx
    g2 = _coherence(sxy, sxx, syy)
    return Frf(freq, h, g2, n_seg, np.sqrt(_relative_var(g2, n_seg)), period)


def closed_loop_frf(
    injected_nm: ArrayLike,
    torque_nm: ArrayLike,
    speed_rad_s: ArrayLike,
    sample_period_s: float,
    *,
    resolution_hz: float | None = None,
    window: str = "hann",
    overlap: float = 0.5,
) -> ClosedLoopFrf:
    """Plant and open-loop response of a speed loop with an injected torque offset.

    Parameters
    ----------
    injected_nm : array_like, shape (n,)
        Injected torque offset d, N m.
    torque_nm : array_like, shape (n,)
        Total torque demand u (controller output plus d), N m.
    speed_rad_s : array_like, shape (n,)
        Measured speed y, rad/s (the setpoint speed is removed).
    sample_period_s : float
        Sample period, s.
    resolution_hz, window, overlap
        As for :func:`estimate_frf`.

    Returns
    -------
    ClosedLoopFrf
        ``plant`` P = S_dy / S_du with the coherence combining d->y and d->u;
        ``open_loop`` L = S_dd / S_du - 1 with the coherence of d->u;
        ``speed_per_injected`` T_dy = S_dy / S_dd with the coherence of d->y.
    """
    period = check_period(sample_period_s)
    d = as_signal(injected_nm, "injected torque", copy=False)
    u = as_signal(torque_nm, "torque demand", copy=False)
    y = as_signal(speed_rad_s, "speed", copy=False)
    n = same_length(injected=d, torque=u, speed=y)
    nperseg, noverlap, n_seg = _welch_setup(n, period, resolution_hz, overlap)
    freq, sdd, (sdu, sdy), (suu, syy) = _spectra(d, [u, y], period, nperseg, noverlap, window)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = sdy / sdu
        loop = sdd / sdu - 1.0
    g2_du = _coherence(sdu, sdd, suu)
    g2_dy = _coherence(sdy, sdd, syy)
    var_p = _relative_var(g2_du, n_seg) + _relative_var(g2_dy, n_seg)
    # The coherence a single H1 estimate with the same variance would have.
    g2_p = np.asarray(1.0 / (1.0 + 2.0 * n_seg * var_p), dtype=np.float64)
    plant = Frf(freq, p, g2_p, n_seg, np.sqrt(var_p), period)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_l = np.sqrt(_relative_var(g2_du, n_seg)) * np.abs(loop + 1.0) / np.abs(loop)
    open_loop = Frf(freq, loop, g2_du, n_seg, rel_l, period)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_dy = sdy / sdd
    speed = Frf(freq, t_dy, g2_dy, n_seg, np.sqrt(_relative_var(g2_dy, n_seg)), period)
    return ClosedLoopFrf(plant, open_loop, speed)
