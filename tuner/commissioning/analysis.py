"""From captures to numbers: the identification of a capture and the measured open loop.

The glue between :mod:`drivers.capture` (what the drive sent) and
:mod:`identification` / :mod:`tuner.design.margins` (what it means); an identification is
an :class:`tuner.commissioning.results.IdentifyResult`, intermediate margins are plain dicts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from drivers.capture import Capture
from identification.csvdata import read_capture_csv
from identification.errors import GroundedAxisError, IdentificationError, NoResonanceError
from identification.frf import Frf, closed_loop_frf
from identification.identify import identify
from identification.resonance import Mode as PeakMode
from identification.resonance import fit_ringdown
from identification.twomass import SpeedLoop, TwoMassParams
from identification.uncertainty import HonestInterval
from tuner.commissioning.results import (
    Antiresonance,
    IdentifyResult,
    Margins,
    Mode,
    Model,
    Ringdown,
)
from tuner.design.compensators import FirCompensator, NotchCompensator
from tuner.design.loop import Compensator, LoopStructure, SpeedGains, open_loop
from tuner.design.margins import margins_from_frf
from tuner.design.metrics import deembed_open_loop

#: Bins of a measured open loop below this coherence are not used for margins.
OPEN_LOOP_COHERENCE_MIN = 0.8
#: The gain-margin agreement widens with the measurement's scatter up to this many times
#: the allowed model error (:func:`mismatch_tolerance_db`).
MAX_TOLERANCE_FACTOR = 3.0


def frf_dict(
    freq_hz: ArrayLike, response: ArrayLike, coherence: ArrayLike | None = None
) -> dict[str, list[float]]:
    """An FRF as the archive and the report store it: {freq_hz, re, im[, coherence]}."""
    h = np.asarray(response, dtype=complex)
    out = {
        "freq_hz": np.asarray(freq_hz, dtype=float).tolist(),
        "re": h.real.tolist(),
        "im": h.imag.tolist(),
    }
    if coherence is not None:
        out["coherence"] = np.asarray(coherence, dtype=float).tolist()
    return out


def frf_from_dict(data: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Inverse of :func:`frf_dict`: (freq_hz, complex response, coherence or None)."""
    freq = np.asarray(data["freq_hz"], dtype=float)
    h = np.asarray(data["re"], dtype=float) + 1j * np.asarray(data["im"], dtype=float)
    coh = data.get("coherence")
    return freq, h, (np.asarray(coh, dtype=float) if coh is not None else None)


def _valid(capture: Capture, skip: int) -> slice:
    return slice(skip, capture.t_s.size)


@dataclass(frozen=True)
class MeasuredOpenLoop:
    """The open loop measured by an injected torque offset.

    Attributes
    ----------
    margins : Margins
        Its gain (dB) and phase (deg) margins with their frequencies (Hz).
    frf : dict
        The hold-corrected open loop with coherence (:func:`frf_dict`).
    plant_frf : dict
        The plant estimated from the same record.
    gain_margin_std_db : float
        Standard deviation of the measured gain margin from the record's own
        statistics (coherence and number of averages at the phase crossover), dB;
        NaN when no crossing was measured.
    phase_margin_std_deg : float
        The same for the phase margin at the gain crossover, deg.
    """

    margins: Margins
    frf: dict[str, list[float]]
    plant_frf: dict[str, list[float]]
    gain_margin_std_db: float = math.nan
    phase_margin_std_deg: float = math.nan


def measurable_hz(sample_period_s: float) -> float:
    """Highest frequency of an open loop measured every ``sample_period_s``, Hz.

    0.8 of the Nyquist frequency: above it the first-alias correction of the hold
    (:func:`tuner.design.metrics.deembed_open_loop`) is no longer trustworthy.
    """
    return 0.8 * 0.5 / sample_period_s


def measured_open_loop(capture: Capture, skip: int = 0) -> MeasuredOpenLoop:
    """Margins of the open loop measured by a torque offset injected into the speed loop.

    The loop gain seen at the SYNC period is corrected for the host's hold of
    the injected torque (:func:`tuner.design.metrics.deembed_open_loop`), so that it
    compares with the model loop at the drive's control period.
    """
    part = _valid(capture, skip)
    d = capture.torque_offset_nm[part]
    u = capture.torque_demand_nm[part]
    y = capture.speed_rad_s[part]
    ok = np.isfinite(d) & np.isfinite(u) & np.isfinite(y)
    # Lost cycles are rare (<1 %); hold the previous value so the record stays uniform.
    d, u, y = (_fill(x, ok) for x in (d, u, y))
    est = closed_loop_frf(d, u, y, capture.sample_period_s)
    ol = est.open_loop
    loop = deembed_open_loop(ol.freq_hz, ol.response, capture.sample_period_s)
    usable = ol.freq_hz <= measurable_hz(capture.sample_period_s)
    coherence = np.where(usable, ol.coherence, 0.0)
    m = margins_from_frf(ol.freq_hz, loop, coherence, OPEN_LOOP_COHERENCE_MIN)
    return MeasuredOpenLoop(
        margins=Margins.of(m),
        frf=frf_dict(ol.freq_hz, loop, ol.coherence),
        plant_frf=frf_dict(est.plant.freq_hz, est.plant.response, est.plant.coherence),
        gain_margin_std_db=gain_margin_std_db(ol, m.gm_freq_hz),
        phase_margin_std_deg=phase_margin_std_deg(ol, m.pm_freq_hz),
    )


def _relative_std_at(open_loop: Frf, crossing_hz: float) -> float:
    """The open loop's relative standard deviation at ``crossing_hz`` (at most 1).

    The larger of the two bins around the crossing; NaN without a crossing.
    """
    if not math.isfinite(crossing_hz) or open_loop.freq_hz.size < 2:
        return math.nan
    i = int(np.clip(np.searchsorted(open_loop.freq_hz, crossing_hz), 1, open_loop.freq_hz.size - 1))
    rel = float(np.max(open_loop.relative_std[i - 1 : i + 1]))
    return min(rel, 1.0) if math.isfinite(rel) else math.nan


def gain_margin_std_db(open_loop: Frf, crossing_hz: float) -> float:
    """Standard deviation of a gain margin read from ``open_loop`` at ``crossing_hz``, dB.

    The H1 estimate's relative standard deviation (coherence and number of
    averages) of the two bins around the crossing, the larger one, to first order
    in dB (capped at a relative 1). A large margin is a small loop gain measured as
    the difference S_dd/S_du - 1 of two nearly equal numbers, so its relative
    scatter is that of S_du times |1 + L| / |L|.
    """
    return 20.0 / math.log(10.0) * _relative_std_at(open_loop, crossing_hz)


def phase_margin_std_deg(open_loop: Frf, crossing_hz: float) -> float:
    """Standard deviation of a phase margin read from ``open_loop`` at ``crossing_hz``, deg.

    At the gain crossing the loop's relative scatter is, to first order, its
    phase's scatter in radians (capped at 1 rad).
    """
    return math.degrees(_relative_std_at(open_loop, crossing_hz))


def mismatch_tolerance_db(allowed_db: float, measured_std_db: float) -> float:
    """The gain-margin disagreement a verdict accepts, dB.

    ``allowed_db`` (``--max-model-mismatch``) is the model error the tool accepts;
    the measurement's own 95 % scatter (1.96 ``measured_std_db``) adds to it in
    quadrature, so that a margin measured no better than +-3 dB is not called a
    model error at 2.1 dB; the sum is capped at :data:`MAX_TOLERANCE_FACTOR` times
    ``allowed_db``.
    """
    if not math.isfinite(measured_std_db):
        return allowed_db
    # At most three times the allowed error: a margin measured no better than that
    # cannot vouch for the model (the check fails, saying by how much they differ).
    return min(math.hypot(allowed_db, 1.96 * measured_std_db), MAX_TOLERANCE_FACTOR * allowed_db)


def _fill(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    if ok.all():
        return np.asarray(x, dtype=float)
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    out = np.asarray(x, dtype=float)[idx]
    return np.nan_to_num(out)


def model_as_measured(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    comp: Compensator,
    freq_hz: ArrayLike,
    sample_period_s: float,
) -> np.ndarray:
    """The open loop the host measures of the model: L_m = S_dd/S_du - 1 at the SYNC period.

    The drive runs the loop r = sample_period / control_period times faster; the
    host holds the injected torque for r control periods and reads every r-th
    torque demand, so the measured sensitivity is the average of the r aliases
    S(f_m) H(f_m) / r, with H the r-sample hold (exact, no approximation).
    """
    f = np.asarray(freq_hz, dtype=float)
    r = max(1, round(sample_period_s / loop.control_period_s))
    ol = open_loop(model, loop, gains, comp)
    taps = np.arange(r)
    sens = np.zeros(f.size, dtype=complex)
    for m in range(r):
        fm = f + m / sample_period_s
        hold = np.exp(-2j * math.pi * np.outer(fm, taps) * loop.control_period_s).sum(axis=1)
        sens += hold / (1.0 + ol(fm)) / r
    return np.asarray(1.0 / sens - 1.0, dtype=np.complex128)


def model_agreement(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    comp: Compensator,
    measured: MeasuredOpenLoop,
    sample_period_s: float,
) -> Margins:
    """Margins of the model seen the way the host sees the drive, for a like-for-like check.

    The model's as-measured loop (:func:`model_as_measured`) goes through the same
    hold correction and coherence mask as the measurement, so a difference in the
    margins is a difference between model and drive, not a sampling artefact.
    """
    freq, _, coherence = frf_from_dict(measured.frf)
    predicted = deembed_open_loop(
        freq, model_as_measured(model, loop, gains, comp, freq, sample_period_s), sample_period_s
    )
    usable = freq <= measurable_hz(sample_period_s)
    mask = np.where(usable, coherence if coherence is not None else 1.0, 0.0)
    return Margins.of(margins_from_frf(freq, predicted, mask, OPEN_LOOP_COHERENCE_MIN))


def speed_quantum(speed_rad_s: ArrayLike) -> float | None:
    """The speed sensor's resolution as seen in the data, rad/s (None if not on a lattice).

    A drive reports speed in steps of its sensor's resolution; the host learns it
    from the values, not from the drive's configuration.
    """
    y = np.asarray(speed_rad_s, dtype=float)
    levels = np.unique(np.round(y[np.isfinite(y)], 9))
    if levels.size < 3:
        return None
    steps = np.diff(levels)
    q = float(np.min(steps))
    if q <= 0.0 or np.any(np.abs(steps / q - np.round(steps / q)) > 0.02):
        return None
    return q


def band_rms(signal: ArrayLike, sample_period_s: float, band_hz: tuple[float, float]) -> float:
    """RMS of the part of ``signal`` inside ``band_hz`` (mean removed), signal unit."""
    x = np.asarray(signal, dtype=float)
    x = x[np.isfinite(x)]
    spectrum = np.fft.rfft(x - x.mean())
    freq = np.fft.rfftfreq(x.size, sample_period_s)
    keep = (freq >= band_hz[0]) & (freq <= band_hz[1])
    return float(math.sqrt(2.0 * np.sum(np.abs(spectrum[keep]) ** 2)) / x.size)


def margins_agree(model_db: float, measured_db: float, tolerance_db: float) -> bool:
    """True when two gain margins agree within ``tolerance_db`` (both infinite agree)."""
    if math.isinf(model_db) and math.isinf(measured_db):
        return True
    return (
        math.isfinite(model_db)
        and math.isfinite(measured_db)
        and abs(model_db - measured_db) <= tolerance_db
    )


def model_open_loop_frf(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    comp: Compensator,
    freq_hz: ArrayLike,
) -> dict[str, list[float]]:
    """The model's open loop at ``freq_hz`` as an FRF dict."""
    f = np.asarray(freq_hz, dtype=float)
    return frf_dict(f, open_loop(model, loop, gains, comp)(f))


def compensator_frf(
    comp: Compensator, model: TwoMassParams, loop: LoopStructure
) -> dict[str, list[float]]:
    """The compensator's response from 1 Hz to Nyquist (or 5 f_osc), for the report."""
    top = min(0.5 / loop.control_period_s, 5.0 * model.resonance_hz)
    f = np.logspace(0.0, math.log10(top), 400)
    return frf_dict(f, comp.frequency_response(f, loop.control_period_s))


def frf_of(frf: Frf) -> dict[str, list[float]]:
    """An identification :class:`~identification.frf.Frf` as an FRF dict."""
    return frf_dict(frf.freq_hz, frf.response, frf.coherence)


def capture_from_csv(
    path: str | Path,
    *,
    time_column: str | None = "time_s",
    sample_rate_hz: float | None = None,
    torque_column: str = "torque_nm",
    speed_column: str = "speed_rad_s",
    injected_column: str | None = None,
    delimiter: str = ",",
    position_column: str | None = None,
) -> Capture:
    """A recorded CSV file as a :class:`~drivers.capture.Capture` (torque mode without an
    injected-torque column, velocity mode with one).

    With ``position_column`` (rad) the speed is its backward difference, rad/s, as a
    drive computes it from an encoder (the first row, which has no predecessor, is
    dropped).
    """
    data = read_capture_csv(
        path,
        torque_column=torque_column,
        speed_column=position_column or speed_column,
        time_column=None if sample_rate_hz else time_column,
        sample_rate_hz=sample_rate_hz,
        injected_column=injected_column,
        delimiter=delimiter,
    )
    first = 0
    speed = data.speed_rad_s
    if position_column is not None:
        speed = np.concatenate([[0.0], np.diff(data.speed_rad_s) / data.sample_period_s])
        first = 1
    n = data.speed_rad_s.size - first
    zeros = np.zeros(n)
    injected = data.injected_nm[first:] if data.injected_nm is not None else None
    torque = data.torque_nm[first:]
    load = data.load_speed_rad_s[first:] if data.load_speed_rad_s is not None else None
    return Capture(
        sample_period_s=data.sample_period_s,
        mode="torque" if injected is None else "velocity",
        t_s=data.time_s[first:] - data.time_s[first],
        torque_offset_nm=injected if injected is not None else zeros,
        target_velocity_rad_s=zeros,
        target_torque_nm=torque if injected is None else zeros,
        torque_demand_nm=torque,
        speed_rad_s=speed[first:],
        statusword=np.zeros(n, dtype=np.uint16),
        lost=np.zeros(n, dtype=bool),
        load_speed_rad_s=load,
    )


#: The capture columns an identification reads (``identify --from-run`` loads only these):
#: the injected offset (closed loop) or target torque (torque mode), torque demand, speed.
IDENTIFY_COLUMNS = ("torque_offset_nm", "target_torque_nm", "torque_demand_nm", "speed_rad_s")


@dataclass(frozen=True)
class RecordSignals:
    """The excitation, torque and speed an identification analyses, joined over records.

    Attributes
    ----------
    injected_nm : ndarray, shape (n,)
        Injected torque offset d (closed loop) or target torque (torque mode), N m.
    torque_nm : ndarray, shape (n,)
        Torque demand u, N m.
    speed_rad_s : ndarray, shape (n,)
        Measured speed y, rad/s.
    sample_period_s : float
        Sample period, s.
    """

    injected_nm: np.ndarray
    torque_nm: np.ndarray
    speed_rad_s: np.ndarray
    sample_period_s: float


def record_signals(
    columns: Mapping[str, np.ndarray],
    mode: str,
    sample_period_s: float,
    *,
    skip: int = 0,
    segments: list[int] | None = None,
    centred: bool = False,
    in_place: bool = False,
) -> RecordSignals:
    """The analysed signals of capture columns, written once into the joined arrays.

    Parameters
    ----------
    columns : mapping of str to ndarray, each shape (n,)
        At least the :data:`IDENTIFY_COLUMNS` the mode needs.
    mode : {"velocity", "torque"}
        Torque mode takes the target torque as the excitation.
    sample_period_s : float
        Sample period, s.
    skip : int
        Settling samples dropped at the start of each segment.
    segments : list of int, optional
        Lengths of the segments the capture was run in (their sum is n); default one.
    centred : bool
        Take each segment's torque demand and speed less their means after ``skip``:
        segments held at opposite speeds are joined for the analysis, and each join
        would otherwise be a jump of twice the speed, broadband power nobody injected.
    in_place : bool
        Write the signals over the columns' own float64 arrays (the caller gives them
        up): an hour is then not held twice.

    Returns
    -------
    RecordSignals
        Lost samples (non-finite in any signal) hold the previous value (0 at a start).
    """
    first = "target_torque_nm" if mode == "torque" else "torque_offset_nm"
    names = (first, "torque_demand_nm", "speed_rad_s")
    n = len(columns["speed_rad_s"])
    lengths = segments if segments and sum(segments) == n else [n]
    bounds = []
    start = 0
    for length in lengths:
        bounds.append((start + min(skip, length), start + length))
        start += length
    total = sum(b - a for a, b in bounds)
    arrays = [columns[k] for k in names]
    own = in_place and all(
        isinstance(x, np.ndarray) and x.dtype == np.float64 and x.flags.writeable for x in arrays
    )
    # In place, each segment moves to the front (never past its own start): numpy handles
    # the overlap of a ufunc's input and output.
    out = [x[:total] for x in arrays] if own else [np.empty(total) for _ in names]
    at = 0
    for a, b in bounds:
        parts = [np.asarray(x[a:b], dtype=float) for x in arrays]
        ok = np.isfinite(parts[0]) & np.isfinite(parts[1]) & np.isfinite(parts[2])
        lost = not ok.all()
        for i, (target, part) in enumerate(zip(out, parts, strict=True)):
            # The means are those of the whole segment after ``skip`` (as the live path).
            seg = target[at : at + b - a]
            if centred and i > 0:
                np.subtract(part, finite_mean(part), out=seg)
            elif not (own and at == a):  # in place at its own start it is there already
                seg[...] = part
            if lost:
                seg[...] = _fill(seg, ok)
        at += b - a
    return RecordSignals(out[0], out[1], out[2], float(sample_period_s))


def finite_mean(values: np.ndarray) -> float:
    """Mean of the finite samples of ``values`` (0 without any)."""
    ok = np.isfinite(values)
    if ok.all():
        return float(np.mean(values))
    return float(np.mean(values[ok])) if ok.any() else 0.0


def _records(records: list[Capture], skip: int) -> RecordSignals:
    periods = {round(r.sample_period_s, 12) for r in records}
    if len(periods) != 1:
        raise IdentificationError(f"records have different sample periods: {sorted(periods)} s")
    parts = [
        record_signals(rec.to_dict(), rec.mode, rec.sample_period_s, skip=skip) for rec in records
    ]
    if len(parts) == 1:
        return parts[0]
    d, u, y = (
        np.concatenate([getattr(p, k) for p in parts])
        for k in ("injected_nm", "torque_nm", "speed_rad_s")
    )
    return RecordSignals(d, u, y, records[0].sample_period_s)


def compensator_coefficients(
    comp: Compensator | None,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A compensator as (numerator, denominator) in z^-1 at the control period."""
    if isinstance(comp, FirCompensator):
        return tuple(float(x) for x in comp.taps()), (1.0,)
    if isinstance(comp, NotchCompensator):
        k1, k2, k3, k4, k5 = comp.coefficients
        return (k3, -k4, k5), (1.0, -k1, k2)
    return (1.0,), (1.0,)


def loop_meta(
    *,
    excitation: str,
    amplitude_nm: float,
    open_loop: bool,
    settle_samples: int,
    feedback: str,
    gains: SpeedGains | None,
    loop: LoopStructure,
    compensator: Compensator | None,
) -> dict[str, Any]:
    """What an identification capture's metadata records of the loop it ran in,
    so that ``identify --from-run`` models the same loop."""
    num, den = compensator_coefficients(compensator)
    return {
        "excitation": excitation,
        "amplitude_nm": amplitude_nm,
        "open_loop": open_loop,
        "settle_samples": settle_samples,
        "feedback": feedback,
        "gains": None if gains is None else {"kp": gains.kp, "ki": gains.ki},
        "loop": {
            "control_period_s": loop.control_period_s,
            "current_loop_pole_rad_s": loop.current_loop_pole_rad_s,
            "computation_delay_samples": loop.computation_delay_samples,
            "fir_realisation": loop.fir_realisation,
        },
        "compensator": {
            "kind": compensator.kind if compensator is not None else "none",
            "num": list(num),
            "den": list(den),
        },
    }


def loop_from_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Keyword arguments of :func:`identify_records` from :func:`loop_meta`'s record."""
    out: dict[str, Any] = {
        "feedback": str(meta.get("feedback", "motor")),
        "open_loop": bool(meta.get("open_loop", False)),
        "skip": int(meta.get("settle_samples", 0)),
    }
    if meta.get("loop"):
        out["loop"] = LoopStructure(**{**meta["loop"], "feedback": out["feedback"]})
    if meta.get("gains"):
        out["gains"] = SpeedGains(kp=meta["gains"]["kp"], ki=meta["gains"]["ki"])
    comp = meta.get("compensator") or {}
    if comp.get("num"):
        out["coefficients"] = (tuple(comp["num"]), tuple(comp["den"]))
    return out


def identify_records(
    records: list[Capture] | RecordSignals,
    *,
    skip: int = 0,
    feedback: str = "motor",
    band_hz: tuple[float, float] | None = None,
    open_loop: bool = False,
    excitation: str | None = None,
    gains: SpeedGains | None = None,
    loop: LoopStructure | None = None,
    compensator: Compensator | None = None,
    coefficients: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
    known_lag: bool = True,
    live: bool = True,
) -> IdentifyResult:
    """Resonance, modes and two-mass model of one or more excitation records.

    Parameters
    ----------
    records : list of Capture, or RecordSignals
        Excitation experiments (the first ``skip`` samples of each are settling), or
        their signals already extracted (:func:`record_signals`; ``skip`` is then unused).
    feedback : {"motor", "load"}
        Which speed the records hold.
    band_hz : (float, float), optional
        Band searched for resonances, Hz.
    open_loop : bool
        Torque-mode records (the torque demand is the excitation).
    excitation : str, optional
        Kind of excitation; a ``"step"`` also gets a ring-down fit.
    gains, loop, compensator : optional
        The speed loop during the experiment and the series compensator active
        in it (closed loop: the fit models them).
    coefficients : (num, den), optional
        The compensator as z^-1 coefficients instead of ``compensator`` (recorded runs).
    known_lag : bool
        Whether ``loop.current_loop_pole_rad_s`` is the drive's (from its profile) or
        a default (a CSV's loop from the command line): only a known lag is modelled.
    live : bool
        The records come from this run's experiment (advice names the experiment's
        options) rather than from files (advice names the analysis options).

    Raises
    ------
    NoResonanceError
        No resonance in the band: one line naming what the data lack and the one
        option to change.
    InputError
        The identified resonance lies outside ``band_hz``.
    """
    signals = records if isinstance(records, RecordSignals) else _records(records, skip)
    d, u, y = signals.injected_nm, signals.torque_nm, signals.speed_rad_s
    period = signals.sample_period_s
    speed_loop = None
    if loop is not None and gains is not None and not open_loop:
        num, den = coefficients or compensator_coefficients(compensator)
        speed_loop = SpeedLoop(
            gains.kp, gains.ki, loop.control_period_s, compensator_num=num, compensator_den=den
        )
    # Welch takes quarter-record segments by default: a long record would give hundreds
    # of thousands of bins. The Welch FRF only seeds the fit (which uses the record's own
    # DFT) and draws the plots; 1 Hz, as for a 4 s record, resolves every mode's start and
    # keeps each bin excited by a periodic excitation (measured: 0.1-0.25 Hz bins of a
    # tiled PRBS hour seeded the fit at the wrong mode).
    resolution_hz = 1.0 if d.size * period > 8.0 else None
    try:
        found = identify(
            u,
            y,
            period,
            injected_nm=None if open_loop else d,
            feedback=feedback,
            resolution_hz=resolution_hz,
            speed_loop=speed_loop,
            band_hz=band_hz,
            lag_pole_rad_s=loop.current_loop_pole_rad_s if loop is not None and known_lag else None,
        )
    except GroundedAxisError:
        raise  # no option of ours makes the model describe it: said as it is
    except NoResonanceError as exc:
        advice = "excite more strongly (--amplitude)" if live else "search another band (--band)"
        # Its kind kept: a live run retries a mode it saw but could not pin down.
        raise type(exc)(f"{exc}; a rigid axis there needs no compensator, else {advice}") from None
    fit = found.model
    designed, design_mode, others = _designed_mode(found.modes, fit.resonance_hz, fit.zeta_p)
    if band_hz is not None and not band_hz[0] <= fit.resonance_hz <= band_hz[1]:
        # A fit may leave the searched band (its bounds are wider): the band is a promise.
        raise NoResonanceError(
            f"no resonance between {band_hz[0]:g} and {band_hz[1]:g} Hz: the nearest mode "
            f"the data support is at {fit.resonance_hz:.4g} Hz; widen --band to include it"
        )
    p = fit.params
    frf = found.plant_frf
    warnings = list(found.warnings)
    for other in others:
        # A one-mode model must not hide a second mode: say it, with its figures.
        warnings.append(
            f"a second resonance at {other.frequency_hz:.4g} Hz ({other.gain_db:.0f} dB over "
            f"the rigid body, damping about {other.zeta:.2g}) is not in the two-mass model"
        )
    ringdown = None
    if excitation == "step":
        try:
            ring = fit_ringdown(y, period, band_hz=band_hz)
            ringdown = Ringdown(
                hz=ring.frequency_hz,
                hz_ci=ring.frequency_ci_hz,
                damping=ring.zeta,
                damping_ci=ring.zeta_ci,
            )
        except IdentificationError as exc:
            warnings.append(f"ring-down fit failed: {exc}")
    return IdentifyResult(
        resonance_hz=fit.resonance_hz,
        resonance_ci_hz=fit.resonance_ci_hz,
        antiresonance_hz=fit.antiresonance_hz,
        antiresonance_ci_hz=fit.antiresonance_ci_hz,
        damping=fit.zeta_p,
        damping_ci=fit.zeta_p_ci,
        t_osc_s=fit.t_osc_s,
        t_osc_ci_s=fit.t_osc_ci_s,
        resonance_ratio=fit.resonance_ratio,
        coherence=found.coherence_at_resonance,
        modes=tuple(
            Mode(
                hz=m.frequency_hz,
                damping=m.zeta,
                prominence_db=m.prominence_db,
                damping_resolved=m.damping_resolved,
                gain_db=m.gain_db,
                designed_for=m is designed,
            )
            for m in found.modes
        ),
        design_mode=design_mode,
        interval_includes=_interval_includes(found.interval),
        interval_basis=found.interval.basis if found.interval else "fit",
        interval_segments=found.interval.segments if found.interval else 0,
        fit_resonance_ci_hz=(
            found.interval.fit_resonance_ci_hz if found.interval else fit.resonance_ci_hz
        ),
        antiresonances=tuple(
            Antiresonance(hz=m.frequency_hz, damping=m.zeta) for m in found.antiresonances
        ),
        model=Model(jm=p.jm, jl=p.jl, ks=p.ks, kv=p.kv),
        j_total=fit.j_total,
        delay_s=fit.delay_s,
        feedback=feedback,
        closed_loop=found.closed_loop,
        sample_period_s=period,
        samples=int(d.size),
        frf=frf_of(frf),
        model_frf=frf_dict(frf.freq_hz, fit.response(frf.freq_hz)),
        warnings=tuple(warnings),
        ringdown=ringdown,
        has_ringdown=ringdown is not None,
    )


#: What the resonance's 95 % interval accounts for (stated in every result).
INTERVAL_INCLUDES = (
    "the noise of this record and a model-error floor (0.005 % on the frequency); not "
    "repeat-to-repeat or in-service drift (the design adds --allowance for that)"
)


def _interval_includes(interval: HonestInterval | None) -> str:
    """What the final resonance interval accounts for, in words."""
    if interval is None or interval.segments == 0:
        return INTERVAL_INCLUDES + "; the record was too short to compare its segments"
    return (
        "the noise of this record, a model-error floor (0.005 % on the frequency) and the "
        f"spread between {interval.segments} segments of it (coloured noise, drift, lags "
        "the model lacks); not in-service drift (the design adds --allowance for that)"
    )


#: Welch peaks within this relative distance of the fitted resonance are the fitted mode.
SAME_MODE_TOLERANCE = 0.15


def _designed_mode(
    modes: tuple[PeakMode, ...], resonance_hz: float, zeta: float
) -> tuple[PeakMode | None, str, list[PeakMode]]:
    """The Welch peak the fit describes, why it is the one, and the other peaks."""
    near = [m for m in modes if abs(m.frequency_hz / resonance_hz - 1.0) <= SAME_MODE_TOLERANCE]
    designed = min(near, key=lambda m: abs(m.frequency_hz - resonance_hz)) if near else None
    others = [m for m in modes if m is not designed and m not in near]
    kind = "heavily damped " if zeta >= 0.1 else ""
    if designed is None:
        why = (
            f"the {kind}mode at {resonance_hz:.4g} Hz found by the model fit (no Welch peak "
            "marks it)"
        )
    elif others:
        why = (
            f"the {kind}mode at {resonance_hz:.4g} Hz: the strongest one that the two-mass "
            "fit describes; the others are listed as warnings"
        )
    else:
        why = f"the {kind}mode at {resonance_hz:.4g} Hz, the only one in the band"
    return designed, why, others


#: A capture with the torque demand at the clamp for more samples than this is refused.
SATURATION_SAMPLES_MAX = 5
#: The loop's reaction or speed error growing by more than this factor from the first
#: to the last quarter of a stationary excitation means the loop was not stable.
GROWTH_RATIO_MAX = 1.5
#: Segments of the record whose RMS the growth check compares.
GROWTH_SEGMENTS = 8
#: Largest exponent p of a growth RMS ~ t^p (t from the excitation's start, over the
#: record's second half) accepted from a stable loop: a driven mode building up from
#: rest grows at most linearly (resonant forcing; random forcing ~ t^0.5), an unstable
#: loop exponentially; the margin over 1 is for the scatter of a narrowband response's
#: segment RMS (a lightly damped mode gives few independent cycles per segment).
GROWTH_POWER_MAX = 1.5
#: The words of :func:`capture_problem` for a capture that grew (not saturated).
GREW = "grew over the record"


def capture_problem(
    capture: Capture, *, skip: int, clamp_nm: float, open_loop: bool, stationary: bool
) -> str | None:
    """What makes a capture unfit to identify from, or ``None`` when it is fit.

    Seen in the capture itself, so that a loop at gains above its stability limit
    is not fitted as if it were linear and time-invariant:

    * saturation: the torque demand at the clamp (``clamp_nm``, N m) beyond what
      was injected, for more than :data:`SATURATION_SAMPLES_MAX` samples;
    * growth (closed loop, stationary excitation only: a chirp's response moves
      with its frequency): the RMS of the loop's own reaction (torque demand less
      the injected torque) or of the speed error growing over the record, by more
      than :data:`GROWTH_RATIO_MAX` both in the trend over
      :data:`GROWTH_SEGMENTS` segments and from the first to the last quarter,
      and faster than t^:data:`GROWTH_POWER_MAX` (a lightly damped stable mode
      builds up from rest for many seconds, but never faster than that).

    Parameters
    ----------
    capture : Capture
        The excitation's capture.
    skip : int
        Settling samples at the start, not judged.
    clamp_nm : float
        The experiment's bound of the torque demand, N m.
    open_loop : bool
        Torque mode (no speed loop ran).
    stationary : bool
        The excitation's statistics do not change over the record (PRBS, multisine).

    Returns
    -------
    str or None
        One phrase saying what was seen.
    """
    ok = ~np.asarray(capture.lost, dtype=bool)[skip:]
    demand = np.asarray(capture.torque_demand_nm, dtype=float)[skip:]
    injected = (
        np.asarray(capture.torque_offset_nm, dtype=float)
        + np.asarray(capture.target_torque_nm, dtype=float)
    )[skip:]
    ok &= np.isfinite(demand)
    at_clamp = ok & (np.abs(demand) >= 0.98 * clamp_nm)
    at_clamp &= np.abs(demand) > np.abs(injected) + 0.02 * clamp_nm
    n_sat = int(np.count_nonzero(at_clamp))
    if n_sat > SATURATION_SAMPLES_MAX:
        return (
            f"the torque demand was at the clamp of {clamp_nm:.3g} N m for {n_sat} samples "
            f"({n_sat * capture.sample_period_s * 1e3:.0f} ms)"
        )
    if open_loop or not stationary or np.count_nonzero(ok) < 40:
        return None
    error = (
        np.asarray(capture.target_velocity_rad_s, dtype=float)[skip:]
        - np.asarray(capture.speed_rad_s, dtype=float)[skip:]
    )
    for label, signal, unit in (
        ("the loop's torque", demand - injected, "N m"),
        ("the speed error", error, "rad/s"),
    ):
        rms = np.array(
            [
                float(np.std(signal[idx]))
                for idx in np.array_split(np.flatnonzero(ok), GROWTH_SEGMENTS)
            ]
        )
        if not np.all(rms > 0.0):
            continue
        # Both the trend over all segments and the last against the first quarter: a
        # random excitation's segments scatter, a growing loop's grow steadily.
        slope = float(np.polyfit(np.arange(rms.size), np.log(rms), 1)[0])
        trend = math.exp(slope * (rms.size - 1))
        quarter = GROWTH_SEGMENTS // 4
        first = float(np.sqrt(np.mean(rms[:quarter] ** 2)))
        last = float(np.sqrt(np.mean(rms[-quarter:] ** 2)))
        # Growth exponent over the second half, segment centres timed from the
        # excitation's start: a build-up has slowed down there, a runaway has not.
        half = rms.size // 2
        centres = np.arange(half, rms.size) + 0.5
        power = float(np.polyfit(np.log(centres), np.log(rms[half:]), 1)[0])
        if (
            trend > GROWTH_RATIO_MAX
            and last > GROWTH_RATIO_MAX * first
            and power > GROWTH_POWER_MAX
        ):
            return (
                f"{label} {GREW} (RMS {first:.3g} {unit} in the first "
                f"quarter, {last:.3g} {unit} in the last)"
            )
    return None
