"""Excitation signals for identification: PRBS, log chirp, multisine, step, pulse.

API
---
``prbs(amplitude, sample_period_s, duration_s=None, order=None, clock_divider=1, seed=1)``
``log_chirp(amplitude, sample_period_s, duration_s, f_start_hz, f_stop_hz)``
``multisine(amplitude, sample_period_s, band_hz, *, period_s=1.0, periods=None,
duration_s=None)``
``step(amplitude, sample_period_s, duration_s, *, delay_s=0.0)``
``pulse(amplitude, sample_period_s, duration_s, width_s, *, delay_s=0.0)``
``doublet_train(amplitude, sample_period_s, duration_s, *, width_s=(..), rest_s=(..), seed=1)``
``plan_segments(speed_rad_s, duration_s, settle_s, travel_rad)`` -> :class:`SegmentPlan`

Each returns an :class:`Excitation` (frozen): ``samples`` (n,) in the amplitude's
unit (N m for a torque offset), ``sample_period_s``, ``kind``, ``amplitude``,
``band_hz`` (the band the signal excites usefully), ``crest_factor``,
``period_samples`` (periodic signals) and ``spectrum()``. Requests outside the
Nyquist band, or longer than :data:`MAX_SAMPLES`, raise
:class:`~identification.errors.ExcitationError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from identification._dsp import max_len_seq
from identification.errors import ExcitationError

#: Longest excitation accepted, samples (about 2.8 h at 1 kHz).
MAX_SAMPLES = 10_000_000

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Excitation:
    """A sampled excitation signal.

    Attributes
    ----------
    samples : ndarray of float, shape (n,)
        Signal value held from ``k * sample_period_s``; unit of ``amplitude`` (N m).
    sample_period_s : float
        Sample period, s.
    kind : str
        ``"prbs"``, ``"log_chirp"``, ``"multisine"``, ``"step"`` or ``"pulse"``.
    amplitude : float
        Peak value requested (N m for a torque offset).
    band_hz : tuple of float
        (low, high) band the signal excites with useful power, Hz.
    crest_factor : float
        Peak over RMS of ``samples`` (1 for a PRBS, sqrt 2 for a sine).
    period_samples : int or None
        Length of one period of a periodic signal (PRBS, multisine), samples.
    """

    samples: FloatArray
    sample_period_s: float
    kind: str
    amplitude: float
    band_hz: tuple[float, float]
    crest_factor: float
    period_samples: int | None = None

    @property
    def duration_s(self) -> float:
        """Length of the signal, s."""
        return self.samples.size * self.sample_period_s

    @property
    def time_s(self) -> FloatArray:
        """Sample instants, s, shape (n,)."""
        return np.arange(self.samples.size, dtype=np.float64) * self.sample_period_s

    def spectrum(self) -> tuple[FloatArray, FloatArray]:
        """One-sided amplitude spectrum of the whole signal.

        Returns
        -------
        freq_hz : ndarray, shape (n // 2 + 1,)
            Frequencies, Hz.
        amplitude : ndarray, shape (n // 2 + 1,)
            Amplitude of the sinusoid at each frequency, signal unit (a sine of
            amplitude A on a bin reads A).
        """
        n = self.samples.size
        spec = np.abs(np.fft.rfft(self.samples)) * 2.0 / n
        spec[0] /= 2.0
        if n % 2 == 0:
            spec[-1] /= 2.0
        return np.asarray(np.fft.rfftfreq(n, self.sample_period_s), dtype=np.float64), spec


def _check_common(amplitude: float, sample_period_s: float) -> tuple[float, float]:
    amplitude = float(amplitude)
    period = float(sample_period_s)
    if not (math.isfinite(amplitude) and amplitude > 0.0):
        raise ExcitationError(f"amplitude must be positive and finite, got {amplitude!r}")
    if not (math.isfinite(period) and period > 0.0):
        raise ExcitationError(f"sample period must be positive and finite, got {period!r} s")
    return amplitude, period


def _n_samples(duration_s: float, sample_period_s: float) -> int:
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ExcitationError(f"duration must be positive and finite, got {duration_s!r} s")
    n = round(duration_s / sample_period_s)
    if n < 2:
        raise ExcitationError(
            f"duration {duration_s} s is shorter than two samples of {sample_period_s} s"
        )
    if n > MAX_SAMPLES:
        raise ExcitationError(
            f"duration {duration_s} s is {n} samples, over the limit of {MAX_SAMPLES}; "
            "split the experiment"
        )
    return n


def _crest(samples: FloatArray) -> float:
    rms = float(np.sqrt(np.mean(samples**2)))
    return float(np.max(np.abs(samples))) / rms if rms > 0.0 else math.inf


def _check_band(band_hz: tuple[float, float], sample_period_s: float) -> tuple[float, float]:
    low, high = float(band_hz[0]), float(band_hz[1])
    nyquist = 0.5 / sample_period_s
    if not (0.0 <= low < high):
        raise ExcitationError(f"band must satisfy 0 <= f1 < f2, got ({low}, {high}) Hz")
    if high >= nyquist:
        raise ExcitationError(
            f"band upper edge {high} Hz is not below the Nyquist frequency {nyquist:g} Hz"
        )
    return low, high


def prbs(
    amplitude: float,
    sample_period_s: float,
    duration_s: float | None = None,
    order: int | None = None,
    clock_divider: int = 1,
    seed: int = 1,
) -> Excitation:
    """Maximum-length pseudo-random binary sequence, values +-amplitude.

    Parameters
    ----------
    amplitude : float
        Level of the two values, N m.
    sample_period_s : float
        Sample period, s.
    duration_s : float, optional
        Length of the signal, s; whole periods repeat and the last is cut. Without
        it the signal is exactly one period.
    order : int, optional
        Register length (period ``2**order - 1`` bits). Default: the shortest
        sequence whose period covers ``duration_s`` (no repetition).
    clock_divider : int
        Each bit lasts this many samples; moves the first spectral null to
        ``1 / (clock_divider * sample_period_s)``.
    seed : int
        Non-zero start state of the register (different seeds shift the sequence).

    Returns
    -------
    Excitation
        ``band_hz`` runs from the period's fundamental to the -3 dB frequency
        ``0.443 / (clock_divider * sample_period_s)`` (capped below Nyquist).
    """
    amplitude, period = _check_common(amplitude, sample_period_s)
    if clock_divider < 1:
        raise ExcitationError(f"clock_divider must be at least 1, got {clock_divider}")
    if duration_s is None and order is None:
        raise ExcitationError("give the PRBS a duration_s or an order")
    n_total = None if duration_s is None else _n_samples(duration_s, period)
    if order is None:
        assert n_total is not None
        bits_needed = math.ceil(n_total / clock_divider)
        order = max(3, math.ceil(math.log2(bits_needed + 1)))
    if not 3 <= order <= 32:
        raise ExcitationError(f"PRBS order must be between 3 and 32, got {order}")
    bits = 2**order - 1
    period_samples = bits * clock_divider
    if n_total is None:
        n_total = period_samples
        if n_total > MAX_SAMPLES:
            raise ExcitationError(
                f"a PRBS of order {order} is {n_total} samples, over the limit of {MAX_SAMPLES}"
            )
    n_bits = min(bits, math.ceil(n_total / clock_divider))
    state = np.array([(seed >> i) & 1 for i in range(order)], dtype=np.int8)
    if not state.any():
        raise ExcitationError("PRBS seed must have a non-zero bit among the register's bits")
    sequence = max_len_seq(order, state, n_bits)
    one_period = np.repeat(sequence.astype(np.float64) * 2.0 - 1.0, clock_divider)
    reps = math.ceil(n_total / one_period.size)
    samples = amplitude * np.tile(one_period, reps)[:n_total]
    high = min(0.443 / (clock_divider * period), 0.499 / period)
    low = 1.0 / (min(period_samples, n_total) * period)
    return Excitation(
        samples, period, "prbs", amplitude, (low, high), _crest(samples), period_samples
    )


def log_chirp(
    amplitude: float,
    sample_period_s: float,
    duration_s: float,
    f_start_hz: float,
    f_stop_hz: float,
) -> Excitation:
    """Logarithmic (exponential) sine sweep from ``f_start_hz`` to ``f_stop_hz``.

    Parameters
    ----------
    amplitude : float
        Sine amplitude, N m.
    sample_period_s : float
        Sample period, s.
    duration_s : float
        Sweep time, s.
    f_start_hz, f_stop_hz : float
        Start and end frequencies, Hz; both positive and below Nyquist.
    """
    amplitude, period = _check_common(amplitude, sample_period_s)
    low, high = _check_band((min(f_start_hz, f_stop_hz), max(f_start_hz, f_stop_hz)), period)
    if low <= 0.0:
        raise ExcitationError("a logarithmic chirp needs a start frequency above 0 Hz")
    n = _n_samples(duration_s, period)
    if low < 1.0 / (n * period):
        raise ExcitationError(
            f"start frequency {low} Hz is below 1/duration = {1.0 / (n * period):.3g} Hz"
        )
    t = np.arange(n) * period
    from scipy import signal as sps  # half a second to import: only for a chirp

    samples = amplitude * sps.chirp(
        t, f0=f_start_hz, t1=n * period, f1=f_stop_hz, method="logarithmic", phi=-90.0
    )
    return Excitation(samples, period, "log_chirp", amplitude, (low, high), _crest(samples))


def multisine(
    amplitude: float,
    sample_period_s: float,
    band_hz: tuple[float, float],
    *,
    period_s: float = 1.0,
    periods: int | None = None,
    duration_s: float | None = None,
) -> Excitation:
    """Periodic sum of equal-amplitude sines on every line of ``1/period_s`` in a band.

    Schroeder phases (phi_k = -pi k (k-1) / K) keep the crest factor low.

    Parameters
    ----------
    amplitude : float
        Peak of the sum, N m (the lines share it equally).
    sample_period_s : float
        Sample period, s.
    band_hz : tuple of float
        (f1, f2) excited band, Hz; f2 below Nyquist.
    period_s : float
        Period of the signal, s; the line spacing is ``1/period_s`` Hz.
    periods : int, optional
        Number of periods (default 1 unless ``duration_s`` is given).
    duration_s : float, optional
        Length, s; rounded to whole periods (at least one).
    """
    amplitude, period = _check_common(amplitude, sample_period_s)
    low, high = _check_band(band_hz, period)
    n_period = _n_samples(period_s, period)
    if periods is None:
        periods = 1 if duration_s is None else max(1, round(duration_s / (n_period * period)))
    if periods < 1:
        raise ExcitationError(f"periods must be at least 1, got {periods}")
    if n_period * periods > MAX_SAMPLES:
        raise ExcitationError(
            f"{periods} periods of {n_period} samples exceed the limit of {MAX_SAMPLES}"
        )
    df = 1.0 / (n_period * period)
    lines = np.arange(max(1, math.ceil(low / df)), math.floor(high / df) + 1)
    lines = lines[lines < n_period / 2]
    if lines.size == 0:
        raise ExcitationError(
            f"no line of the {df:g} Hz grid falls in ({low}, {high}) Hz; lengthen period_s"
        )
    k = np.arange(1, lines.size + 1)
    phases = -np.pi * k * (k - 1) / lines.size
    t = np.arange(n_period) * period
    one = np.cos(2.0 * np.pi * df * np.outer(t, lines) + phases).sum(axis=1)
    one *= amplitude / np.max(np.abs(one))
    samples = np.tile(one, periods)
    band = (float(lines[0] * df), float(lines[-1] * df))
    return Excitation(samples, period, "multisine", amplitude, band, _crest(samples), n_period)


def step(
    amplitude: float, sample_period_s: float, duration_s: float, *, delay_s: float = 0.0
) -> Excitation:
    """Torque step of height ``amplitude`` after ``delay_s``, held to the end.

    Parameters
    ----------
    amplitude : float
        Step height, N m.
    sample_period_s : float
        Sample period, s.
    duration_s : float
        Record length, s.
    delay_s : float
        Time before the step, s.
    """
    return _pulse(amplitude, sample_period_s, duration_s, None, delay_s, "step")


def pulse(
    amplitude: float,
    sample_period_s: float,
    duration_s: float,
    width_s: float,
    *,
    delay_s: float = 0.0,
) -> Excitation:
    """Rectangular torque pulse of ``width_s`` after ``delay_s``.

    Parameters
    ----------
    amplitude : float
        Pulse height, N m.
    sample_period_s : float
        Sample period, s.
    duration_s : float
        Record length, s.
    width_s : float
        Pulse width, s (at least one sample).
    delay_s : float
        Time before the pulse, s.
    """
    return _pulse(amplitude, sample_period_s, duration_s, width_s, delay_s, "pulse")


def _pulse(
    amplitude: float,
    sample_period_s: float,
    duration_s: float,
    width_s: float | None,
    delay_s: float,
    kind: str,
) -> Excitation:
    amplitude, period = _check_common(amplitude, sample_period_s)
    n = _n_samples(duration_s, period)
    start = round(delay_s / period)
    if not 0 <= start < n:
        raise ExcitationError(f"delay {delay_s} s must lie inside the {n * period:g} s record")
    samples = np.zeros(n)
    if width_s is None:
        samples[start:] = amplitude
        high = 0.5 / period
    else:
        width = round(width_s / period)
        if width < 1 or start + width > n:
            raise ExcitationError(
                f"pulse width {width_s} s must be at least one sample and end inside the record"
            )
        samples[start : start + width] = amplitude
        # First spectral null of a rectangular pulse: 1/width.
        high = min(0.5 / period, 1.0 / (width * period))
    return Excitation(samples, period, kind, amplitude, (0.0, high), _crest(samples))


def doublet_train(
    amplitude: float,
    sample_period_s: float,
    duration_s: float,
    *,
    width_s: tuple[float, float] = (0.002, 0.02),
    rest_s: tuple[float, float] = (0.1, 0.3),
    seed: int = 1,
) -> Excitation:
    """Torque doublets (``+amplitude`` then ``-amplitude``, equal widths), each followed by a rest.

    For torque mode (no speed loop): a doublet gives the axis no net speed, so
    the speed stays between zero and ``amplitude * width / J`` however long the
    record, and each rest at zero torque is a free ring-down of the resonance.
    The widths vary at random so that the doublets' spectral nulls (at
    multiples of ``1 / width``) do not line up.

    Parameters
    ----------
    amplitude : float
        Torque of each half, N m.
    sample_period_s : float
        Sample period, s.
    duration_s : float
        Record length, s.
    width_s : (float, float)
        Shortest and longest width of one half of a doublet, s.
    rest_s : (float, float)
        Shortest and longest rest after a doublet, s.
    seed : int
        Seed of the widths and rests.
    """
    amplitude, period = _check_common(amplitude, sample_period_s)
    n = _n_samples(duration_s, period)
    w_lo, w_hi = _holds(width_s, period, n, shortest=1)
    r_lo, r_hi = _holds(rest_s, period, n)
    rng = np.random.default_rng(seed)
    samples = np.zeros(n)
    k = 0
    while k + 2 * w_lo <= n:
        width = int(rng.integers(w_lo, w_hi + 1))
        width = min(width, (n - k) // 2)
        samples[k : k + width] = amplitude
        samples[k + width : k + 2 * width] = -amplitude
        k += 2 * width + int(rng.integers(r_lo, r_hi + 1))
    high = min(0.5 / period, 1.0 / (w_lo * period))
    return Excitation(samples, period, "step", amplitude, (0.0, high), _crest(samples))


def _holds(
    span_s: tuple[float, float], period: float, n: int, shortest: int = 2
) -> tuple[int, int]:
    lo_s, hi_s = float(span_s[0]), float(span_s[1])
    if not (math.isfinite(lo_s) and math.isfinite(hi_s) and 0.0 < lo_s <= hi_s):
        raise ExcitationError(f"hold times must satisfy 0 < shortest <= longest, got {span_s} s")
    lo = max(shortest, round(lo_s / period))
    hi = max(lo, round(hi_s / period))
    return min(lo, n), min(hi, n)


#: A planned segment leaves at least this fraction of the travel window unused, for
#: the excitation's own motion and the stop.
TRAVEL_MARGIN = 0.8
#: Shortest excitation segment planned, s: shorter ones resolve too little of the band.
MIN_SEGMENT_S = 1.0
#: Most segments a plan splits an excitation into.
MAX_SEGMENTS = 64


@dataclass(frozen=True)
class SegmentPlan:
    """How a closed-loop excitation at constant speed fits into a travel window.

    Segment ``i`` settles at ``speeds_rad_s[i]`` and is then excited for
    ``segment_s``; the signs alternate, so the axis goes back and forth and no
    segment crosses zero speed while it is analysed.

    Attributes
    ----------
    speeds_rad_s : tuple of float
        Speed held in each segment, rad/s.
    segment_s : float
        Excitation length of each segment, s.
    settle_s : float
        Settling time before each segment's excitation, s.
    excursion_rad : float
        Largest distance from the start the speeds alone take the axis, rad.
    """

    speeds_rad_s: tuple[float, ...]
    segment_s: float
    settle_s: float
    excursion_rad: float

    @property
    def segments(self) -> int:
        """Number of segments."""
        return len(self.speeds_rad_s)


def _excursion(speed: float, segment_s: float, settle_s: float, count: int) -> float:
    """Largest distance from the start over ``count`` alternating segments, rad.

    Each segment ramps to its speed over the first half of ``settle_s`` (from
    zero for the first, from the opposite speed for the others), holds it for
    the rest of the settling and the excitation.
    """
    pos, worst = 0.0, 0.0
    v = abs(speed)
    for i in range(count):
        sign = 1.0 if i % 2 == 0 else -1.0
        ramp = 0.25 * settle_s * v if i == 0 else 0.0  # a symmetric reversal nets zero
        pos += sign * (ramp + v * (0.5 * settle_s + segment_s))
        worst = max(worst, abs(pos))
    return worst


def plan_segments(
    speed_rad_s: float, duration_s: float, settle_s: float, travel_rad: float | None
) -> SegmentPlan:
    """Split an excitation at constant speed so that the axis stays in the travel window.

    Parameters
    ----------
    speed_rad_s : float
        Speed held during the excitation, rad/s (not zero).
    duration_s : float
        Total excitation length asked for, s.
    settle_s : float
        Settling time before each segment, s.
    travel_rad : float or None
        Travel window, rad (``None``: no limit, one segment).

    Returns
    -------
    SegmentPlan
        One segment when it fits, else the fewest alternating segments that fit
        inside :data:`TRAVEL_MARGIN` of the window.

    Raises
    ------
    ExcitationError
        Not even segments of :data:`MIN_SEGMENT_S` (or :data:`MAX_SEGMENTS` of
        them) fit; the message says what would.
    """
    v = float(speed_rad_s)
    if not (math.isfinite(v) and v != 0.0):
        raise ExcitationError(f"the held speed must be finite and not zero, got {v!r} rad/s")
    if travel_rad is None or _excursion(v, duration_s, settle_s, 1) <= TRAVEL_MARGIN * travel_rad:
        excursion = _excursion(v, duration_s, settle_s, 1)
        return SegmentPlan((v,), float(duration_s), float(settle_s), excursion)
    allowed = TRAVEL_MARGIN * travel_rad
    for count in range(2, MAX_SEGMENTS + 1):
        segment_s = duration_s / count
        if segment_s < MIN_SEGMENT_S:
            break
        excursion = _excursion(v, segment_s, settle_s, count)
        if excursion <= allowed:
            speeds = tuple(v if i % 2 == 0 else -v for i in range(count))
            return SegmentPlan(speeds, segment_s, float(settle_s), excursion)
    # The shortest segments allowed: the speed at which they would fit.
    count = max(2, min(MAX_SEGMENTS, math.ceil(duration_s / MIN_SEGMENT_S)))
    fits_rad_s = allowed / _excursion(1.0, duration_s / count, settle_s, count)
    raise ExcitationError(
        f"the experiment cannot stay inside the travel window of +-{travel_rad:g} rad: "
        f"at {abs(v):g} rad/s even {MIN_SEGMENT_S:g} s segments in alternating direction "
        f"move the axis {_excursion(v, MIN_SEGMENT_S, settle_s, 2):.3g} rad; give a lower "
        f"--speed (at most {fits_rad_s:.2g} rad/s) or a larger --max-travel"
    )
