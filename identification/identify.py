"""One call from a capture to the resonance: FRF, peaks, two-mass model fit.

API
---
``identify(torque_nm, speed_rad_s, sample_period_s, *, injected_nm=None,
feedback="motor", speed_loop=None, band_hz=None, lag_pole_rad_s=None,
resonance_ratio=None, resolution_hz=None, coherence_min=0.6) -> Identification``

:class:`Identification` (frozen): ``model`` (:class:`TwoMassFit`), ``modes``
(FRF peaks, dominant first), ``antiresonances``, ``plant_frf`` and
``open_loop_frf`` (:class:`Frf`), ``coherence_at_resonance``, ``closed_loop``,
``warnings``, ``interval`` (what the intervals include: :class:`HonestInterval`);
shortcuts ``resonance_hz``, ``resonance_ci_hz``, ``zeta_p``,
``zeta_p_ci``, ``t_osc_s``, ``t_osc_ci_s``.

Steps: Welch FRF (closed-loop aware) -> peaks and notches relative to the rigid
body -> two-mass record fit searched around the dominant peak (or, without a
convincing one, over the whole band: a mode narrower than the Welch bins shows
no peak) -> Nyquist and coherence checks.

Closed-loop data (``injected_nm`` differs from the torque demand) should come
with ``speed_loop``: the fit then models the drive's PI between samples, which
otherwise makes the mode look more damped and shifts its peak.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.fft import next_fast_len

from identification._dsp import peaks_by_prominence
from identification._models import SpeedLoop
from identification._signals import as_signal, check_not_saturated, check_period, same_length
from identification.errors import (
    FitFailedError,
    GroundedAxisError,
    NoResonanceError,
    NyquistLimitError,
    UnresolvedModeError,
)
from identification.frf import Frf, closed_loop_frf, estimate_frf
from identification.resonance import (
    Mode,
    closed_loop_inertia,
    find_antiresonances,
    find_resonances,
    rigid_body_inertia,
)
from identification.twomass import ModalGuess, TwoMassFit, fit_two_mass_records
from identification.uncertainty import HonestInterval, honest_fit

#: A resonance above this fraction of the sample rate is not trusted (aliasing, lags).
NYQUIST_FRACTION = 0.4


@dataclass(frozen=True, eq=False)
class Identification:
    """Everything one identification experiment yields.

    Attributes
    ----------
    model : TwoMassFit
        The fitted two-mass model with 95% intervals: the numbers to use.
    modes : tuple of Mode
        Resonance peaks of ``plant_frf``, the dominant first (may be empty when
        the resonance was found from its antiresonance).
    antiresonances : tuple of Mode
        Antiresonance notches of ``plant_frf``.
    plant_frf : Frf
        Measured speed per torque demand (S_dy / S_du in closed loop), (rad/s)/(N m).
    open_loop_frf : Frf or None
        Measured open loop L = S_dd / S_du - 1 (closed-loop data only).
    coherence_at_resonance : float
        Coherence of ``plant_frf`` at the fitted resonance.
    closed_loop : bool
        Whether the data came from a running speed loop.
    warnings : tuple of str
        Everything the data support poorly; empty when all is well.
    interval : HonestInterval or None
        What the model's resonance and damping intervals include (the fit's own
        interval widened by the spread over segments of the record).
    """

    model: TwoMassFit
    modes: tuple[Mode, ...]
    antiresonances: tuple[Mode, ...]
    plant_frf: Frf
    open_loop_frf: Frf | None
    coherence_at_resonance: float
    closed_loop: bool
    warnings: tuple[str, ...] = field(default=())
    interval: HonestInterval | None = None

    @property
    def resonance_hz(self) -> float:
        """Fitted resonance, Hz."""
        return self.model.resonance_hz

    @property
    def resonance_ci_hz(self) -> tuple[float, float]:
        """95% interval of the resonance, Hz."""
        return self.model.resonance_ci_hz

    @property
    def zeta_p(self) -> float:
        """Fitted pole damping ratio."""
        return self.model.zeta_p

    @property
    def zeta_p_ci(self) -> tuple[float, float]:
        """95% interval of the damping ratio."""
        return self.model.zeta_p_ci

    @property
    def t_osc_s(self) -> float:
        """Oscillation period 2 pi / omega_p, s."""
        return self.model.t_osc_s

    @property
    def t_osc_ci_s(self) -> tuple[float, float]:
        """95% interval of the oscillation period, s."""
        return self.model.t_osc_ci_s


#: Template of the periodicity check of a long record, samples: its correlation with the
#: record's first half is computed block by block (the exact autocorrelation of an hour
#: took an FFT of twice its length, 145 MB and most of a second).
LINE_SPECTRUM_WINDOW = 2**16
#: A normalised correlation above this at a lag of 32 samples or more is a repeat.
LINE_SPECTRUM_MIN_CORRELATION = 0.95


def _line_spectrum(excitation: np.ndarray) -> bool:
    """Whether the excitation repeats itself within the record (a multisine, a short PRBS).

    A repeat is a lag from 32 samples to half the record at which the record matches
    itself (normalised correlation above 0.95). Up to four windows long the whole
    autocorrelation is taken; a longer record compares its first
    :data:`LINE_SPECTRUM_WINDOW` samples with every stretch of its first half.
    """
    n = excitation.size
    if n < 64:
        return False
    if n <= 4 * LINE_SPECTRUM_WINDOW:
        return _repeats_exact(excitation)
    mean = float(np.mean(excitation))
    width = LINE_SPECTRUM_WINDOW
    template = excitation[:width] - mean
    template_energy = float(template @ template)
    if template_energy <= 0.0:
        return False
    size = 4 * width
    template_f = np.conj(np.fft.rfft(template, size))
    hop = size - width
    last_lag = n // 2
    for start in range(0, last_lag + 1, hop):
        block = excitation[start : start + size] - mean
        # Lag k of this block: sum_i template[i] block[k + i], for k + width <= len(block).
        lags = block.size - width + 1
        corr = np.fft.irfft(np.fft.rfft(block, size) * template_f, size)[:lags]
        energy = np.concatenate([[0.0], np.cumsum(block * block)])
        stretch = energy[width : width + lags] - energy[:lags]
        lag = start + np.arange(lags)
        use = (lag >= 32) & (lag <= last_lag) & (stretch > 0.0)
        if not use.any():
            continue
        rho = corr[use] / np.sqrt(template_energy * stretch[use])
        if float(np.max(rho)) > LINE_SPECTRUM_MIN_CORRELATION:
            return True
    return False


def _repeats_exact(excitation: np.ndarray) -> bool:
    """:func:`_line_spectrum` on the whole autocorrelation (records of a few windows)."""
    x = excitation - excitation.mean()
    n = x.size
    power = float(np.mean(x**2))
    # Zero-padded to at least 2n (no circular wrap) and to a length with small prime
    # factors: 2n itself can hold a large prime.
    size = next_fast_len(2 * n, real=True)
    spec_power = np.abs(np.fft.rfft(x, size)) ** 2
    acf = np.fft.irfft(spec_power, size)[: n // 2 + 1]
    overlap = n - np.arange(n // 2 + 1)
    normalised = acf / (overlap * power)
    return bool(np.max(normalised[32:]) > LINE_SPECTRUM_MIN_CORRELATION)


def _convincing(model: TwoMassFit) -> bool:
    """Whether a mode found by a blind model search is real rather than fitted noise."""
    f_low, f_high = model.resonance_ci_hz
    narrow = f_high - f_low < 0.02 * model.resonance_hz
    # Up to 0.4: a load-side mode at zeta 0.25-0.3, pinned to 0.1 % (measured), is a mode.
    damped_like_a_mode = model.zeta_p < 0.4 and model.zeta_p_ci[1] < 2.0 * model.zeta_p
    compliant = model.feedback == "load" or model.resonance_ratio_ci[0] > 1.005
    return bool(narrow and damped_like_a_mode and compliant)


#: A mode seen but not pinned down spans at most this ratio of its interval's edges.
UNRESOLVED_SPAN_MAX = 1.5
#: ... and its damping interval ends below this (the fit's ceiling is 0.7).
UNRESOLVED_ZETA_MAX = 0.7


def _seen_unpinned(model: TwoMassFit, band: tuple[float, float], top_hz: float) -> bool:
    """Whether an unconvincing blind fit still shows a compliant mode inside the band.

    A rigid axis gives Rr indistinguishable from 1 (motor side) or a frequency
    interval spanning octaves; a mode that a stiff loop masks, or that rings longer
    than the record, gives a compliant Rr and a frequency known to some percent
    with its damping bounded, yet not pinned to :func:`_convincing`'s 2 %.
    """
    f_low, f_high = model.resonance_ci_hz
    compliant = model.feedback == "load" or model.resonance_ratio_ci[0] > 1.005
    inside = band[0] <= model.resonance_hz <= min(band[1], top_hz)
    bounded = f_high < UNRESOLVED_SPAN_MAX * f_low and model.zeta_p_ci[1] < UNRESOLVED_ZETA_MAX
    return bool(compliant and inside and bounded)


#: Factors on the rigid-body J of the last blind searches (a light load's mode below the
#: band the J was read in), and the Rr they start from.
LIGHT_LOAD_J_FACTORS = (1.0, 1.35, 1.7)
LIGHT_LOAD_RATIO = 1.1


#: Below this share of the band's bins with enough coherence, the data are too thin to show a mode.
THIN_COHERENT_FRACTION = 0.1
#: The lowest coherent bins of a free axis lag the torque by about 90 deg (an integrator);
#: within this of 0 deg the speed follows the torque: the axis is held to the ground, deg.
GROUNDED_PHASE_DEG = 45.0


def _no_resonance(
    frf: Frf, band: tuple[float, float], coherence_min: float, otherwise: str
) -> NoResonanceError:
    """One message for every way the data fail to show a mode: what they lack.

    The reason is read from the data (not from the step that gave up), so repeat
    runs of one experiment say the same: the speed that does not integrate the
    torque (a grounded axis the model cannot describe), else too few coherent
    bins, else ``otherwise`` (the search's own reason).

    Parameters
    ----------
    frf : Frf
        The plant's measured response, (rad/s)/(N m).
    band : (float, float)
        The band searched, Hz.
    coherence_min : float
        Coherence a bin needs to count.
    otherwise : str
        The reason when the data lack neither.
    """
    head = f"no resonance between {band[0]:.3g} and {band[1]:.3g} Hz that the data support"
    in_band = (frf.freq_hz >= band[0]) & (frf.freq_hz <= band[1])
    coherent = np.flatnonzero(in_band & (frf.coherence >= coherence_min))
    lowest = coherent[:3]
    if lowest.size == 3 and frf.freq_hz[lowest[-1]] <= band[0] + 5.0 * frf.resolution_hz:
        # A free axis integrates the torque (-90 deg below its modes); near 0 deg the
        # friction or a voltage drive's back-EMF dominates the inertia there.
        phase_deg = float(np.median(np.degrees(np.angle(frf.response[lowest]))))
        if abs(phase_deg) < GROUNDED_PHASE_DEG:
            return GroundedAxisError(
                f"{head}: the speed does not integrate the torque (at "
                f"{frf.freq_hz[lowest[0]]:.3g}-{frf.freq_hz[lowest[-1]]:.3g} Hz it follows at "
                f"{phase_deg:+.0f} deg, a free axis at -90 deg): friction or a voltage drive's "
                "back-EMF holds the axis, and the two-mass model (a free rigid body and one "
                "mode) cannot describe it"
            )
    n_band = int(np.count_nonzero(in_band))
    if coherent.size < max(3.0, THIN_COHERENT_FRACTION * n_band):
        # The same words whatever the count (repeat runs say the same).
        return NoResonanceError(
            f"{head}: the torque reached the axis (coherence >= {coherence_min:g}) in only "
            f"{coherent.size} of the band's {n_band} bins, too few to show a mode"
        )
    return NoResonanceError(f"{head}: {otherwise}")


#: A peak of measured over fitted response at least this high is a mode the model lacks, dB.
UNMODELLED_MIN_DB = 6.0
#: Peaks within this relative distance of the fitted resonance belong to it.
SAME_MODE_TOLERANCE = 0.15


def _unmodelled_modes(
    frf: Frf,
    model: TwoMassFit,
    band: tuple[float, float],
    coherence_min: float,
    known: list[Mode],
    j_total: float,
) -> list[Mode]:
    """Resonances the two-mass fit does not describe: peaks of |measured / model|.

    A second mode near a stronger one need not stand out of the plain FRF by
    6 dB, but it does out of the ratio to the fitted model (which takes the first).
    In closed loop the ratio is of the plant estimate, as the model is of the plant.
    """
    keep = (frf.freq_hz >= band[0]) & (
        frf.freq_hz <= min(band[1], NYQUIST_FRACTION / frf.sample_period_s)
    )
    keep &= frf.coherence >= coherence_min
    index = np.flatnonzero(keep)
    if index.size < 5:
        return []
    freq = frf.freq_hz[index]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio_db = 20.0 * np.log10(np.abs(frf.response[index] / model.response(freq)))
    ok = np.isfinite(ratio_db)
    freq, ratio_db, index = freq[ok], ratio_db[ok], index[ok]
    if freq.size < 5:
        return []
    peaks, prominences = peaks_by_prominence(ratio_db, UNMODELLED_MIN_DB)
    rigid_db = 20.0 * np.log10(np.abs(frf.response[index]) * 2.0 * math.pi * freq * j_total)
    found: list[Mode] = []
    taken = [model.resonance_hz, *(m.frequency_hz for m in known)]
    for i, prominence in zip(peaks, prominences, strict=True):
        f = float(freq[i])
        if any(abs(f / other - 1.0) <= SAME_MODE_TOLERANCE for other in taken):
            continue
        if ratio_db[i] < UNMODELLED_MIN_DB:
            continue
        # The model's own antiresonance makes a ratio peak too: a mode is also a peak of
        # the measured response itself.
        near = rigid_db[max(i - 2, 0) : i + 3]
        if rigid_db[i] < float(np.max(near)) or rigid_db[i] < 0.0:
            continue
        power = 10.0 ** ((ratio_db - ratio_db[i]) / 10.0)
        lo, hi = i, i
        while lo > 0 and power[lo - 1] > 0.5:
            lo -= 1
        while hi < power.size - 1 and power[hi + 1] > 0.5:
            hi += 1
        resolved = lo < i and hi > i
        width = float(freq[min(hi + 1, freq.size - 1)] - freq[max(lo - 1, 0)])
        found.append(
            Mode(
                kind="resonance",
                frequency_hz=f,
                zeta=0.5 * width / f,
                damping_resolved=resolved,
                prominence_db=float(prominence),
                gain_db=float(rigid_db[i]),
                coherence=float(frf.coherence[index[i]]),
            )
        )
        taken.append(f)
    return found


def identify(
    torque_nm: ArrayLike,
    speed_rad_s: ArrayLike,
    sample_period_s: float,
    *,
    injected_nm: ArrayLike | None = None,
    feedback: str = "motor",
    speed_loop: SpeedLoop | None = None,
    band_hz: tuple[float, float] | None = None,
    lag_pole_rad_s: float | None = None,
    resonance_ratio: float | None = None,
    resolution_hz: float | None = None,
    coherence_min: float = 0.6,
) -> Identification:
    """Resonance, damping and two-mass model of an axis from one capture.

    Parameters
    ----------
    torque_nm : array_like, shape (n,)
        Total torque demand u per capture sample, N m.
    speed_rad_s : array_like, shape (n,)
        Measured speed y (motor or load side, see ``feedback``), rad/s.
    sample_period_s : float
        Capture (SYNC) period, s.
    injected_nm : array_like, shape (n,), optional
        Injected torque offset d, N m (closed-loop experiments; equal to the
        torque in open loop).
    feedback : {"motor", "load"}
        Where the speed is measured (and fed back).
    speed_loop : SpeedLoop, optional
        The drive's PI speed controller during a closed-loop experiment.
    band_hz : tuple of float, optional
        Band searched, Hz (default: two Welch bins to 0.45 times the sample rate).
    lag_pole_rad_s : float, optional
        Known current-loop double pole, rad/s.
    resonance_ratio : float, optional
        Rr to assume with a load-side sensor (default sqrt 2, with a warning).
    resolution_hz : float, optional
        Welch resolution of ``plant_frf``, Hz.
    coherence_min : float
        Bins below this coherence cannot make a peak.

    Returns
    -------
    Identification

    Raises
    ------
    InvalidSignalError
        NaN/inf, constant or saturated signals, mismatched lengths.
    InsufficientDataError
        A record too short for the band or resolution.
    NoResonanceError
        No resonance in the band: no Welch peak with enough coherence, and no mode
        that a model search over the whole band can pin down.
    NyquistLimitError
        The resonance lies too close to the Nyquist frequency to be trusted.
    """
    dt = check_period(sample_period_s)
    # Read-only views: an hour-long record is not held twice.
    u = as_signal(torque_nm, "torque demand", copy=False)
    y = as_signal(speed_rad_s, "speed", copy=False)
    same_length(torque=u, speed=y)
    check_not_saturated(u, "torque demand")
    d = None if injected_nm is None else as_signal(injected_nm, "injected torque", copy=False)
    closed = d is not None and not np.allclose(d, u, atol=1e-9 * float(np.max(np.abs(u))))
    notes: list[str] = []
    speed_frf = None
    if closed:
        assert d is not None
        both = closed_loop_frf(d, u, y, dt, resolution_hz=resolution_hz)
        plant_frf, open_loop, speed_frf = both.plant, both.open_loop, both.speed_per_injected
        if speed_loop is None:
            notes.append(
                "closed-loop data without the speed-loop gains: pass speed_loop for an "
                "unbiased damping"
            )
    else:
        plant_frf, open_loop = estimate_frf(u, y, dt, resolution_hz=resolution_hz), None
    # The record's resolution sets the lowest frequency it can show a mode at (two
    # bins), not a fixed floor: a long record reaches a slow belt's mode.
    band = band_hz or (2.0 * plant_frf.resolution_hz, 0.45 / dt)
    if _line_spectrum(d if closed and d is not None else u):
        notes.append(
            "periodic excitation: the quantised speed repeats with it, so the damping interval "
            "may be too narrow; prefer a PRBS longer than the record or a chirp"
        )
    try:
        modes = find_resonances(plant_frf, band_hz=band, coherence_min=coherence_min)
    except NoResonanceError:
        modes = []
    try:
        notches = (
            find_antiresonances(plant_frf, band_hz=band, coherence_min=coherence_min)
            if feedback == "motor"
            else []
        )
    except NoResonanceError:
        notches = []  # too few coherent bins: said once, below, by the rigid-body fit
    trusted = [m for m in modes if m.frequency_hz <= NYQUIST_FRACTION / dt]
    peak = trusted[0] if trusted else None
    if peak is None and modes:
        raise NyquistLimitError(
            f"the resonance near {modes[0].frequency_hz:.4g} Hz is above "
            f"{NYQUIST_FRACTION / dt:.4g} Hz ({NYQUIST_FRACTION:g} of the sample rate); "
            "capture at a shorter SYNC period"
        )
    notch = None
    if peak is not None:
        below = [n for n in notches if n.frequency_hz < peak.frequency_hz]
        notch = max(below, key=lambda n: n.prominence_db) if below else None
    no_resonance = _no_resonance(
        plant_frf,
        band,
        coherence_min,
        f"no peak with coherence >= {coherence_min}, and no mode that the model search can "
        "pin down",
    )
    # Without a peak (a mode narrower than the Welch bins, or a weak one) the model
    # search covers the whole band; the mode must then prove itself.
    blind = peak is None
    blind_search = (
        max(2.0 * band[0], 4.0 * plant_frf.resolution_hz),
        min(band[1], NYQUIST_FRACTION / dt),
    )
    if peak is not None:
        # A running loop can shift the measured peak by tens of percent.
        low, high = 0.7 * peak.frequency_hz, 1.3 * peak.frequency_hz
        search = (max(low, band[0], 2.0 * plant_frf.resolution_hz), min(high, band[1]))
    else:
        search = blind_search
    # Below the first notch or peak the axis moves as one rigid body.
    first = min((m.frequency_hz for m in (peak, notch) if m is not None), default=band[1])
    if blind and notches:
        first = min(first, *(n.frequency_hz for n in notches))
    # ... and well below the current-loop lag (5% of the sample rate).
    top = min(0.7 * first, 0.05 / dt)
    rigid_band = (band[0], max(top, band[0] + 3.0 * plant_frf.resolution_hz))
    try:
        j_total = rigid_body_inertia(plant_frf, band_hz=rigid_band, coherence_min=coherence_min)
    except NoResonanceError:
        try:
            j_total = rigid_body_inertia(plant_frf, band_hz=band, coherence_min=coherence_min)
        except NoResonanceError:
            raise no_resonance from None
    # A stiff loop's sampled torque misses the PI's action between samples (S_dy / S_du
    # then reads the plant up to a few times low): J from d->y through the known loop,
    # below half the first feature, where the mode does not yet bend the response (when
    # that band holds a few bins).
    j_plant = j_total  # the plant estimate's, kept for a last blind search
    top_cl = min(0.5 * first, 0.05 / dt)
    if (
        speed_frf is not None
        and speed_loop is not None
        and first < band[1]
        and top_cl >= band[0] + 3.0 * plant_frf.resolution_hz
    ):
        # On failure the plant estimate's J stands.
        with contextlib.suppress(NoResonanceError, ValueError, np.linalg.LinAlgError):
            j_total = closed_loop_inertia(
                speed_frf,
                speed_loop,
                band_hz=(band[0], top_cl),
                initial_j=j_total,
                lag_pole_rad_s=lag_pole_rad_s,
                coherence_min=coherence_min,
            )

    def fit(
        search_hz: tuple[float, float],
        antiresonance_hz: float | None,
        j_factor: float = 1.0,
        ratio_start: float | None = None,
    ) -> TwoMassFit:
        guess = ModalGuess(
            j_total=j_factor * j_total,
            resonance_hz=math.sqrt(search_hz[0] * search_hz[1]),
            zeta_p=0.01,
            resonance_ratio=ratio_start or resonance_ratio or math.sqrt(2.0),
            search_hz=search_hz,
            antiresonance_hz=antiresonance_hz,
        )
        return fit_two_mass_records(
            u,
            y,
            dt,
            initial=guess,
            feedback=feedback,
            injected_nm=d,
            speed_loop=speed_loop if closed else None,
            band_hz=(band[0], 0.45 / dt),
            lag_pole_rad_s=lag_pole_rad_s,
            resonance_ratio=resonance_ratio or math.sqrt(2.0),
        )

    attempts: list[tuple[bool, tuple[float, float], float | None]] = []
    if not blind:
        attempts.append((False, search, None if notch is None else notch.frequency_hz))
    elif notches and feedback == "motor":
        # No peak (a stiff loop suppresses the torque at the mode), but the deepest notch
        # is the antiresonance, which no loop moves (the plant's zeros are the closed
        # loop's): search above it with Rr tied to the ratio, as with a peak.
        f_z = max(notches, key=lambda n: n.prominence_db).frequency_hz
        tied = (max(1.02 * f_z, blind_search[0]), min(4.0 * f_z, blind_search[1]))
        if tied[0] < tied[1]:
            attempts.append((True, tied, f_z))
    # The Welch peak or the notch may mislead the search (a spurious or loop-shifted
    # peak): then blind, over the whole band.
    attempts.append((True, blind_search, None))
    model = None
    fitted = False
    unpinned = False  # some fit saw a compliant mode it could not pin down
    for is_blind, search_hz, anti_hz in attempts:
        try:
            candidate = fit(search_hz, anti_hz)
        except FitFailedError:
            fitted = False
            continue
        fitted = True
        if _convincing(candidate):
            model, blind = candidate, is_blind
            break
        unpinned = unpinned or _seen_unpinned(candidate, band, NYQUIST_FRACTION / dt)
    if model is None and not unpinned and j_total != j_plant:
        # The closed-loop J came from below a notch far above the mode (a spurious one
        # near the band's top): the band held the mode, J read wrong there, and the grid
        # landed at a wrong mode (measured: J 0.64x, a 9 Hz mode searched out at 433 Hz).
        # Once more, blind, with the plant estimate's J.
        j_total = j_plant
        with contextlib.suppress(FitFailedError):
            candidate = fit(blind_search, None)
            fitted = True
            if _convincing(candidate):
                model, blind = candidate, True
            else:
                unpinned = _seen_unpinned(candidate, band, NYQUIST_FRACTION / dt)
    if model is None and feedback == "motor":
        # A light load's weak mode low in the band: the rigid-body J, read mostly above
        # it, is nearer Jm than Jm + Jl (measured 0.58-0.86 x at Jl/Jm 0.2-0.8, bench
        # plants 72, 190, 199), and from there the scan (Rr 1.15 and up) lands at a
        # spurious mode near the band's top. Once more, blind, from the J such a load
        # gives and its Rr (about 1.1).
        for j_factor in LIGHT_LOAD_J_FACTORS:
            with contextlib.suppress(FitFailedError):
                candidate = fit(blind_search, None, j_factor, LIGHT_LOAD_RATIO)
                fitted = True
                if _convincing(candidate):
                    model, blind = candidate, True
                    break
                unpinned = unpinned or _seen_unpinned(candidate, band, NYQUIST_FRACTION / dt)
    if model is None:
        if not fitted:
            # One message for every way the data fail to show a mode.
            raise _no_resonance(
                plant_frf, band, coherence_min, "no two-mass model with damping below 0.7 fits them"
            )
        if unpinned and type(no_resonance) is NoResonanceError:
            # The same words; the kind tells a live run that lower gains may show the mode.
            raise UnresolvedModeError(str(no_resonance))
        raise no_resonance
    if blind:
        notes.append(
            "no resonance peak in the Welch FRF (mode narrower than its bins, or weak); "
            "found by the model fit alone"
        )
    if model.resonance_hz > NYQUIST_FRACTION / dt:
        raise NyquistLimitError(
            f"the fitted resonance {model.resonance_hz:.4g} Hz is above "
            f"{NYQUIST_FRACTION / dt:.4g} Hz; capture at a shorter SYNC period"
        )
    coherence = float(np.interp(model.resonance_hz, plant_frf.freq_hz, plant_frf.coherence))
    if coherence < coherence_min:
        notes.append(
            f"coherence at the resonance is {coherence:.2f} (< {coherence_min}); "
            "excite more strongly or longer"
        )
    if model.rms_residual > 0.3:
        notes.append(
            f"the two-mass model leaves {100 * model.rms_residual:.0f}% of the speed "
            "unexplained: more than one mode, or lags not modelled"
        )
    modes = [*modes, *_unmodelled_modes(plant_frf, model, band, coherence_min, modes, j_total)]
    # Honest intervals: the fit's, widened by the disagreement between record segments.
    model, interval = honest_fit(model, u, y, dt, injected_nm=d if closed else None)
    return Identification(
        model=model,
        modes=tuple(modes),
        antiresonances=tuple(notches),
        plant_frf=plant_frf,
        open_loop_frf=open_loop,
        coherence_at_resonance=coherence,
        closed_loop=closed,
        warnings=(*notes, *model.warnings),
        interval=interval,
    )
