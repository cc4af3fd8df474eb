"""Resonances and antiresonances of a speed/torque FRF, and ring-down fits.

API
---
``rigid_body_inertia(frf, *, band_hz=None, coherence_min=0.6) -> float``
    Total inertia J of the 1/(J s) fit, kg m^2.
``closed_loop_inertia(speed_per_injected, speed_loop, *, band_hz, lag_pole_rad_s=None,
initial_j, coherence_min=0.6) -> float``
    The same J from a closed loop's d->y response with the known PI, kg m^2.
``find_resonances(frf, *, band_hz=None, coherence_min=0.6, min_prominence_db=6.0)
-> list[Mode]``
    Peaks relative to the rigid-body fit, the most prominent (dominant) first;
    :class:`~identification.errors.NoResonanceError` when there is none.
``find_antiresonances(frf, ...) -> list[Mode]``: the notches, same rules.
``fit_ringdown(signal, sample_period_s, *, start_index=0, duration_s=None,
band_hz=None) -> Ringdown``
    FFT first guess, then a damped-sinusoid curve fit (scipy.optimize.curve_fit).
``cross_check(resonance_hz, resonance_ci_hz, zeta, zeta_ci, ringdown) -> list[str]``
    Warnings where an FRF result and a ring-down disagree.

:class:`Mode` (frozen): ``kind``, ``frequency_hz`` (refined between bins),
``zeta`` (half-power bandwidth), ``damping_resolved``, ``prominence_db``,
``gain_db``, ``coherence``. :class:`Ringdown` (frozen): ``frequency_hz`` and
``frequency_ci_hz``, ``zeta`` and ``zeta_ci``, ``t_osc_s`` and ``t_osc_ci_s``,
``decay_time_s``, ``rms_residual``, ``warnings``.
"""

from __future__ import annotations

import math
import warnings as _pywarnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from identification._dsp import analytic_signal, peaks_by_prominence
from identification._models import SpeedLoop, lifted_response, rigid_tf
from identification._signals import as_signal, check_period
from identification.errors import InsufficientDataError, NoResonanceError
from identification.frf import Frf

FloatArray = NDArray[np.float64]
_Z95 = 1.959963984540054


@dataclass(frozen=True)
class Mode:
    """A resonance or antiresonance found in an FRF.

    Attributes
    ----------
    kind : str
        ``"resonance"`` or ``"antiresonance"``.
    frequency_hz : float
        Frequency refined between bins (parabola through three bins), Hz.
    zeta : float
        Damping ratio from the half-power (-3 dB) bandwidth; an upper bound when
        ``damping_resolved`` is false.
    damping_resolved : bool
        False when the bandwidth spans fewer than about two bins (the FRF
        resolution, not the mode, sets the width).
    prominence_db : float
        Height over the surrounding response, dB.
    gain_db : float
        Level relative to the rigid-body fit 1/(J s), dB.
    coherence : float
        Coherence at the peak bin.
    """

    kind: str
    frequency_hz: float
    zeta: float
    damping_resolved: bool
    prominence_db: float
    gain_db: float
    coherence: float


def _band_mask(frf: Frf, band_hz: tuple[float, float] | None) -> NDArray[np.bool_]:
    if band_hz is None:
        return np.ones(frf.freq_hz.size, dtype=bool)
    return (frf.freq_hz >= band_hz[0]) & (frf.freq_hz <= band_hz[1])


def rigid_body_inertia(
    frf: Frf, *, band_hz: tuple[float, float] | None = None, coherence_min: float = 0.6
) -> float:
    """Total inertia J of the rigid-body fit |P| = 1/(J omega), kg m^2.

    The median of |P| omega over the coherent bins below the first peak or
    notch (above a compliant mode a motor-side response follows 1/(Jm s)
    instead); the whole band when there is neither.

    Parameters
    ----------
    frf : Frf
        Speed per torque, (rad/s)/(N m).
    band_hz : tuple of float, optional
        Band used, Hz (default: all bins up to a quarter of the sample rate,
        where the drive's lags are small).
    coherence_min : float
        Bins below this coherence are ignored.
    """
    high = 0.25 / frf.sample_period_s
    mask = _band_mask(frf, band_hz) & (frf.freq_hz <= high) & (frf.coherence >= coherence_min)
    mask &= np.isfinite(frf.response) & (np.abs(frf.response) > 0.0)
    if mask.sum() < 3:
        raise NoResonanceError(
            f"fewer than 3 bins with coherence >= {coherence_min} below {high:g} Hz: "
            "the excitation did not reach the axis (check amplitude and mode)"
        )
    freq = frf.freq_hz[mask]
    log_gain = np.log(np.abs(frf.response[mask]) * 2.0 * math.pi * freq)
    level_db = 20.0 / math.log(10.0) * (log_gain - np.median(log_gain))
    first = math.inf
    for sign in (1.0, -1.0):
        peaks, _ = peaks_by_prominence(sign * level_db, 6.0)
        if peaks.size:
            first = min(first, float(freq[peaks[0]]))
    below = freq < 0.35 * first
    if below.sum() >= 3:
        log_gain = log_gain[below]
    return float(np.exp(-np.median(log_gain)))


def closed_loop_inertia(
    speed_per_injected: Frf,
    speed_loop: SpeedLoop,
    *,
    band_hz: tuple[float, float],
    initial_j: float,
    lag_pole_rad_s: float | None = None,
    coherence_min: float = 0.6,
) -> float:
    """Total inertia J of a rigid body in the known speed loop, fitted to d->y, kg m^2.

    In a stiff loop the sampled torque demand misses what the PI does between
    samples, so S_dy / S_du (and :func:`rigid_body_inertia` of it) reads the plant
    low by a factor of up to a few. The injected offset and the speed see the whole
    loop: the rigid body 1/(J s) (with the current-loop lag) inside the PI at its
    control period, lifted to the capture period, fitted in ln J to T_dy = S_dy / S_dd
    on the coherent bins of ``band_hz``, each weighted by its standard deviation.

    Parameters
    ----------
    speed_per_injected : Frf
        T_dy of the closed loop, (rad/s)/(N m).
    speed_loop : SpeedLoop
        The drive's PI during the experiment.
    band_hz : tuple of float
        Band where the axis moves as one rigid body (below its first notch or peak), Hz.
    lag_pole_rad_s : float, optional
        Known double real pole of the current loop, rad/s.
    coherence_min : float
        Bins below this coherence are ignored.
    initial_j : float
        Start of the fit (e.g. :func:`rigid_body_inertia` of the plant estimate), kg m^2.

    Raises
    ------
    NoResonanceError
        Fewer than 3 coherent bins in the band.
    """
    frf = speed_per_injected
    mask = _band_mask(frf, band_hz) & (frf.coherence >= coherence_min)
    mask &= np.isfinite(frf.response) & (np.abs(frf.response) > 0.0)
    if mask.sum() < 3:
        raise NoResonanceError(
            f"fewer than 3 bins with coherence >= {coherence_min} in {band_hz[0]:g}-"
            f"{band_hz[1]:g} Hz: the excitation did not reach the axis"
        )
    freq, measured = frf.freq_hz[mask], frf.response[mask]
    weight = 1.0 / (np.maximum(frf.relative_std[mask], 1e-3) * np.abs(measured))

    def residual(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        num, den = rigid_tf(math.exp(theta[0]), lag_pole_rad_s)
        t_dy, _ = lifted_response(num, den, speed_loop, freq, frf.sample_period_s)
        err = (t_dy - measured) * weight
        return np.concatenate([err.real, err.imag])

    result = optimize.least_squares(
        residual, [math.log(initial_j)], method="lm", x_scale=1.0, max_nfev=100
    )
    return float(math.exp(result.x[0]))


def _normalised_db(frf: Frf, j_total: float) -> FloatArray:
    ratio = np.abs(frf.response) * 2.0 * math.pi * frf.freq_hz * j_total
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(20.0 * np.log10(ratio), dtype=np.float64)


def _refine(freq: FloatArray, level_db: FloatArray, i: int) -> float:
    if 0 < i < freq.size - 1:
        a, b, c = level_db[i - 1], level_db[i], level_db[i + 1]
        denom = a - 2.0 * b + c
        if denom != 0.0 and np.isfinite(denom):
            offset = float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5))
            return float(freq[i] + offset * (freq[i + 1] - freq[i]))
    return float(freq[i])


def _half_power(freq: FloatArray, level_db: FloatArray, i: int, sign: float) -> tuple[float, bool]:
    """Bandwidth-based damping at bin ``i``: (zeta, resolved)."""
    power = 10.0 ** (sign * (level_db - level_db[i]) / 10.0)  # 1 at the extremum
    edges = []
    resolved = True
    for step in (-1, 1):
        j = i
        while 0 <= j + step < freq.size and power[j + step] > 0.5:
            j += step
        k = j + step
        if not 0 <= k < freq.size:
            return math.nan, False
        if j == i:
            resolved = False  # the first neighbour is already below half power
        # Interpolate the half-power crossing between bins j and k.
        frac = (power[j] - 0.5) / (power[j] - power[k]) if power[j] != power[k] else 0.5
        edges.append(freq[j] + frac * (freq[k] - freq[j]))
    centre = float(freq[i])
    return (edges[1] - edges[0]) / (2.0 * centre), resolved


def _extrema(
    frf: Frf,
    kind: str,
    band_hz: tuple[float, float] | None,
    coherence_min: float,
    min_prominence_db: float,
    min_gain_db: float,
) -> list[Mode]:
    j_total = rigid_body_inertia(frf, band_hz=band_hz, coherence_min=coherence_min)
    level = _normalised_db(frf, j_total)
    valid = _band_mask(frf, band_hz) & (frf.coherence >= coherence_min) & np.isfinite(level)
    if valid.sum() < 3:
        return []
    sign = 1.0 if kind == "resonance" else -1.0
    # Incoherent bins cannot make an extremum, nor a deep base for a neighbour's.
    index = np.flatnonzero(valid)
    freq, lev = frf.freq_hz[index], level[index]
    peaks, prominences = peaks_by_prominence(sign * lev, min_prominence_db)
    modes = []
    for i, prominence in zip(peaks, prominences, strict=True):
        # Relative to the rigid body: a resonance stands above 1/(J s), a notch below.
        if sign * lev[i] < min_gain_db:
            continue
        # A peak needs coherent neighbours: an edge next to a gap is no extremum.
        k = index[i]
        if not (0 < k < valid.size - 1 and valid[k - 1] and valid[k + 1]):
            continue
        zeta, resolved = _half_power(freq, lev, int(i), sign)
        modes.append(
            Mode(
                kind=kind,
                frequency_hz=_refine(freq, lev, int(i)),
                zeta=zeta,
                damping_resolved=resolved,
                prominence_db=float(prominence),
                gain_db=float(lev[i]),
                coherence=float(frf.coherence[index[i]]),
            )
        )
    modes.sort(key=lambda mode: mode.prominence_db, reverse=True)
    return modes


def find_resonances(
    frf: Frf,
    *,
    band_hz: tuple[float, float] | None = None,
    coherence_min: float = 0.6,
    min_prominence_db: float = 6.0,
    min_gain_db: float = 6.0,
) -> list[Mode]:
    """Resonance peaks of a speed/torque FRF, the dominant (most prominent) first.

    Parameters
    ----------
    frf : Frf
        Speed per torque, (rad/s)/(N m).
    band_hz : tuple of float, optional
        Searched band (f1, f2), Hz; default all bins.
    coherence_min : float
        Bins below this coherence cannot make a peak.
    min_prominence_db : float
        Smallest height over the surrounding response, dB.
    min_gain_db : float
        Smallest height over the rigid-body fit, dB (rejects noise bumps where
        the response is far below it).

    Returns
    -------
    list of Mode

    Raises
    ------
    NoResonanceError
        No peak with enough coherence and prominence in the band.
    """
    modes = _extrema(frf, "resonance", band_hz, coherence_min, min_prominence_db, min_gain_db)
    if not modes:
        low = frf.freq_hz[0] if band_hz is None else band_hz[0]
        high = frf.freq_hz[-1] if band_hz is None else band_hz[1]
        raise NoResonanceError(
            f"no resonance between {low:g} and {high:g} Hz (coherence >= {coherence_min}, "
            f"prominence >= {min_prominence_db:g} dB); the axis looks rigid in this band"
        )
    return modes


def find_antiresonances(
    frf: Frf,
    *,
    band_hz: tuple[float, float] | None = None,
    coherence_min: float = 0.6,
    min_prominence_db: float = 6.0,
    min_gain_db: float = 3.0,
) -> list[Mode]:
    """Antiresonance notches of a motor-side speed/torque FRF, deepest first.

    Parameters are those of :func:`find_resonances` (``min_gain_db``: depth below
    the rigid-body fit, dB); an empty list when none.
    """
    return _extrema(frf, "antiresonance", band_hz, coherence_min, min_prominence_db, min_gain_db)


@dataclass(frozen=True)
class Ringdown:
    """A damped oscillation fitted to a step or pulse response.

    Attributes
    ----------
    frequency_hz : float
        Undamped natural frequency sqrt(omega_d^2 + sigma^2) / 2 pi, Hz.
    frequency_ci_hz : tuple of float
        95% interval, Hz.
    zeta : float
        Damping ratio sigma / omega_n.
    zeta_ci : tuple of float
        95% interval.
    t_osc_s : float
        2 pi / omega_n, s.
    t_osc_ci_s : tuple of float
        95% interval, s.
    decay_time_s : float
        Envelope time constant 1 / sigma, s.
    amplitude : float
        Initial oscillation amplitude, signal unit.
    rms_residual : float
        RMS of the residual over the oscillation's initial amplitude.
    warnings : tuple of str
        Where the record does not support a figure well.
    """

    frequency_hz: float
    frequency_ci_hz: tuple[float, float]
    zeta: float
    zeta_ci: tuple[float, float]
    t_osc_s: float
    t_osc_ci_s: tuple[float, float]
    decay_time_s: float
    amplitude: float
    rms_residual: float
    warnings: tuple[str, ...] = field(default=())


def _damped(t: FloatArray, *p: float) -> FloatArray:
    omega_d, sigma, a, b = p[:4]
    with np.errstate(over="ignore"):
        env = np.exp(-sigma * t)
    baseline = np.polyval(np.array(p[4:][::-1]), t)
    return np.asarray(env * (a * np.cos(omega_d * t) + b * np.sin(omega_d * t)) + baseline)


def fit_ringdown(
    signal: ArrayLike,
    sample_period_s: float,
    *,
    start_index: int = 0,
    duration_s: float | None = None,
    band_hz: tuple[float, float] | None = None,
    baseline_order: int = 2,
) -> Ringdown:
    """Frequency and damping of the oscillation in a torque step/pulse response.

    The FFT peak (Hann window, zero-padded, parabolic interpolation) gives the
    first guess; ``scipy.optimize.curve_fit`` then fits
    exp(-sigma t) (a cos omega_d t + b sin omega_d t) + polynomial baseline
    (the rigid-body and speed-loop motion) from ``start_index`` on.

    Parameters
    ----------
    signal : array_like, shape (n,)
        Speed or differential speed omega_m - omega_l after the step, rad/s.
    sample_period_s : float
        Sample period, s.
    start_index : int
        First sample of the free oscillation (after the step or pulse).
    duration_s : float, optional
        Length fitted, s (default: to the end of the record).
    band_hz : tuple of float, optional
        Band searched for the FFT peak, Hz (default: 1 Hz to 0.45 fs).
    baseline_order : int
        Degree of the baseline polynomial.

    Returns
    -------
    Ringdown

    Raises
    ------
    InsufficientDataError
        Fewer than three oscillation periods in the fitted part.
    NoResonanceError
        No oscillation peak in the band.
    """
    dt = check_period(sample_period_s)
    x = as_signal(signal, "ring-down signal")[start_index:]
    if duration_s is not None:
        x = x[: max(1, round(duration_s / dt))]
    if x.size < 32:
        raise InsufficientDataError(f"only {x.size} samples after the step; record longer")
    t = np.arange(x.size, dtype=np.float64) * dt
    base = np.polyval(np.polyfit(t, x, baseline_order), t)
    detrended = x - base
    low, high = band_hz if band_hz is not None else (1.0, 0.45 / dt)
    n_fft = 1 << max(16, math.ceil(math.log2(8 * x.size)))
    # No taper: a ring-down is strongest at its start, which a window would hide.
    spec = np.abs(np.fft.rfft(detrended, n_fft))
    freq = np.asarray(np.fft.rfftfreq(n_fft, dt), dtype=np.float64)
    in_band = (freq >= low) & (freq <= high)
    if not in_band.any():
        raise NoResonanceError(f"no resonance between {low:g} and {high:g} Hz in the ring-down")
    i = int(np.flatnonzero(in_band)[np.argmax(spec[in_band])])
    level = 20.0 * np.log10(spec + 1e-300)
    f0 = _refine(freq, level, i)
    if x.size * dt * f0 < 3.0:
        raise InsufficientDataError(
            f"the fitted part holds {x.size * dt * f0:.1f} periods of {f0:.3g} Hz; "
            "at least 3 are needed: record longer after the step"
        )
    # Envelope slope over the first half for the decay guess.
    analytic = np.abs(analytic_signal(detrended))
    half = slice(x.size // 10, x.size // 2)
    slope = np.polyfit(t[half], np.log(analytic[half] + 1e-12), 1)[0]
    sigma0 = float(np.clip(-slope, 0.05, 0.5 * 2 * math.pi * f0))
    if duration_s is None and x.size * dt * sigma0 > 8.0:
        # Past about eight time constants only noise and baseline remain.
        keep = max(round(8.0 / (sigma0 * dt)), round(4.0 / (f0 * dt)), 32)
        x, t = x[:keep], t[:keep]
        detrended = x - np.polyval(np.polyfit(t, x, baseline_order), t)
    best = None
    coeffs = np.polyfit(t, x, baseline_order)[::-1]
    for sigma_start in (sigma0, 2 * math.pi * f0 * 0.005, 2 * math.pi * f0 * 0.03):
        p0 = [2 * math.pi * f0, sigma_start, float(detrended[0]), 0.0, *coeffs]
        try:
            with _pywarnings.catch_warnings():
                _pywarnings.simplefilter("ignore", optimize.OptimizeWarning)
                popt, pcov = optimize.curve_fit(_damped, t, x, p0=p0, maxfev=4000)
        except (RuntimeError, ValueError):
            continue
        cost = float(np.sum((_damped(t, *popt) - x) ** 2))
        if popt[1] > 0 and np.all(np.isfinite(pcov)) and (best is None or cost < best[0]):
            best = (cost, popt, pcov)
    if best is None:
        raise NoResonanceError(
            f"no decaying oscillation near {f0:.3g} Hz could be fitted; check the start index"
        )
    cost, popt, pcov = best
    omega_d, sigma = float(popt[0]), float(popt[1])
    omega_n = math.hypot(omega_d, sigma)
    # Delta method: gradients of ln omega_n and ln zeta in (omega_d, sigma).
    c2 = pcov[:2, :2]
    g_wn = np.array([omega_d, sigma]) / omega_n**2
    g_zeta = np.array([0.0, 1.0 / sigma]) - g_wn
    se_wn = math.sqrt(max(float(g_wn @ c2 @ g_wn), 0.0))
    se_zeta = math.sqrt(max(float(g_zeta @ c2 @ g_zeta), 0.0))
    f_n = omega_n / (2 * math.pi)
    f_ci = _log_interval(f_n, se_wn)
    if f_ci[1] == math.inf:
        # A flat record (a mode damped out within a period, or below the speed's
        # quantum) leaves the fitted frequency free: no ring-down was seen.
        raise NoResonanceError(
            f"no decaying oscillation near {f0:.3g} Hz could be pinned down: the fit leaves "
            "its frequency undetermined"
        )
    zeta = sigma / omega_n
    zeta_ci = _log_interval(zeta, se_zeta)
    amplitude = math.hypot(float(popt[2]), float(popt[3]))
    rms = math.sqrt(cost / x.size) / amplitude if amplitude > 0 else math.inf
    notes = []
    if zeta_ci[1] > 1.5 * zeta_ci[0]:
        notes.append(
            f"ring-down damping poorly determined: zeta = {zeta:.3g}, 95% interval "
            f"{zeta_ci[0]:.3g} to {zeta_ci[1]:.3g}"
        )
    if sigma * x.size * dt < 1.0:
        notes.append(
            "the record ends before the oscillation has decayed by 1/e; "
            "the damping rests on a short part of the envelope"
        )
    return Ringdown(
        frequency_hz=f_n,
        frequency_ci_hz=f_ci,
        zeta=zeta,
        zeta_ci=zeta_ci,
        t_osc_s=1.0 / f_n,
        t_osc_ci_s=(1.0 / f_ci[1], 1.0 / f_ci[0]),
        decay_time_s=1.0 / sigma,
        amplitude=amplitude,
        rms_residual=rms,
        warnings=tuple(notes),
    )


#: Largest half-width of a log-normal interval, in logs; beyond it nothing is known.
_MAX_LOG_HALF_WIDTH = 300.0


def _log_interval(value: float, se_log: float) -> tuple[float, float]:
    """95 % interval of a positive estimate with standard error ``se_log`` of its log.

    ``(0, inf)`` when the half-width exceeds :data:`_MAX_LOG_HALF_WIDTH` (a fit that
    says nothing of the value; its exponential would overflow a float).
    """
    half = _Z95 * se_log
    if not math.isfinite(half) or half > _MAX_LOG_HALF_WIDTH:
        return (0.0, math.inf)
    return (value * math.exp(-half), value * math.exp(half))


def cross_check(
    resonance_hz: float,
    resonance_ci_hz: tuple[float, float],
    zeta: float,
    zeta_ci: tuple[float, float],
    ringdown: Ringdown,
) -> list[str]:
    """Warnings where an FRF/model result and a ring-down disagree (intervals disjoint).

    Parameters
    ----------
    resonance_hz, zeta : float
        Model (or peak) resonance, Hz, and damping ratio.
    resonance_ci_hz, zeta_ci : tuple of float
        Their 95% intervals.
    ringdown : Ringdown
        The ring-down result.
    """
    notes = []
    if resonance_ci_hz[1] < ringdown.frequency_ci_hz[0] or (
        ringdown.frequency_ci_hz[1] < resonance_ci_hz[0]
    ):
        notes.append(
            f"resonance disagrees: {resonance_hz:.4g} Hz from the FRF, "
            f"{ringdown.frequency_hz:.4g} Hz from the ring-down"
        )
    if zeta_ci[1] < ringdown.zeta_ci[0] or ringdown.zeta_ci[1] < zeta_ci[0]:
        notes.append(
            f"damping disagrees: zeta {zeta:.3g} from the FRF, {ringdown.zeta:.3g} from the "
            "ring-down (speed-loop action damps a closed-loop ring-down)"
        )
    return notes
