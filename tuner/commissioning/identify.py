"""``identify``: excite the axis (or read recorded data) and identify the resonance.

``apply`` and ``--raise-gain`` live in :mod:`tuner.commissioning.apply`, ``verify`` in
:mod:`tuner.commissioning.verify`, what they read and write of the drive in
:mod:`tuner.commissioning.drive_state`, the options in :mod:`tuner.commissioning.options`.

Each procedure takes a connected :class:`drivers.cia402.Drive` and an open
:class:`tuner.archive.RunWriter`, moves the axis only inside
``drive.experiment(...)`` (which ends in quick stop and disable however it is
left), writes what it measured and decided into the run, and returns a result
dataclass (:mod:`tuner.commissioning.results`) whose ``as_dict()`` the CLI prints
(``--json``) and the run file keeps.

What the host knows of the axis it learns over the bus: the identified model
comes from the excitation experiment, the loop structure from the drive's
profile and read-only objects.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.capture import Capture
from drivers.cia402 import Drive
from drivers.cia402.experiment import brake_to_rest
from drivers.errors import DriveError, DriveFaultError, RunawayError
from identification import excitation as exc_mod
from identification.csvdata import read_capture_meta
from identification.errors import IdentificationError, NyquistLimitError, UnresolvedModeError
from identification.identify import NYQUIST_FRACTION
from identification.resonance import Ringdown as FittedRingdown
from identification.resonance import fit_ringdown
from tuner.archive import RunWriter
from tuner.archive.reader import newest_run, read_run, resolve_run
from tuner.commissioning import analysis
from tuner.commissioning.drive_state import (
    active_compensator,
    feedback_side,
    loop_structure,
    present_gains,
    snapshot,
)
from tuner.commissioning.options import CsvOptions, IdentifyOptions
from tuner.commissioning.results import (
    Attempt,
    Excitation,
    ExperimentLoop,
    Gains,
    IdentifyResult,
    Model,
    Ringdown,
)
from tuner.design.loop import Compensator, LoopStructure, SpeedGains
from tuner.design.margins import max_stable_gain_multiplier
from tuner.errors import InputError, TuningError

#: Progress callback: (label, samples done, samples total); total 0 starts a stage of
#: unknown length (analysis, ring-down, design).
Progress = Callable[[str, int, int], None]


def ramp_hold(
    n_settle: int, n_total: int, speed_rad_s: float, start_rad_s: float = 0.0
) -> np.ndarray:
    """Target speed: a ramp from ``start_rad_s`` over the first half of the settle time,
    then constant ``speed_rad_s``; rad/s, one sample per cycle.

    ``start_rad_s`` is the axis's measured present speed: a reference that jumps
    away from it makes the speed loop demand the torque of that jump.
    """
    n_ramp = max(1, n_settle // 2)
    target = np.full(n_total, speed_rad_s)
    target[:n_ramp] = np.linspace(start_rad_s, speed_rad_s, n_ramp, endpoint=False)
    return target


#: Rests between the doublets of a closed-loop step excitation, s.
STEP_REST_CLOSED_S = (0.02, 0.08)


def make_excitation(
    opts: IdentifyOptions, sample_period_s: float, amplitude_nm: float
) -> np.ndarray:
    """Samples of the requested excitation, N m, one per SYNC period.

    A step is a train of doublets (a step up, a step down and back: no net
    speed, so an open-loop axis stays in the windows), each followed by a rest
    in which the resonance rings down.
    """
    nyquist_hz = 0.5 / sample_period_s
    band = opts.band_hz or (5.0, 0.9 * nyquist_hz)
    if opts.excitation == "prbs":
        sig = exc_mod.prbs(
            amplitude_nm, sample_period_s, duration_s=opts.duration_s, seed=opts.seed
        )
    elif opts.excitation == "chirp":
        sig = exc_mod.log_chirp(amplitude_nm, sample_period_s, opts.duration_s, band[0], band[1])
    elif opts.excitation == "multisine":
        sig = exc_mod.multisine(
            amplitude_nm, sample_period_s, duration_s=opts.duration_s, band_hz=band
        )
    elif opts.excitation == "step":
        # Closed loop the speed loop holds the axis: shorter rests, more power.
        rest_s = (0.1, 0.3) if opts.open_loop else STEP_REST_CLOSED_S
        sig = exc_mod.doublet_train(
            amplitude_nm, sample_period_s, opts.duration_s, rest_s=rest_s, seed=opts.seed
        )
    else:
        raise InputError(f"unknown excitation {opts.excitation!r}")
    return np.asarray(sig.samples, dtype=float)


def capture_arrays(capture: Capture) -> dict[str, np.ndarray]:
    """The per-sample arrays of a capture (its scalars go into the capture's meta)."""
    return {k: v for k, v in capture.to_dict().items() if isinstance(v, np.ndarray)}


def progress_callback(progress: Progress | None, label: str) -> Callable[[int, int], None] | None:
    if progress is None:
        return None
    return lambda done, total: progress(label, done, total)


def run_identify(
    drive: Drive, run: RunWriter, opts: IdentifyOptions, progress: Progress | None = None
) -> IdentifyResult:
    """Excite the axis, capture, and identify the resonance and the two-mass model.

    Planned before the axis moves (:func:`plan_experiment`: band against the
    capture rate, amplitude against the torque clamp, speed x duration against
    the travel window); closed loop without ``--loop-gain``, a short probe at
    reduced gains first chooses the experiment's loop gain
    (:func:`choose_loop_gain`), and an excitation that trips a window or grows
    is retried at lower gains (:data:`MAX_ATTEMPTS` in all), as is one whose fit
    sees a compliant mode it cannot pin down (a stiff loop keeps the torque from
    it): then at most at the probe's gain (:data:`PROBE_GAIN`). One that grew is
    kept when the model fitted to it shows a stable loop with 6 dB to spare
    (:func:`_stable_despite_growth`).
    """
    loop = loop_structure(drive)
    with sync_period(drive, opts.sync_period_s, loop.control_period_s):
        return _run_identify(drive, run, opts, loop, progress)


def sync_period(
    drive: Drive, period_s: float | None, control_period_s: float
) -> contextlib.AbstractContextManager[None]:
    """Set the drive's SYNC period (0x1006) to ``period_s`` for a block, then restore it.

    ``None`` leaves the period alone. The period must be a whole multiple of the
    drive's control period, s (:class:`InputError` otherwise, before any write).
    """
    if period_s is None:
        return contextlib.nullcontext()
    ratio = period_s / control_period_s
    if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise InputError(
            f"--sync-period {period_s:g} s is not a multiple of the drive's control period "
            f"({control_period_s * 1e6:g} us)"
        )
    if not _whole_microseconds(period_s):
        raise InputError(
            f"--sync-period {period_s:g} s is not a whole number of microseconds (the unit "
            "of the drive's SYNC period, 0x1006)"
        )
    return _sync_period(drive, period_s)


@contextlib.contextmanager
def _sync_period(drive: Drive, period_s: float) -> Iterator[None]:
    before_s = drive.sample_period_s
    drive.write("cycle_period_s", period_s)
    try:
        yield
    except BaseException:
        # The block's error is the news: a restore that fails behind it (a drive whose SDO
        # answers wait behind a SYNC backlog) must not replace it.
        with contextlib.suppress(DriveError):
            drive.write("cycle_period_s", before_s)
        raise
    drive.write("cycle_period_s", before_s)


def suggested_sync_period(
    frequency_hz: float, control_period_s: float, fraction: float = NYQUIST_FRACTION
) -> float | None:
    """Longest SYNC period, s, that resolves ``frequency_hz`` with a quarter to spare.

    A multiple of the control period with ``1.25 * frequency_hz`` at most
    ``fraction`` of the sample rate, and a whole number of microseconds (the unit of
    0x1006: 11 x 62.5 us is not one); ``None`` when no such period does.
    """
    longest_s = fraction / (1.25 * frequency_hz)
    for n in range(math.floor(longest_s / control_period_s + 1e-9), 0, -1):
        if _whole_microseconds(n * control_period_s):
            return n * control_period_s
    return None


def _whole_microseconds(period_s: float) -> bool:
    """True when ``period_s`` is a whole number of microseconds (what 0x1006 holds)."""
    period_us = period_s * 1e6
    return abs(period_us - round(period_us)) < 1e-6 * max(1.0, period_us)


def sync_advice(frequency_hz: float, control_period_s: float) -> str:
    """What to give so that a capture resolves ``frequency_hz``."""
    period_s = suggested_sync_period(frequency_hz, control_period_s)
    if period_s is None:
        return (
            f"the drive's control period of {control_period_s * 1e6:g} us cannot resolve "
            f"{frequency_hz:.4g} Hz"
        )
    return f"give --sync-period {period_s:.6g} (or shorter)"


@dataclass(frozen=True)
class ExperimentPlan:
    """What the excitation will do, decided before the drive is enabled.

    Attributes
    ----------
    amplitude_nm : float
        Excitation amplitude, N m.
    clamp_nm : float
        The experiment's torque clamp, N m.
    signal : ndarray
        The whole excitation, N m, one sample per SYNC period.
    segments : SegmentPlan or None
        Closed loop: the constant-speed segments (alternating direction when one
        does not fit the travel window); ``None`` open loop.
    settle_samples : int
        Settling samples before each segment.
    """

    amplitude_nm: float
    clamp_nm: float
    signal: np.ndarray
    segments: exc_mod.SegmentPlan | None
    settle_samples: int

    def parts(self) -> list[np.ndarray]:
        """The excitation split into the segments' parts, N m."""
        count = 1 if self.segments is None else self.segments.segments
        return [np.asarray(p) for p in np.array_split(self.signal, count)]


#: Settling time before each excitation segment, s.
SETTLE_S = 0.3


def plan_experiment(drive: Drive, opts: IdentifyOptions) -> ExperimentPlan:
    """Check the experiment against the windows and the capture rate before the axis moves.

    Raises :class:`InputError` (exit 2, nothing enabled) for an amplitude above
    the torque clamp, a band the capture rate cannot resolve (naming the
    ``--sync-period`` that would), or a closed-loop run that cannot be split
    into segments inside the travel window.
    """
    period = drive.sample_period_s
    rated = drive.rated_torque_nm
    amplitude = opts.amplitude_nm if opts.amplitude_nm is not None else 0.05 * rated
    clamp = opts.limits.torque_clamp_nm(rated)
    if amplitude <= 0.0:
        raise InputError(f"--amplitude must be positive, got {amplitude:g} N m")
    if amplitude > clamp:
        raise InputError(
            f"--amplitude {amplitude:g} N m exceeds the torque limit of the experiment "
            f"({clamp:g} N m)"
        )
    top_hz = NYQUIST_FRACTION / period
    if opts.band_hz is not None and opts.band_hz[1] > top_hz:
        control_s = loop_structure(drive).control_period_s
        raise InputError(
            f"--band up to {opts.band_hz[1]:g} Hz is above what a capture every "
            f"{period * 1e3:g} ms resolves ({top_hz:g} Hz, {NYQUIST_FRACTION:g} of the sample "
            f"rate): {sync_advice(opts.band_hz[1], control_s)}"
        )
    try:
        signal = make_excitation(opts, period, amplitude)
    except IdentificationError as exc:
        raise InputError(f"the excitation cannot be made: {exc}") from None
    n_settle = round(SETTLE_S / period)
    segments = None
    if not opts.open_loop:
        try:
            segments = exc_mod.plan_segments(
                opts.speed_rad_s, opts.duration_s, n_settle * period, opts.limits.travel_rad
            )
        except IdentificationError as exc:
            raise InputError(f"{exc} (or a shorter --duration)") from None
    return ExperimentPlan(amplitude, clamp, signal, segments, n_settle)


#: Loop gain of the safe start's probe, multiplier on the present gains.
PROBE_GAIN = 0.1
#: Length of the probe's excitation, s.
PROBE_S = 1.0
#: Gain margin the experiment's loop keeps from the limit the probe measured (6 dB).
TARGET_MARGIN = 2.0
#: Excitations tried (the first at the chosen gain, each next one lower).
MAX_ATTEMPTS = 3
#: Each retry divides the loop gain by this.
RETRY_DIVISOR = 3.0


@dataclass(frozen=True)
class LoopGainChoice:
    """The safe start's decision: the loop gain (multiplier) and why."""

    factor: float
    limit: float | None
    reason: str


def choose_loop_gain(
    drive: Drive,
    run: RunWriter,
    opts: IdentifyOptions,
    plan: ExperimentPlan,
    gains: SpeedGains,
    loop: LoopStructure,
    active: Compensator,
    feedback: str,
) -> LoopGainChoice:
    """Learn how far the present speed loop is from instability, choose the experiment's gain.

    A :data:`PROBE_S` PRBS at :data:`PROBE_GAIN` times the present gains
    (recorded as capture ``probe``) measures the open loop; scaled to the
    present gains it gives the stability limit ``k`` (the multiplier at which
    the gain margin is 0 dB). The experiment runs at ``min(1, k /
    TARGET_MARGIN)``: at most the present gains, with 6 dB to spare. A probe
    that trips is repeated at a tenth of its gain; a probe that shows no phase
    crossover keeps the present gains (the retries still guard them).
    """
    period = drive.sample_period_s
    probe_gain = PROBE_GAIN
    amplitude = 0.5 * plan.amplitude_nm
    signal = exc_mod.prbs(amplitude, period, duration_s=PROBE_S, seed=opts.seed + 1).samples
    n_settle = plan.settle_samples
    injected = np.concatenate([np.zeros(n_settle), signal])
    speed = plan.segments.speeds_rad_s[0] if plan.segments is not None else opts.speed_rad_s
    first = ""  # what the first probe did, when it was repeated
    for attempt in range(2):
        probe = gains.scaled(probe_gain)
        drive.write_many({"speed_kp": probe.kp, "speed_ki": probe.ki})
        try:
            # Streamed: a probe that trips is evidence too.
            with (
                drive.experiment("velocity", opts.limits) as ex,
                run.capture_sink(
                    f"probe_{attempt + 1}" if attempt else "probe",
                    period,
                    meta={"loop_gain": probe_gain, "settle_samples": n_settle},
                ) as sink,
                _brake_at(drive, gains.scaled(probe_gain / RETRY_DIVISOR)),
            ):
                target = ramp_hold(n_settle, injected.size, speed, ex.present_speed_rad_s())
                capture = ex.run(
                    target_velocity_rad_s=target, torque_offset_nm=injected, on_block=sink
                )
                problem = analysis.capture_problem(
                    capture, skip=n_settle, clamp_nm=plan.clamp_nm, open_loop=False, stationary=True
                )
                if problem is not None:
                    raise RunawayError(problem)  # still enabled: brake at lower gains
        except (RunawayError, DriveFaultError) as exc:
            if isinstance(exc, DriveFaultError) and not _loop_trip(drive):
                raise
            if attempt == 0:
                first = f"the probe at {probe_gain:.3g} x the present gains was stopped or grew; "
                probe_gain /= 10.0
                # The quick stop and the brake work with the loop at the gains written now.
                _brake(drive, opts, plan, gains.scaled(probe_gain / 10.0))
                continue
            return LoopGainChoice(
                probe_gain / 10.0,
                None,
                f"even the probe at {probe_gain:.3g} x the present gains was stopped "
                f"({' '.join(str(exc).split())})",
            )
        break
    limits: list[float] = []
    try:
        measured = analysis.measured_open_loop(capture, skip=n_settle)
        gm_db = float(measured.margins.gain_margin_db)
        if math.isfinite(gm_db):
            limits.append(probe_gain * 10.0 ** (gm_db / 20.0))
    except (TuningError, IdentificationError, ValueError):
        pass
    model_limit = _model_limit(capture, n_settle, probe, gains, loop, active, feedback)
    if model_limit is not None:
        limits.append(model_limit)
    if not limits:
        return LoopGainChoice(
            1.0,
            None,
            f"the probe at {probe_gain:.3g} x the present gains showed no phase crossover "
            "and gave no model: present gains",
        )
    # The smaller one: a measured FRF coarser than a sharp peak overrates the margin.
    limit = min(limits)
    factor = min(1.0, limit / TARGET_MARGIN)
    if factor >= 1.0:
        reason = (
            f"the probe puts the stability limit at {limit:.3g} x the present gains: "
            "present gains kept"
        )
    else:
        reason = (
            f"the probe puts the stability limit at {limit:.3g} x the present gains: "
            f"run at {factor:.3g} x to keep 6 dB of gain margin"
        )
    return LoopGainChoice(factor, limit, first + reason)


def _model_limit(
    capture: Capture,
    skip: int,
    probe: SpeedGains,
    gains: SpeedGains,
    loop: LoopStructure,
    active: Compensator,
    feedback: str,
) -> float | None:
    """Stability limit, multiplier on ``gains``, of the two-mass model fitted to the probe."""
    try:
        found = analysis.identify_records(
            [capture],
            skip=skip,
            feedback=feedback,
            gains=probe,
            loop=loop,
            compensator=active,
        )
    except (TuningError, IdentificationError, ValueError, ArithmeticError):
        return None
    k = _fitted_limit(found, gains, loop, active, feedback)
    return k if k is not None and k > 0.0 else None


@dataclass(frozen=True)
class LoopChoice:
    """Why identify runs the loop it runs (for the summary and the warnings).

    Attributes
    ----------
    experiment : str or None
        One line for the summary when the choice was not the default closed loop.
    warnings : tuple of str
        What the choice loses.
    """

    experiment: str | None = None
    warnings: tuple[str, ...] = ()


def choose_loop(
    drive: Drive, opts: IdentifyOptions
) -> tuple[IdentifyOptions, SpeedGains | None, LoopChoice]:
    """Closed or open loop, and the gains of the model, from the options and the profile.

    A profile without speed-loop gain objects (generic CiA 402) is identified in
    open loop, cyclic synchronous torque (0x6071), unless the user states the
    gains the drive runs with (``--kp``/``--ki``): then in closed loop with those.

    Raises
    ------
    InputError
        ``--kp``/``--ki`` for a profile that reads the gains from the drive.
    """
    profile = drive.profile
    if opts.kp is not None:
        ki = opts.ki if opts.ki is not None else 0.0
        if profile.has_speed_gains:
            raise InputError(
                f"--kp/--ki are for a drive whose gains the profile cannot read; profile "
                f"{profile.name!r} reads them from the drive (leave --kp/--ki out)"
            )
        lost = (
            f"closed loop with the gains given (Kp {opts.kp:g} N m s/rad, Ki {ki:g} "
            f"N m/rad), not read from the drive: profile {profile.name!r} has no gain "
            "objects, so the model is only right if the drive runs exactly these, and apply "
            "can neither restore nor change them"
        )
        note = "closed loop (CSV) with the gains given on the command line (--kp/--ki)"
        return opts, SpeedGains(kp=opts.kp, ki=ki), LoopChoice(note, (lost,))
    if opts.open_loop:
        return opts, None, LoopChoice()
    if not profile.has_speed_gains:
        note = (
            f"open loop in cyclic synchronous torque (0x6071): profile {profile.name!r} has "
            "no speed-loop gain objects (give --kp/--ki for a closed-loop experiment)"
        )
        return replace(opts, open_loop=True), None, LoopChoice(note)
    return opts, present_gains(drive), LoopChoice()


def _run_identify(
    drive: Drive,
    run: RunWriter,
    opts: IdentifyOptions,
    loop: LoopStructure,
    progress: Progress | None,
) -> IdentifyResult:
    rated = drive.rated_torque_nm
    # A profile without gain objects: open loop, or the gains stated with --kp/--ki.
    opts, present, notes = choose_loop(drive, opts)
    plan = plan_experiment(drive, opts)
    amplitude, limit = plan.amplitude_nm, plan.clamp_nm
    feedback = feedback_side(drive)
    # Identified with the drive as it runs: an active compensator is part of the loop model.
    active = active_compensator(drive, loop)
    # Stated gains are the model's, not the drive's to write: no probe, no retries.
    stated = opts.kp is not None
    run.write_parameters("before", snapshot(drive))
    forced = opts.open_loop or opts.loop_gain is not None or stated
    # A capture re-planned at a shorter SYNC period: the drive's own is restored at the end.
    resync = contextlib.ExitStack()
    # Until the end the drive holds the gains of the experiment last run (every
    # quick stop brakes with them: the present ones may not be stable); then restored.
    try:
        if present is None:
            choice = LoopGainChoice(
                1.0, None, notes.experiment or "open loop (--open-loop): no speed loop ran"
            )
        elif stated:
            choice = LoopGainChoice(1.0, None, notes.experiment or "the gains given")
        elif opts.loop_gain is not None:
            choice = LoopGainChoice(opts.loop_gain, None, f"--loop-gain {opts.loop_gain:g} given")
        else:
            choice = choose_loop_gain(drive, run, opts, plan, present, loop, active, feedback)
        n_settle = plan.settle_samples
        attempts: list[Attempt] = []
        factor = choice.factor
        captures: list[Capture] = []
        gains: SpeedGains | None = None
        found: IdentifyResult | None = None
        tries = 0  # excitations judged on the loop: a SYNC re-plan does not count
        replanned: list[str] = []  # the summary's sentence of each SYNC re-plan
        lowered: list[tuple[float, str]] = []  # the loop gains retried away from, and why
        try:
            for number in itertools.count(1):
                gains = present.scaled(factor) if present is not None else None
                gain = None if gains is None else factor
                period_s = drive.sample_period_s
                # A soft loop's quick stop may end before the axis is at rest (it then
                # coasts): braked in torque mode, so that the next enable is allowed.
                _brake(
                    drive,
                    opts,
                    plan,
                    None if gains is None or number == 1 or stated else gains.scaled(0.1),
                )
                name = "identify" if number == 1 else f"identify_{number}"
                meta = analysis.loop_meta(
                    excitation=opts.excitation,
                    amplitude_nm=amplitude,
                    open_loop=opts.open_loop,
                    settle_samples=n_settle,
                    feedback=feedback,
                    gains=gains,
                    loop=loop,
                    compensator=active,
                )
                cause: BaseException | None = None
                try:
                    captures, problem = _excite(
                        drive,
                        run,
                        opts,
                        plan,
                        gains,
                        present,
                        name,
                        meta,
                        progress,
                        write_gains=not stated,
                    )
                except (RunawayError, DriveFaultError) as exc:
                    if isinstance(exc, DriveFaultError) and not _loop_trip(drive):
                        raise
                    stopped = " ".join(str(exc).split())
                    problem = f"stopped: {stopped}"
                    refusal = f"the experiment was stopped ({stopped}); {_what_to_do(opts, gains)}"
                    cause = exc
                else:
                    found = None
                    grew = problem is not None and analysis.GREW in problem
                    if grew and gains is not None and not opts.open_loop:
                        assert problem is not None
                        # Growth or a lightly damped mode building up: the capture's own
                        # model tells (bench plant #108: refused at 0.4x, 0.15x, 0.05x
                        # of a limit the probe had measured right).
                        found = _stable_despite_growth(
                            captures, n_settle, feedback, opts, gains, loop, active, problem
                        )
                        if found is not None:
                            problem = None
                    if problem is not None:
                        saturated = problem.startswith("the torque demand was at the clamp")
                        refusal = f"{problem}; {_what_to_do(opts, gains, saturated)}"
                    elif found is None:
                        try:
                            found = _identify_live(
                                captures, n_settle, feedback, opts, gains, loop, active
                            )
                        except NyquistLimitError as exc:
                            shorter = _shorter_sync_period(
                                exc, opts, loop, period_s, len(replanned)
                            )
                            if shorter is None:
                                attempts.append(Attempt(gain, str(exc).split(";")[0], period_s))
                                _record_attempts(run, choice, attempts, plan)
                                raise NyquistLimitError(_nyquist_message(exc, loop)) from None
                            frequency_hz, next_s = shorter
                            outcome = (
                                f"the resonance near {frequency_hz:.4g} Hz is above "
                                f"{NYQUIST_FRACTION:g} of the {1.0 / period_s:.4g} Hz SYNC rate: "
                                f"captured again at a SYNC period of {next_s * 1e3:.4g} ms"
                            )
                            attempts.append(Attempt(gain, outcome, period_s))
                            replanned.append(outcome)
                            # Restored with the gains at the end (the drive is disabled here).
                            resync.enter_context(_sync_period(drive, next_s))
                            plan = plan_experiment(drive, opts)
                            n_settle = plan.settle_samples
                            continue
                        except UnresolvedModeError as exc:
                            # A stiff loop suppresses the torque at the mode: lower gains
                            # let more of it reach the axis (measured: 0.1 x pins modes
                            # that 0.95 x leaves 2-5 % wide).
                            if forced or gains is None:
                                raise
                            if tries + 1 >= MAX_ATTEMPTS:
                                attempts.append(Attempt(gain, UNPINNED_OUTCOME, period_s))
                                _record_attempts(run, choice, attempts, plan)
                                raise _unpinned_after(exc, attempts, replanned) from None
                            found = None
                            problem = UNPINNED_OUTCOME
                            refusal = f"{problem}; {_what_to_do(opts, gains)}"
                        unstable = (
                            None
                            if found is None or gains is None or opts.open_loop
                            else _unstable_model_limit(found, gains, loop, active, feedback)
                        )
                        if unstable is not None:
                            found = None
                            problem = (
                                "the model fitted to it puts the stability limit at "
                                f"{unstable:.3g} x the gains the experiment ran at"
                            )
                            refusal = f"{problem}; {_what_to_do(opts, gains)}"
                if problem is None:
                    attempts.append(Attempt(gain, "ok", period_s))
                    break
                attempts.append(Attempt(gain, problem, period_s))
                tries += 1
                # Unforced, a saturated loop is retried too: the loop's own oscillation saturates.
                if forced or gains is None:
                    _record_attempts(run, choice, attempts, plan)
                    raise InputError(f"identify refused the capture: {refusal}") from cause
                if tries >= MAX_ATTEMPTS:
                    _record_attempts(run, choice, attempts, plan)
                    tried = ", ".join(
                        f"{a.loop_gain:.3g}"
                        for a in attempts
                        if a.loop_gain is not None and a.outcome not in replanned
                    )
                    clamped = "at the clamp" in attempts[-1].outcome
                    advice = (
                        "give a lower --amplitude or a higher --max-torque, or --open-loop"
                        if clamped
                        else "give --open-loop, or a lower --loop-gain, or lower the drive's "
                        "speed-loop gains"
                    )
                    raise InputError(
                        f"identify gave up after {tries} attempts at {tried} x the present "
                        f"speed-loop gains ({choice.reason}; last: {attempts[-1].outcome}): "
                        f"{advice}"
                    ) from cause
                lowered.append((factor, _why_lowered(problem)))
                factor /= RETRY_DIVISOR
                if problem == UNPINNED_OUTCOME:
                    # Straight to the probe's gain, which ran stably: at a third of a stiff
                    # loop's gain the mode is pinned but 0.1-0.9 % off (measured).
                    factor = min(factor, PROBE_GAIN)
        except DriveError:
            # The drive or the bus failed between attempts: those made are evidence.
            if attempts:
                _record_attempts(run, choice, attempts, plan)
            raise
        assert found is not None  # the loop ends with a fit or raises
        reason = choice.reason
        if lowered:
            reason += (
                "; the experiment "
                + ", then ".join(f"{why} at {g:.3g} x" for g, why in lowered)
                + f", so it ran at {factor:.3g} x"
            )
        for sentence in replanned:
            reason += f"; {sentence}"
        experiment = ExperimentLoop(
            loop_gain=None if present is None else factor,
            limit=choice.limit,
            reason=reason,
            attempts=tuple(attempts),
            segments=1 if plan.segments is None else plan.segments.segments,
        )
        run.write_result("safe_start", experiment.as_dict())
        records = [_centred(c, n_settle) for c in captures]
        step = opts.excitation == "step"
        warnings = [*notes.warnings, *found.warnings]
        ringdown, has_ringdown = found.ringdown, found.has_ringdown

        def pulse_ringdown() -> Ringdown | None:
            """The plant's own ring-down after a torque pulse sized for the speed window."""
            brake_to_rest(drive, opts.limits, 0.5 * limit)
            pulse_nm = ringdown_pulse_nm(
                min(limit, RINGDOWN_PULSE_FRACTION * rated),
                found.resonance_hz,
                found.model,
                feedback,
                drive.sample_period_s,
                opts.limits.speed_rad_s,
            )
            return _ringdown_check(drive, run, opts, found.resonance_hz, pulse_nm, warnings)

        if step and opts.open_loop:
            ringdown = step_ringdown(records, n_settle, found.resonance_hz, warnings)
            has_ringdown = True
        elif step:
            # Closed loop the steps ring at the loop's poles, not at the plant's resonance:
            # said, and the plant's own ring-down measured after a torque pulse as always.
            closed: list[str] = []
            ring = step_ringdown(records, n_settle, found.resonance_hz, closed)
            if ring is not None:
                warnings.append(
                    f"the speed loop's ring-down after the steps: {ring.hz:.1f} Hz, damping "
                    f"ratio {ring.damping:.3g} (the closed loop's poles, {ring.deviation:+.1%} "
                    "from the plant's resonance)"
                )
            ringdown = pulse_ringdown()
            has_ringdown = True
        elif not opts.open_loop:
            ringdown = pulse_ringdown()
            has_ringdown = True
    finally:
        try:
            if present is not None and not stated:
                drive.write_many({"speed_kp": present.kp, "speed_ki": present.ki})
        finally:
            resync.close()
    result = replace(
        found,
        warnings=tuple(warnings),
        ringdown=ringdown,
        has_ringdown=has_ringdown,
        node=drive.node_id,
        run=run.name,
        lost_cycles=int(sum(int(c.lost_count) for c in captures)),
        excitation=Excitation(
            kind=opts.excitation, amplitude_nm=amplitude, duration_s=opts.duration_s
        ),
        gains=Gains.of(gains) if gains is not None else None,
        experiment=experiment,
    )
    run.write_result("identify", result.as_dict())
    run.write_parameters("after", snapshot(drive))
    return result


#: An attempt's outcome when its fit saw a compliant mode but could not pin it down.
UNPINNED_OUTCOME = "a mode the record does not pin down (the loop suppresses the torque at it)"


def _why_lowered(problem: str) -> str:
    """What an attempt's problem made of it, for the summary's reason (one phrase)."""
    if problem == UNPINNED_OUTCOME:
        return "showed a mode it could not pin down"
    if problem.startswith("the model fitted to it puts the stability limit"):
        return "gave an unstable model"
    if problem.startswith("stopped:"):
        return "was stopped"
    if analysis.GREW in problem:
        return "grew"
    return "was refused"


def _unpinned_after(
    exc: UnresolvedModeError, attempts: list[Attempt], replanned: list[str]
) -> UnresolvedModeError:
    """The last attempt's message, saying the loop gains every attempt ran at."""
    tried = ", ".join(
        f"{a.loop_gain:.3g}"
        for a in attempts
        if a.loop_gain is not None and a.outcome not in replanned
    )
    head, _, advice = str(exc).partition("; ")
    return UnresolvedModeError(
        f"{head} at {tried} x the present speed-loop gains" + (f"; {advice}" if advice else "")
    )


def _identify_live(
    captures: list[Capture],
    skip: int,
    feedback: str,
    opts: IdentifyOptions,
    gains: SpeedGains | None,
    loop: LoopStructure,
    active: Compensator,
) -> IdentifyResult:
    """The identification of one live excitation's captures (its segments centred).

    Raises :class:`NyquistLimitError` for a resonance too near the capture's Nyquist
    frequency (the caller re-plans the SYNC period or refuses).
    """
    return analysis.identify_records(
        [_centred(c, skip) for c in captures],
        skip=skip,
        feedback=feedback,
        band_hz=opts.band_hz,
        open_loop=opts.open_loop,
        excitation=None if opts.excitation == "step" else opts.excitation,
        gains=gains,
        loop=loop,
        compensator=active,
    )


#: SYNC re-plans of one identification at most (each to a shorter period).
MAX_REPLANS = 2


def _shorter_sync_period(
    exc: NyquistLimitError,
    opts: IdentifyOptions,
    loop: LoopStructure,
    period_s: float,
    replans: int,
) -> tuple[float, float] | None:
    """The resonance (Hz) and the shorter SYNC period (s) to capture it again at.

    ``None`` when the tool may not or cannot re-plan: ``--sync-period`` was given
    (obeyed, not overridden), :data:`MAX_REPLANS` are spent, the message names no
    frequency, or no multiple of the control period is shorter and resolves it.
    """
    frequency_hz = _frequency_in(str(exc))
    if opts.sync_period_s is not None or replans >= MAX_REPLANS or frequency_hz is None:
        return None
    shorter_s = suggested_sync_period(frequency_hz, loop.control_period_s)
    if shorter_s is None or shorter_s >= period_s * (1.0 - 1e-9):
        return None
    return frequency_hz, shorter_s


def _nyquist_message(exc: NyquistLimitError, loop: LoopStructure) -> str:
    """The refusal of a resonance too near Nyquist, with the ``--sync-period`` that resolves it."""
    frequency_hz = _frequency_in(str(exc))
    advice = (
        sync_advice(frequency_hz, loop.control_period_s)
        if frequency_hz is not None
        else "give a shorter --sync-period"
    )
    return f"{str(exc).split(';')[0]}; {advice}"


def _fitted_limit(
    found: IdentifyResult,
    gains: SpeedGains,
    loop: LoopStructure,
    active: Compensator,
    feedback: str,
) -> float | None:
    """The stability limit (multiplier on ``gains``) of a fitted model, or ``None``."""
    try:
        model = found.model.params()
        structure = replace(loop, feedback="load" if feedback == "load" else "motor")
        limit = max_stable_gain_multiplier(model, structure, gains, active)
    except (TuningError, IdentificationError, ValueError, ArithmeticError):
        return None
    return limit if math.isfinite(limit) else None


def _unstable_model_limit(
    found: IdentifyResult,
    gains: SpeedGains,
    loop: LoopStructure,
    active: Compensator,
    feedback: str,
) -> float | None:
    """The stability limit (multiplier on ``gains``) of a fitted model that is below 1.

    The growth check on the capture cannot tell a loop slightly above its limit from a
    lightly damped mode building up over a short record; the fitted model can: its
    closed loop at the experiment's gains must be stable, or nothing fitted to that
    capture (a linear, time-invariant model of an unstable loop) is to be trusted.
    ``None``: the model's loop is stable at ``gains`` (or its limit cannot be computed).
    """
    limit = _fitted_limit(found, gains, loop, active, feedback)
    return limit if limit is not None and limit < 1.0 else None


def _stable_despite_growth(
    captures: list[Capture],
    skip: int,
    feedback: str,
    opts: IdentifyOptions,
    gains: SpeedGains,
    loop: LoopStructure,
    active: Compensator,
    problem: str,
) -> IdentifyResult | None:
    """The identification of a capture that grew, when its own model shows a stable loop.

    A lightly damped mode driven by the excitation builds up and its envelope wanders
    for seconds (zeta 0.0015 at 40 Hz: a 2.6 s time constant in a 4 s record), which
    the growth check on the capture's RMS cannot tell from a loop above its limit. The
    model fitted to the capture (the loop included, the transient exact for an unstable
    loop too) can: the capture is taken only when that model keeps the experiment's
    loop :data:`TARGET_MARGIN` (6 dB) from its limit, the margin the safe start aims for.
    ``None``: no fit, or a model less stable than that (the capture stays refused).
    """
    try:
        found = _identify_live(captures, skip, feedback, opts, gains, loop, active)
    except (IdentificationError, InputError):
        return None
    limit = _fitted_limit(found, gains, loop, active, feedback)
    if limit is None or limit < TARGET_MARGIN:
        return None
    note = (
        f"{problem}, but the model fitted to it keeps the loop stable up to {limit:.3g} x "
        "the experiment's gains: a lightly damped mode building up, not a growing loop"
    )
    return replace(found, warnings=(*found.warnings, note))


def _record_attempts(
    run: RunWriter, choice: LoopGainChoice, attempts: list[Attempt], plan: ExperimentPlan
) -> None:
    """Keep the safe start's decision and every attempt in the run file of a failed run."""
    run.write_result(
        "safe_start",
        ExperimentLoop(
            loop_gain=attempts[-1].loop_gain if attempts else None,
            limit=choice.limit,
            reason=choice.reason,
            attempts=tuple(attempts),
            segments=1 if plan.segments is None else plan.segments.segments,
        ).as_dict(),
    )


def _frequency_in(text: str) -> float | None:
    """The first frequency ``<number> Hz`` in a message, Hz."""
    match = re.search(r"([0-9][0-9.e+-]*)\s*Hz", text)
    try:
        return float(match.group(1)) if match else None
    except ValueError:
        return None


def _excite(
    drive: Drive,
    run: RunWriter,
    opts: IdentifyOptions,
    plan: ExperimentPlan,
    gains: SpeedGains | None,
    present: SpeedGains | None,
    name: str,
    meta: dict[str, object],
    progress: Progress | None,
    *,
    write_gains: bool = True,
) -> tuple[list[Capture], str | None]:
    """Run the planned excitation once, streamed into capture ``name``; one capture per segment.

    Returns the captures and what makes them unfit (:func:`_problem`, ``None``: fit).

    The segments run in one experiment (the drive stays enabled, the travel
    window is measured from where the first started); the capture in the run
    file holds them one after the other, with ``segment_samples`` in its meta.
    """
    period = drive.sample_period_s
    n_settle = plan.settle_samples
    parts = plan.parts()
    lengths = [n_settle + p.size for p in parts]
    meta = {**meta, "segment_samples": lengths}
    total = sum(lengths)
    captures: list[Capture] = []
    if gains is not None and write_gains:
        drive.write_many({"speed_kp": gains.kp, "speed_ki": gains.ki})
    brake = gains.scaled(1.0 / RETRY_DIVISOR) if gains is not None and write_gains else None
    with (
        drive.experiment("torque" if opts.open_loop else "velocity", opts.limits) as ex,
        run.capture_sink(name, period, meta=meta) as sink,
        _brake_at(drive, brake),
    ):
        done = 0
        for i, part in enumerate(parts):
            offset = done

            def on_block(block: dict[str, Any], offset: int = offset) -> None:
                # One capture in the file: the segments' times follow on.
                sink({**block, "t_s": block["t_s"] + offset * period})

            def tick(k: int, n: int, offset: int = offset) -> None:
                if progress is not None:
                    progress("identify", offset + k, total)

            injected = np.concatenate([np.zeros(n_settle), part])
            if opts.open_loop:
                cap = ex.run(
                    target_torque_nm=injected,
                    progress=tick,
                    on_block=on_block,
                    continue_travel=i > 0,
                )
            else:
                assert plan.segments is not None
                target = ramp_hold(
                    n_settle,
                    injected.size,
                    plan.segments.speeds_rad_s[i],
                    ex.present_speed_rad_s(),
                )
                cap = ex.run(
                    target_velocity_rad_s=target,
                    torque_offset_nm=injected,
                    progress=tick,
                    on_block=on_block,
                    continue_travel=i > 0,
                )
            captures.append(cap)
            done += injected.size
        problem = _problem(captures, n_settle, plan.clamp_nm, opts)
        if problem is not None and brake is not None:
            # The loop grew: the quick stop on the way out must brake at lower gains.
            with contextlib.suppress(DriveError):
                drive.write_many({"speed_kp": brake.kp, "speed_ki": brake.ki})
    return captures, problem


def _brake(
    drive: Drive, opts: IdentifyOptions, plan: ExperimentPlan, gains: SpeedGains | None
) -> None:
    """Bring a coasting axis to rest before the next attempt (:func:`brake_to_rest`).

    Its quick stop on the way out brakes with the speed loop: ``gains`` (well
    below any that ran away) are written first, so that the loop holds.
    """
    if gains is not None:
        drive.write_many({"speed_kp": gains.kp, "speed_ki": gains.ki})
    brake_to_rest(drive, opts.limits, 0.5 * plan.clamp_nm)


@contextlib.contextmanager
def _brake_at(drive: Drive, gains: SpeedGains | None) -> Iterator[None]:
    """On a tripped window, set the speed loop to ``gains`` before the quick stop brakes.

    The quick stop brakes with the speed loop: at the gains that just ran away
    it would not bring the axis to rest, and the next attempt needs it at rest.
    """
    try:
        yield
    except RunawayError:
        if gains is not None:
            with contextlib.suppress(DriveError):
                drive.write_many({"speed_kp": gains.kp, "speed_ki": gains.ki})
        raise


def _problem(
    captures: list[Capture], n_settle: int, clamp_nm: float, opts: IdentifyOptions
) -> str | None:
    """The first segment's problem (:func:`analysis.capture_problem`), or ``None``."""
    for cap in captures:
        problem = analysis.capture_problem(
            cap,
            skip=n_settle,
            clamp_nm=clamp_nm,
            open_loop=opts.open_loop,
            stationary=opts.excitation in ("prbs", "multisine"),
        )
        if problem is not None:
            return problem
    return None


def _centred(capture: Capture, skip: int) -> Capture:
    """The capture with its speeds and torque demand less their means after ``skip``.

    Segments held at opposite speeds are joined for the analysis: without this
    each join would be a jump of twice the speed, broadband power nobody injected.
    """
    data = capture.to_dict()
    for key in ("speed_rad_s", "torque_demand_nm", "load_speed_rad_s", "target_velocity_rad_s"):
        values = data.get(key)
        if isinstance(values, np.ndarray) and values.size > skip:
            data[key] = values - analysis.finite_mean(values[skip:])
    return Capture.from_dict(data)


#: Shortest stretch after a step edge the ring-down fit takes, s.
STEP_RINGDOWN_MIN_S = 0.05


def step_ringdown(
    records: list[Capture], skip: int, f_hz: float, warnings: list[str]
) -> Ringdown | None:
    """Ring-down of the resonance after the edges of a step excitation.

    Every edge (a jump of the injected torque) is followed by a hold at constant
    torque; the speed over each hold is fitted (:func:`fit_ringdown`, band
    0.7 .. 1.3 of the identified resonance) and the median fit reported. With
    the speed loop closed the ring-down shows the loop's poles, near but not on
    the plant's resonance.
    """
    fits = []
    for rec in records:
        period = rec.sample_period_s
        injected = rec.target_torque_nm if rec.mode == "torque" else rec.torque_offset_nm
        inj = np.nan_to_num(np.asarray(injected, dtype=float))
        y = _fill_nan(np.asarray(rec.speed_rad_s, dtype=float))
        edges = [k for k in np.flatnonzero(np.diff(inj) != 0.0) + 1 if k > skip]
        bounds = [*edges, inj.size]
        band = (0.7 * f_hz, min(1.3 * f_hz, 0.45 / period))
        for start, stop in itertools.pairwise(bounds):
            if (stop - start) * period < max(STEP_RINGDOWN_MIN_S, 3.0 / f_hz):
                continue
            try:
                ring = fit_ringdown(y[start:stop], period, band_hz=band)
            except IdentificationError:
                continue
            lo, hi = ring.frequency_ci_hz
            # A fit pinned to the band's edge, or with a wide interval, found no ring.
            inside = 1.02 * band[0] < ring.frequency_hz < 0.98 * band[1]
            if inside and math.isfinite(hi - lo) and hi - lo < 0.05 * ring.frequency_hz:
                fits.append(ring)
    if not fits:
        warnings.append("no ring-down after the steps could be fitted")
        return None
    fits.sort(key=lambda r: r.frequency_hz)
    ring = fits[len(fits) // 2]  # the median: robust to a few rests that rang badly
    return _ringdown(ring, f_hz, "the steps", warnings)


def _fill_nan(x: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x)
    if ok.all() or not ok.any():
        return np.nan_to_num(x)
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    return np.nan_to_num(x[idx])


#: CiA 402 error codes of a drive that stopped an unstable or saturated loop:
#: excess torque, overspeed.
LOOP_TRIP_CODES = (0x8311, 0x8400)


def _loop_trip(drive: Drive) -> bool:
    """True when the drive's last fault is one an unstable loop causes."""
    faults = [f for f in drive.faults if f.code != 0]
    return bool(faults) and faults[-1].code in LOOP_TRIP_CODES


def _what_to_do(opts: IdentifyOptions, gains: SpeedGains | None, saturated: bool = False) -> str:
    """The advice of a refused capture: what to change on the command line."""
    if gains is None:
        return "give a lower --amplitude (or a higher --max-torque)"
    now = f" (now {opts.loop_gain:g})" if opts.loop_gain is not None else ""
    if saturated:
        return f"give a lower --amplitude, a higher --max-torque or a lower --loop-gain{now}"
    return (
        f"the speed loop at Kp {gains.kp:.3g} N m s/rad, Ki {gains.ki:.3g} N m/rad was not "
        f"stable enough to identify from: give a lower --loop-gain{now} or --open-loop"
    )


def identify_offline(
    archive: Path,
    node: int,
    opts: IdentifyOptions,
    *,
    from_run: str | None = None,
    from_csv: Sequence[Path] = (),
    csv: CsvOptions | None = None,
    argv: Sequence[str] = (),
) -> IdentifyResult:
    """Identify from an earlier run's capture or from CSV files, no bus; archive a run.

    Parameters
    ----------
    archive : pathlib.Path
        Archive directory (source runs are looked up there, the new run is written there).
    node : int
        Node id recorded for CSV data (a source run's own node wins).
    opts : IdentifyOptions
        Only ``band_hz`` is used: the data were excited already.
    from_run, from_csv : optional
        Exactly one: a run name/path, or CSV files of one sample period.
    csv : CsvOptions, optional
        Columns, sample rate and feedback side of the CSV data.
    argv : sequence of str
        Command line recorded in the new run.
    """
    if bool(from_run) == bool(from_csv):
        raise InputError("give --from-run or --from-csv, not both")
    if from_run:
        # Only the columns the analysis reads: an hour's eleven would hold 320 MB.
        source = read_run(resolve_run(archive, from_run), signals=analysis.IDENTIFY_COLUMNS)
        cap = source.captures.get(_analysed_capture(source.results.get("safe_start")))
        if cap is None:
            raise InputError(f"run {source.name} holds no identification capture")
        mode = "torque" if cap.meta.get("open_loop") else "velocity"
        injected = "target_torque_nm" if mode == "torque" else "torque_offset_nm"
        missing = [k for k in (injected, "torque_demand_nm", "speed_rad_s") if k not in cap.signals]
        if missing:
            raise InputError(f"capture {cap.name} of run {source.name} lacks {', '.join(missing)}")
        node = source.node if source.node is not None else node
        recorded = analysis.loop_from_meta(cap.meta)
        lengths = cap.meta.get("segment_samples")
        unused = "torque_offset_nm" if mode == "torque" else "target_torque_nm"
        cap.signals.pop(unused, None)
        records: list[Capture] | analysis.RecordSignals = analysis.record_signals(
            cap.signals,
            mode,
            cap.sample_period_s,
            skip=recorded["skip"],
            segments=[int(v) for v in lengths] if isinstance(lengths, list) else None,
            centred=True,
            in_place=True,
        )
        del source, cap  # the signals hold what is left of the columns
    else:
        records, recorded = _csv_records(archive, from_csv, csv or CsvOptions())
    with RunWriter.create(archive, "identify", node, list(argv)) as run:
        found = analysis.identify_records(records, band_hz=opts.band_hz, live=False, **recorded)
        result = replace(
            found,
            node=node,
            run=run.name,
            source=from_run or [str(p) for p in from_csv],
        )
        run.write_result("identify", result.as_dict())
    return result


def _analysed_capture(safe_start: Any) -> str:
    """Name of the capture a live identification analysed: its last attempt's."""
    attempts = safe_start.get("attempts") if isinstance(safe_start, dict) else None
    count = len(attempts) if isinstance(attempts, list) else 1
    return "identify" if count <= 1 else f"identify_{count}"


#: Columns of the CSV that ``runs export --samples`` writes of an identification capture.
EXPORT_COLUMNS = {
    "time_column": "t_s",
    "torque_column": "torque_demand_nm",
    "speed_column": "speed_rad_s",
}


def _csv_records(
    archive: Path, paths: Sequence[Path], csv: CsvOptions
) -> tuple[list[Capture], dict[str, Any]]:
    """The records of ``--from-csv`` files and the loop they ran in.

    The loop comes from, in this order: ``--kp``/``--ki``/``--control-period``,
    ``--loop-from-run``, the ``# servotune-capture:`` description of an exported file;
    without any of them the data are open loop (no injected column) or a closed loop
    of unknown gains. An exported file's own columns are used unless the command line
    names columns.
    """
    csv.check_loop()
    described = read_capture_meta(paths[0])
    meta: dict[str, Any] = {}
    if isinstance(described, dict) and isinstance(described.get("meta"), dict):
        meta = dict(described["meta"])
    columns = csv.columns()
    if meta and csv.columns() == CsvOptions(delimiter=csv.delimiter).columns():
        columns.update(EXPORT_COLUMNS)
        if not meta.get("open_loop", False):
            columns["injected_column"] = "torque_offset_nm"
    records = [analysis.capture_from_csv(path, **columns) for path in paths]
    closed = columns["injected_column"] is not None
    recorded: dict[str, Any] = {"feedback": csv.feedback, "skip": 0, "open_loop": not closed}
    if csv.kp_nm_s_rad is not None:
        assert csv.control_period_s is not None  # CsvOptions checked it
        recorded["gains"] = SpeedGains(kp=csv.kp_nm_s_rad, ki=csv.ki_nm_rad or 0.0)
        pole = csv.current_loop_pole_rad_s
        given = LoopStructure(control_period_s=csv.control_period_s, feedback=csv.feedback)
        recorded["loop"] = given if pole is None else replace(given, current_loop_pole_rad_s=pole)
        # Without --current-loop-pole the lag is unknown: the fit's delay stands for it.
        recorded["known_lag"] = pole is not None
    elif csv.loop_from_run:
        source = read_run(resolve_run(archive, csv.loop_from_run))
        cap = source.captures.get("identify")
        if cap is None or not cap.meta.get("gains"):
            raise InputError(
                f"run {source.name} holds no closed-loop identification capture to take "
                "the speed loop from"
            )
        loop = analysis.loop_from_meta(cap.meta)
        recorded.update({k: v for k, v in loop.items() if k not in ("skip", "open_loop")})
    elif meta:
        loop = analysis.loop_from_meta(meta)
        if columns["time_column"] == EXPORT_COLUMNS["time_column"]:
            recorded["skip"] = loop["skip"]
        recorded.update({k: v for k, v in loop.items() if k not in ("skip", "open_loop")})
        recorded["open_loop"] = bool(meta.get("open_loop", False)) or not closed
    return records, recorded


def newest_identification(archive: Path, node: int, source: str | None) -> IdentifyResult:
    """The identification a design starts from: run ``source``, or the node's newest."""
    if source is not None:
        found_run = read_run(resolve_run(archive, source))
        if "identify" not in found_run.results:
            raise InputError(f"run {found_run.name} holds no identification")
        return IdentifyResult.from_dict(found_run.results["identify"])
    found = newest_run(archive, node=node, has_result="identify")
    if found is None:
        raise InputError(
            f"no identification of node {node} in {archive}: run `servotune identify` first "
            "(or give --from RUN)"
        )
    return IdentifyResult.from_dict(read_run(found.path).results["identify"])


#: Height of the ring-down's torque pulse, fraction of rated torque (at most the clamp).
RINGDOWN_PULSE_FRACTION = 0.1
#: Ring-down and FRF resonances further apart than this raise a warning.
RINGDOWN_TOLERANCE = 0.03


#: Largest speed the ring-down's pulse may give the measured side, fraction of the window.
RINGDOWN_SPEED_FRACTION = 0.5


def ringdown_pulse_nm(
    torque_nm: float,
    resonance_hz: float,
    model: Model,
    feedback: str,
    sample_period_s: float,
    speed_window_rad_s: float,
) -> float:
    """Height of the ring-down's torque pulse, N m: ``torque_nm``, lowered to stay in the window.

    Planned from the identified model before the axis moves: the pulse of half a
    resonance period (``width`` s) gives the rigid body ``tau * width / (jm + jl)``
    (rad/s); the measured side swings about that by up to twice it, on the motor side
    ``jl / jm`` times more (a low, lightly damped mode: wide pulses, large swings). The
    pulse keeps that peak within :data:`RINGDOWN_SPEED_FRACTION` of the speed window.
    An unusable model (non-finite or non-positive inertias) leaves ``torque_nm``.
    """
    width_s = max(1, round(0.5 / (resonance_hz * sample_period_s))) * sample_period_s
    jm, jl = model.jm, model.jl
    if not (math.isfinite(jm) and math.isfinite(jl) and jm > 0.0 and jl > 0.0):
        return torque_nm
    swing = 1.0 + 2.0 * jl / jm if feedback == "motor" else 2.0
    allowed_nm = RINGDOWN_SPEED_FRACTION * speed_window_rad_s * (jm + jl) / (width_s * swing)
    return min(torque_nm, allowed_nm)


def _ringdown_check(
    drive: Drive,
    run: RunWriter,
    opts: IdentifyOptions,
    f_hz: float,
    torque_nm: float,
    warnings: list[str],
) -> Ringdown | None:
    """Cross-check the FRF resonance with the ring-down after a torque pulse.

    The pulse lasts half an identified period (the width that excites the mode
    most) at the experiment's torque limit, in cyclic synchronous torque: with
    the speed loop closed the ring-down would show the loop's poles, not the
    plant's. Afterwards the axis coasts at the small speed the pulse gave it.
    """
    period = drive.sample_period_s
    width = max(1, round(0.5 / (f_hz * period)))
    n_lead, n_tail = round(0.1 / period), round(0.5 / period)
    pulse = np.zeros(n_lead + width + n_tail)
    pulse[n_lead : n_lead + width] = torque_nm
    with drive.experiment("torque", opts.limits) as ex:
        cap = ex.run(target_torque_nm=pulse)
    run.write_capture(
        "ringdown",
        capture_arrays(cap),
        period,
        meta={"pulse_index": n_lead, "pulse_samples": width},
    )
    try:
        ring = fit_ringdown(
            cap.speed_rad_s,
            period,
            start_index=n_lead + width,
            band_hz=(0.7 * f_hz, min(1.3 * f_hz, 0.45 / period)),
        )
    except IdentificationError as exc:
        warnings.append(f"no ring-down cross-check: {exc}")
        return None
    return _ringdown(ring, f_hz, "a torque pulse", warnings)


def _ringdown(ring: FittedRingdown, f_hz: float, after: str, warnings: list[str]) -> Ringdown:
    """The ring-down fit as a result; a warning when it is off the FRF's resonance."""
    deviation = ring.frequency_hz / f_hz - 1.0
    if abs(deviation) > RINGDOWN_TOLERANCE:
        warnings.append(
            f"the ring-down after {after} rings at {ring.frequency_hz:.1f} Hz, "
            f"{deviation:+.1%} from the {f_hz:.1f} Hz of the frequency response"
        )
    return Ringdown(
        hz=ring.frequency_hz,
        hz_ci=ring.frequency_ci_hz,
        damping=ring.zeta,
        damping_ci=ring.zeta_ci,
        deviation=deviation,
    )


def design_interval(ident: IdentifyResult, allowance: float) -> tuple[float, float]:
    """The resonance interval a design must hold over, Hz.

    The identification's 95 % interval is only the measurement's uncertainty
    (often +-0.3 %); a compensator placed on it alone falls off its stability
    cliff when the resonance moves a few per cent in service. So the interval
    is widened to at least +-``allowance`` around the identified resonance.
    """
    f = float(ident.resonance_hz)
    lo, hi = ident.interval_ci_hz or (f, f)
    return (min(lo, f * (1.0 - allowance)), max(hi, f * (1.0 + allowance)))
