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

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.capture import Capture
from drivers.cia402 import Drive
from drivers.errors import DriveFaultError, RunawayError
from identification import excitation as exc_mod
from identification.csvdata import read_capture_meta
from identification.errors import IdentificationError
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
from tuner.commissioning.results import Excitation, Gains, IdentifyResult, Ringdown
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.errors import InputError

#: Progress callback: (label, samples done, samples total).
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


def make_excitation(
    opts: IdentifyOptions, sample_period_s: float, amplitude_nm: float
) -> np.ndarray:
    """Samples of the requested excitation, N m, one per SYNC period."""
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
        sig = exc_mod.step(amplitude_nm, sample_period_s, opts.duration_s)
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
    """Excite the axis, capture, and identify the resonance and the two-mass model."""
    period = drive.sample_period_s
    rated = drive.rated_torque_nm
    amplitude = opts.amplitude_nm if opts.amplitude_nm is not None else 0.05 * rated
    limit = opts.limits.torque_clamp_nm(rated)
    if amplitude <= 0.0:
        raise InputError(f"--amplitude must be positive, got {amplitude:g} N m")
    if amplitude > limit:
        raise InputError(
            f"--amplitude {amplitude:g} N m exceeds the torque limit of the experiment "
            f"({limit:g} N m)"
        )
    feedback = feedback_side(drive)
    loop = loop_structure(drive)
    # Identified with the drive as it runs: an active compensator is part of the loop model.
    active = active_compensator(drive, loop)
    signal = make_excitation(opts, period, amplitude)
    gains = present_gains(drive) if not opts.open_loop else None
    run.write_parameters("before", snapshot(drive))

    restore: dict[str, float] = {}
    if opts.loop_gain is not None and gains is not None:
        if not 0.0 < opts.loop_gain <= 1.0:
            raise InputError(f"--loop-gain must be in (0, 1], got {opts.loop_gain:g}")
        restore = {"speed_kp": gains.kp, "speed_ki": gains.ki}
        gains = gains.scaled(opts.loop_gain)
        drive.write_many({"speed_kp": gains.kp, "speed_ki": gains.ki})
    n_settle = round(0.3 / period)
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
    try:
        injected = np.concatenate([np.zeros(n_settle), signal])
        # Streamed into the run file as it arrives: a killed run keeps what was measured.
        with (
            drive.experiment("torque" if opts.open_loop else "velocity", opts.limits) as ex,
            run.capture_sink("identify", period, meta=meta) as sink,
        ):
            if opts.open_loop:
                capture = ex.run(
                    target_torque_nm=injected,
                    progress=progress_callback(progress, "identify"),
                    on_block=sink,
                )
            else:
                target = ramp_hold(
                    n_settle, injected.size, opts.speed_rad_s, ex.present_speed_rad_s()
                )
                capture = ex.run(
                    target_velocity_rad_s=target,
                    torque_offset_nm=injected,
                    progress=progress_callback(progress, "identify"),
                    on_block=sink,
                )
    except (RunawayError, DriveFaultError) as exc:
        if isinstance(exc, DriveFaultError) and not _loop_trip(drive):
            raise
        raise InputError(
            f"identify refused the capture: the experiment was stopped "
            f"({' '.join(str(exc).split())}); {_what_to_do(opts, gains)}"
        ) from exc
    finally:
        if restore:
            drive.write_many(restore)
    problem = analysis.capture_problem(
        capture,
        skip=n_settle,
        clamp_nm=limit,
        open_loop=opts.open_loop,
        stationary=opts.excitation in ("prbs", "multisine"),
    )
    if problem is not None:
        saturated = problem.startswith("the torque demand was at the clamp")
        raise InputError(
            f"identify refused the capture: {problem}; {_what_to_do(opts, gains, saturated)}"
        )
    found = analysis.identify_records(
        [capture],
        skip=n_settle,
        feedback=feedback,
        band_hz=opts.band_hz,
        open_loop=opts.open_loop,
        excitation=opts.excitation,
        gains=gains,
        loop=loop,
        compensator=active,
    )
    warnings = list(found.warnings)
    ringdown, has_ringdown = found.ringdown, found.has_ringdown
    if not opts.open_loop and opts.excitation != "step":
        pulse_nm = min(limit, RINGDOWN_PULSE_FRACTION * rated)
        ringdown = _ringdown_check(drive, run, opts, found.resonance_hz, pulse_nm, warnings)
        has_ringdown = True
    result = replace(
        found,
        warnings=tuple(warnings),
        ringdown=ringdown,
        has_ringdown=has_ringdown,
        node=drive.node_id,
        run=run.name,
        lost_cycles=int(capture.lost_count),
        excitation=Excitation(
            kind=opts.excitation, amplitude_nm=amplitude, duration_s=opts.duration_s
        ),
        gains=Gains.of(gains) if gains is not None else None,
    )
    run.write_result("identify", result.as_dict())
    run.write_parameters("after", snapshot(drive))
    return result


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
        source = read_run(resolve_run(archive, from_run))
        cap = source.captures.get("identify")
        if cap is None:
            raise InputError(f"run {source.name} holds no identification capture")
        capture = Capture.from_dict(
            {
                **cap.signals,
                "sample_period_s": cap.sample_period_s,
                "mode": "torque" if cap.meta.get("open_loop") else "velocity",
            }
        )
        node = source.node if source.node is not None else node
        records = [capture]
        recorded = analysis.loop_from_meta(cap.meta)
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
    deviation = ring.frequency_hz / f_hz - 1.0
    if abs(deviation) > RINGDOWN_TOLERANCE:
        warnings.append(
            f"the ring-down after a torque pulse rings at {ring.frequency_hz:.1f} Hz, "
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
