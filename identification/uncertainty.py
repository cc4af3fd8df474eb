"""Honest intervals: widen the fit's 95 % interval by the spread over record segments.

The fit's interval assumes white residuals and a right model. Coloured noise, a
lag the model lacks or an axis that drifts during the record make it too narrow
(measured: 0/12 coverage with an unmodelled current-loop lag). Here the record is
cut into K independent segments; in each the resonance and damping are re-fitted
locally (the fitted model's shape times a free complex gain and tilt over a band
around the resonance, so lags the model lacks are absorbed there), and the final
interval is the hull of the fit's interval and the Student-t interval of the
segment estimates (``t_{K-1} s / sqrt(K)`` about their mean).

API
---
``segment_spread(torque_nm, speed_rad_s, sample_period_s, fit, *, injected_nm=None,
segments=None) -> SegmentSpread | None``
    Per-segment local estimates and their t-intervals (``None`` when the record is
    too short for four segments that resolve the mode).
``combine(fit, spread) -> HonestInterval``
    The larger of both intervals, and which one set it (``basis``).
``honest_fit(fit, torque_nm, speed_rad_s, sample_period_s, *, injected_nm=None)
-> tuple[TwoMassFit, HonestInterval]``
    Both in one: the fit with its resonance, damping and period intervals replaced
    by the final ones, and the interval's description.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, special

from identification._signals import as_signal
from identification.twomass import TwoMassFit, _Model, _Powers

#: Fewest and most segments a record is cut into.
MIN_SEGMENTS = 4
MAX_SEGMENTS = 8
#: Longest segment re-fitted, samples: a long record's segments are cut to this from
#: their start, so the cost stops growing with the record (the spread is then that of
#: shorter segments: wider, never narrower, than the whole record's).
MAX_SEGMENT_SAMPLES = 2**17
#: A segment spans at least this many periods of the resonance ...
MIN_PERIODS = 20
#: ... and gives at least this many DFT bins in the local band.
MIN_LOCAL_BINS = 12
#: Half-width of the local band, relative to the resonance (at least; wider when damped).
LOCAL_HALF_WIDTH = 0.2
#: A segment estimate this far (relative) from the fit is a failed local fit, not spread.
MAX_SEGMENT_OFFSET = 0.1


@dataclass(frozen=True)
class SegmentSpread:
    """Resonance and damping estimated in each of K segments of the record.

    Attributes
    ----------
    resonance_hz : tuple of float
        Per-segment resonance, Hz (failed segments left out).
    zeta : tuple of float
        Per-segment pole damping ratio.
    resonance_ci_hz : tuple of float
        Student-t 95 % interval of the mean resonance, Hz.
    zeta_ci : tuple of float
        Student-t 95 % interval of the mean damping ratio.
    segment_s : float
        Length of one segment, s.
    """

    resonance_hz: tuple[float, ...]
    zeta: tuple[float, ...]
    resonance_ci_hz: tuple[float, float]
    zeta_ci: tuple[float, float]
    segment_s: float

    @property
    def segments(self) -> int:
        """K, the segments that gave an estimate."""
        return len(self.resonance_hz)


@dataclass(frozen=True)
class HonestInterval:
    """The final 95 % intervals and what they include.

    Attributes
    ----------
    resonance_ci_hz : tuple of float
        Resonance interval, Hz.
    zeta_ci : tuple of float
        Pole damping ratio interval.
    fit_resonance_ci_hz : tuple of float
        The fit's own statistical interval, Hz (noise of the record, model floor).
    basis : str
        ``"fit"`` when the fit's interval is the wider, ``"segments"`` when the
        spread over the segments widened it.
    segments : int
        K, the segments compared (0: the record was too short to cut).
    spread : SegmentSpread or None
        The per-segment estimates.
    """

    resonance_ci_hz: tuple[float, float]
    zeta_ci: tuple[float, float]
    fit_resonance_ci_hz: tuple[float, float]
    basis: str
    segments: int
    spread: SegmentSpread | None

    def describe(self) -> str:
        """One short phrase: what the resonance interval includes."""
        if self.segments == 0:
            return "fit only (record too short to compare segments)"
        return f"{self.basis} (larger of the fit and the spread over {self.segments} segments)"


def _local_band(fit: TwoMassFit) -> tuple[float, float]:
    """The band of the local fits, Hz: around the resonance (closed loop: down past the
    antiresonance).

    Open loop the mode shows in a narrow band, where a tilt absorbs lags the model
    lacks. A running loop spreads it: there the antiresonance carries much of what the
    data say of the resonance (through the fitted ratio); measured on the virtual
    drive, a band without it scattered the segments 3x more (+-1.3 % for +-0.45 %).
    """
    half = max(LOCAL_HALF_WIDTH, 4.0 * fit.zeta_p)
    low, high = fit.resonance_hz * (1.0 - half), fit.resonance_hz * (1.0 + half)
    closed = fit.speed_loop is not None
    if closed and math.isfinite(fit.antiresonance_hz) and fit.antiresonance_hz > 0.0:
        low = min(low, fit.antiresonance_hz * (1.0 - half))
    return (max(low, 0.0), high)


def _segment_count(
    n_samples: int, dt: float, fit: TwoMassFit, band_hz: tuple[float, float], n_transient: int
) -> int:
    """K from the record length: each segment must resolve the mode in its local band."""
    # Half again as many equations (2 per bin) as unknowns (transient, 4 gain terms, 2 fitted
    # and a margin).
    bins = max(MIN_LOCAL_BINS, math.ceil(1.5 * (n_transient + 7)))
    # Bins of a segment of m samples are 1/(m dt) apart.
    width_hz = band_hz[1] - band_hz[0]
    min_samples = max(MIN_PERIODS / (fit.resonance_hz * dt), bins / (width_hz * dt))
    return min(MAX_SEGMENTS, int(n_samples // math.ceil(min_samples)))


def _theta(model: _Model, fit: TwoMassFit) -> NDArray[np.float64]:
    """The fit's parameter vector in the model's order."""
    p = fit.params
    values = {
        "ln_j_total": math.log(p.j_total),
        "ln_resonance_hz": math.log(fit.resonance_hz),
        "ln_jl_over_jm": math.log(p.jl / p.jm),
        "ln_zeta_p": math.log(fit.zeta_p),
        "delay_samples": fit.delay_s / fit.sample_period_s,
    }
    return np.array([values[name] for name in model.names])


def _local_estimate(
    model: _Model,
    theta0: NDArray[np.float64],
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    dt: float,
    band_hz: tuple[float, float],
) -> tuple[float, float] | None:
    """Resonance (Hz) and damping of one segment: the model's shape near the resonance.

    Free: resonance and damping; a complex gain with a first-order tilt (phase and
    gain slope: lags, delay) and the transient (the record's initial minus final
    state) are projected out linearly.
    """
    i_f, i_z = model.names.index("ln_resonance_hz"), model.names.index("ln_zeta_p")
    f0 = math.exp(theta0[i_f])
    freq_all = np.asarray(np.fft.rfftfreq(x.size, dt), dtype=np.float64)
    keep = (freq_all >= band_hz[0]) & (freq_all <= band_hz[1]) & (freq_all > 0.0)
    freq = freq_all[keep]
    xf = np.fft.rfft(x - x.mean())[keep]
    yf = np.fft.rfft(y - y.mean())[keep]
    scale = float(np.sqrt(np.mean(np.abs(yf) ** 2))) or 1.0
    xf, yf = xf / scale, yf / scale
    z_inv = np.exp(-2j * np.pi * freq * dt)
    powers = _Powers(z_inv)
    target = np.concatenate([yf.real, yf.imag])
    # A first-order tilt of the gain over the band takes up lags the model lacks there.
    tilt = freq / f0 - 1.0

    def residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        theta = theta0.copy()
        theta[i_f], theta[i_z] = p[0], p[1]
        g, den = model.response(theta, freq)
        g = g * xf
        a = np.polyval(den[::-1], z_inv)
        transient = powers(den.size) / a[:, None]
        # Complex gain and tilt, and the real-coefficient transient: all linear. The real
        # and imaginary parts of [g, j g, tilt g, j tilt g, transient] written in place
        # (the same numbers as stacking the complex columns, without their copies).
        n = freq.size
        basis = np.empty((2 * n, 4 + den.size))
        gt = tilt * g
        basis[:n, 0], basis[n:, 0] = g.real, g.imag
        basis[:n, 1], basis[n:, 1] = -g.imag, g.real
        basis[:n, 2], basis[n:, 2] = gt.real, gt.imag
        basis[:n, 3], basis[n:, 3] = -gt.imag, gt.real
        basis[:n, 4:], basis[n:, 4:] = transient.real, transient.imag
        coef, *_ = np.linalg.lstsq(basis, target, rcond=None)
        return np.asarray(target - basis @ coef, dtype=np.float64)

    if 2 * freq.size < model.response(theta0, freq[:1])[1].size + 10:
        return None
    start = np.array([theta0[i_f], theta0[i_z]])
    try:
        result = optimize.least_squares(
            residual, start, method="lm", xtol=1e-6, ftol=1e-6, max_nfev=60
        )
    except (ValueError, np.linalg.LinAlgError):
        return None
    f, zeta = math.exp(result.x[0]), math.exp(result.x[1])
    if not (math.isfinite(f) and abs(f / f0 - 1.0) <= MAX_SEGMENT_OFFSET and zeta < 1.0):
        return None
    return f, zeta


def _t_interval(values: NDArray[np.float64]) -> tuple[float, float]:
    k = values.size
    # scipy.stats.t.ppf itself (stdtrit), without scipy.stats's import (half a second).
    half = float(special.stdtrit(k - 1, 0.975)) * float(np.std(values, ddof=1)) / math.sqrt(k)
    mean = float(np.mean(values))
    return (mean - half, mean + half)


def segment_spread(
    torque_nm: ArrayLike,
    speed_rad_s: ArrayLike,
    sample_period_s: float,
    fit: TwoMassFit,
    *,
    injected_nm: ArrayLike | None = None,
    segments: int | None = None,
) -> SegmentSpread | None:
    """Re-estimate the resonance and damping in K independent segments of the record.

    Parameters
    ----------
    torque_nm : array_like, shape (n,)
        Torque demand u, N m.
    speed_rad_s : array_like, shape (n,)
        Measured speed y, rad/s.
    sample_period_s : float
        Capture period, s.
    fit : TwoMassFit
        The whole record's fit (start and shape of every local fit; a closed-loop
        fit, with its ``speed_loop``, is re-fitted from ``injected_nm``).
    injected_nm : array_like, shape (n,), optional
        Injected torque offset d, N m (closed loop).
    segments : int, optional
        K (default: from the record length, 4 to 8).

    Returns
    -------
    SegmentSpread or None
        ``None`` when fewer than four segments resolve the mode.
    """
    dt = float(sample_period_s)
    # Read-only views: an hour-long record is not held twice (the segments are copied).
    u = as_signal(torque_nm, "torque demand", copy=False)
    y = as_signal(speed_rad_s, "speed", copy=False)
    x = u
    if fit.speed_loop is not None and injected_nm is not None:
        x = as_signal(injected_nm, "injected torque", copy=False)
    model = _Model(fit.feedback, dt, fit.lag_pole_rad_s, fit.resonance_ratio, fit.speed_loop)
    theta0 = _theta(model, fit)
    n_transient = model.response(theta0, np.array([fit.resonance_hz]))[1].size
    band = _local_band(fit)
    k = segments or _segment_count(y.size, dt, fit, band, n_transient)
    if k < MIN_SEGMENTS:
        return None
    stride = y.size // k
    length = min(stride, MAX_SEGMENT_SAMPLES)
    found = [
        _local_estimate(
            model,
            theta0,
            x[i * stride : i * stride + length],
            y[i * stride : i * stride + length],
            dt,
            band,
        )
        for i in range(k)
    ]
    ok = [item for item in found if item is not None]
    if len(ok) < MIN_SEGMENTS:
        return None
    f = np.array([item[0] for item in ok])
    zeta = np.array([item[1] for item in ok])
    return SegmentSpread(
        resonance_hz=tuple(float(v) for v in f),
        zeta=tuple(float(v) for v in zeta),
        resonance_ci_hz=_t_interval(f),
        zeta_ci=_t_interval(zeta),
        segment_s=length * dt,
    )


def combine(fit: TwoMassFit, spread: SegmentSpread | None) -> HonestInterval:
    """The hull of the fit's interval and the segments' t-interval, and which one set it.

    Parameters
    ----------
    fit : TwoMassFit
        The whole record's fit with its statistical intervals.
    spread : SegmentSpread or None
        The segment estimates (``None``: the fit's interval alone).

    Returns
    -------
    HonestInterval
    """
    f_lo, f_hi = fit.resonance_ci_hz
    z_lo, z_hi = fit.zeta_p_ci
    if spread is None:
        return HonestInterval((f_lo, f_hi), (z_lo, z_hi), (f_lo, f_hi), "fit", 0, None)
    s_lo, s_hi = spread.resonance_ci_hz
    lo, hi = min(f_lo, s_lo), max(f_hi, s_hi)
    zs_lo, zs_hi = spread.zeta_ci
    zeta_ci = (max(min(z_lo, zs_lo), 0.0), max(z_hi, zs_hi))
    basis = "segments" if (lo < f_lo or hi > f_hi) else "fit"
    return HonestInterval((lo, hi), zeta_ci, (f_lo, f_hi), basis, spread.segments, spread)


def honest_fit(
    fit: TwoMassFit,
    torque_nm: ArrayLike,
    speed_rad_s: ArrayLike,
    sample_period_s: float,
    *,
    injected_nm: ArrayLike | None = None,
) -> tuple[TwoMassFit, HonestInterval]:
    """The fit with its resonance, damping and period intervals widened by the segments.

    Parameters
    ----------
    fit : TwoMassFit
        The whole record's fit.
    torque_nm, speed_rad_s, sample_period_s, injected_nm
        The record the fit was made on (see :func:`segment_spread`).

    Returns
    -------
    fit : TwoMassFit
        ``fit`` with ``resonance_ci_hz``, ``zeta_p_ci`` and ``t_osc_ci_s`` final.
    interval : HonestInterval
        What the intervals include.
    """
    spread = segment_spread(torque_nm, speed_rad_s, sample_period_s, fit, injected_nm=injected_nm)
    interval = combine(fit, spread)
    lo, hi = interval.resonance_ci_hz
    widened = replace(
        fit,
        resonance_ci_hz=interval.resonance_ci_hz,
        zeta_p_ci=interval.zeta_ci,
        t_osc_ci_s=(1.0 / hi if hi > 0.0 else 0.0, 1.0 / lo if lo > 0.0 else math.inf),
    )
    return widened, interval
