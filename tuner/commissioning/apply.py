"""``apply`` and ``--raise-gain``: design the compensator or gains and write them.

Every write is backed up into the run, read back, and restored on any failure.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

from drivers.cia402 import Drive
from drivers.errors import ProfileError
from drivers.profile import COMPENSATOR_PARAMETERS
from tuner.archive import Run, RunWriter, list_runs, read_run, recover_run
from tuner.archive.reader import is_complete
from tuner.commissioning import analysis
from tuner.commissioning.drive_state import (
    active_compensator,
    biquad_ordered_writes,
    compensator_writes,
    drive_filters,
    integral_after_kp,
    is_biquad_name,
    loop_structure,
    ordered_writes,
    present_gains,
    snapshot,
    write_parameters,
    write_with_restore,
)
from tuner.commissioning.identify import design_interval
from tuner.commissioning.options import DesignOptions, VerifyOptions
from tuner.commissioning.results import (
    ApplyResult,
    DesignCandidate,
    FilterStage,
    GainPoint,
    Gains,
    GainsOnly,
    IdentifyResult,
    ParameterWrite,
    RaiseGainResult,
    RevertResult,
)
from tuner.design.compensators import (
    BIQUAD_FIELDS,
    OFF_STAGE,
    BiquadCompensator,
    BiquadFilterSpec,
    FirCompensator,
    NoCompensator,
    NotchCompensator,
    NoTorqueFilter,
    TorqueFilter,
    biquad_parameter_name,
    check_runnable,
    choose_compensator,
)
from tuner.design.gains import design_gains_only, largest_gain_multiplier
from tuner.design.loop import Compensator, LoopStructure, SpeedGains
from tuner.design.margins import Bandwidth, bandwidth, drift_range, margins
from tuner.errors import ArchiveError, InputError

#: Headroom the gain design keeps above the pass limits, so that a measurement's
#: scatter does not turn a loop designed exactly onto the limit into a failure.
GAIN_HEADROOM_DB = 1.0
GAIN_HEADROOM_DEG = 3.0


def biquad_names(spec: BiquadFilterSpec) -> list[str]:
    """Logical names of every field of every stage of a biquad drive's filters."""
    return [biquad_parameter_name(i, f) for i in range(1, spec.n_stages + 1) for f in BIQUAD_FIELDS]


def filter_snapshot(drive: Drive, names: list[str]) -> dict[str, float]:
    """The values of those biquad parameters the drive's profile has."""
    return drive.read_many([n for n in names if drive.has(n)])


def drive_compensator(
    drive: Drive, loop: LoopStructure, filters: TorqueFilter | None = None
) -> Compensator:
    """The compensator the drive runs now, read over the bus, for the filter it has.

    ``filters=None``: the FIR/K1..K5 stage of :func:`active_compensator`. A biquad
    drive's stages are read by their logical names (:func:`biquad_names`); with every
    stage off, or on a drive without a torque filter, it is :class:`NoCompensator`.
    """
    if isinstance(filters, NoTorqueFilter):
        return NoCompensator()
    if isinstance(filters, BiquadFilterSpec):
        comp = BiquadCompensator.from_parameter_values(
            filter_snapshot(drive, biquad_names(filters)), filters
        )
        return comp if comp.active_stages else NoCompensator()
    return active_compensator(drive, loop)


#: A second resonance gets the second biquad stage when it stands out this much, dB.
SECOND_MODE_PROMINENCE_DB = 6.0


def second_mode(ident: IdentifyResult, filters: TorqueFilter | None) -> tuple[float, float] | None:
    """The identified mode (Hz, damping) for a biquad drive's second stage, if any.

    The most prominent resonance more than 15 % away from the modelled one, with its
    damping resolved and at least :data:`SECOND_MODE_PROMINENCE_DB` of prominence,
    below the filter's Nyquist frequency. The two-mass model does not hold it, so the
    margins cannot show what notching it gains: it is notched because it was measured.
    """
    if not (isinstance(filters, BiquadFilterSpec) and filters.n_stages >= 2):
        return None
    f0 = ident.model.params().resonance_hz
    for mode in ident.modes:
        if (
            abs(mode.hz / f0 - 1.0) > 0.15
            and mode.damping_resolved
            and mode.prominence_db >= SECOND_MODE_PROMINENCE_DB
            and 0.0 < mode.hz < 0.5 * filters.rate_hz
            and 0.0 <= mode.damping < 0.25
        ):
            return (mode.hz, mode.damping)
    return None


def run_apply(
    drive: Drive,
    run: RunWriter,
    ident: IdentifyResult,
    design: DesignOptions | None = None,
    *,
    store: bool = False,
    dry_run: bool = False,
    filters: TorqueFilter | None = None,
) -> ApplyResult:
    """Design the compensator for the identified model and write it into the drive.

    ``auto`` compares the compensators the drive can run by the largest speed-loop
    gain that keeps 8 dB / 45 deg over the whole design interval
    (:func:`design_interval`): a bare stability limit says nothing of how well the
    resonance is damped below it. Unless ``design.exact_fir``, the FIR delay is
    biased to the safe side of its stability cliff.

    ``filters`` says what the drive can run (``None``: the virtual drive's FIR and
    K1..K5 notch). A :class:`BiquadFilterSpec` drive gets the notch designed in its
    biquad family, quantised to its objects; a :class:`NoTorqueFilter` drive gets
    gains alone (:func:`tuner.design.gains.design_gains_only`). A compensator the
    drive cannot run is refused (DesignError, exit 2) before anything is read or
    written.
    """
    if filters is None:
        filters = drive_filters(drive)
    design = design or DesignOptions()
    check_runnable(design.compensator, filters)
    model = ident.model.params()
    loop = loop_structure(drive)
    gains = present_gains(drive)
    interval = design_interval(ident, design.allowance)
    extra: dict[str, Any] = {}
    if isinstance(filters, NoTorqueFilter):
        limits = VerifyOptions()
        g = design_gains_only(
            model,
            loop,
            gains,
            min_gm_db=limits.min_gm_db + GAIN_HEADROOM_DB,
            min_pm_deg=limits.min_pm_deg + GAIN_HEADROOM_DEG,
            resonance_ci_hz=interval,
        )
        comp: Compensator = NoCompensator()
        reason = g.reason
        table: tuple[DesignCandidate, ...] = ()
        wanted = {"speed_kp": g.gains.kp, "speed_ki": g.gains.ki}
        extra["gains_only"] = GainsOnly(
            before=Gains.of(gains),
            after=Gains.of(g.gains),
            multiplier=g.multiplier,
            relative_gain=g.relative_gain,
            limit_relative_gain=g.limit_relative_gain,
        )
    else:
        choice = choose_compensator(
            design.compensator,
            model,
            loop,
            gains,
            interval,
            notch_zeta_p=design.notch_damping,
            robust_fir=design.robust_fir,
            criterion="tuned_gain",
            filters=filters,
            second_mode=second_mode(ident, filters),
        )
        comp = choice.compensator
        reason = choice.reason
        table = tuple(
            DesignCandidate(
                compensator=r.kind,
                nominal_gain=r.nominal_gain,
                worst_case_gain=r.worst_case_gain,
                worst_shift=r.worst_case_shift,
                note=r.note,
            )
            for r in choice.table
        )
        if isinstance(filters, BiquadFilterSpec):
            if not isinstance(comp, BiquadCompensator):  # none: every stage off
                comp = BiquadCompensator(
                    stages=(OFF_STAGE,) * filters.n_stages, rate_hz=filters.rate_hz
                )
            wanted = comp.parameter_values()
            extra["filter_stages"] = tuple(
                FilterStage(
                    type=s.type_name,
                    type_code=s.type_code,
                    frequency_hz=s.frequency_hz,
                    q=s.q,
                    gain_db=s.gain_db,
                )
                for s in comp.stages
            )
            extra["filter_rate_hz"] = filters.rate_hz
            if not comp.active_stages:
                comp = NoCompensator()
        else:
            wanted = compensator_writes(comp)
    missing = [name for name in wanted if not drive.has(name)]
    if missing:
        raise ProfileError(
            f"profile {drive.profile.name!r} lacks the objects to write a {comp.kind} "
            f"compensator: {', '.join(missing)}"
        )
    backup = snapshot(drive)
    if isinstance(filters, BiquadFilterSpec):
        backup.update(filter_snapshot(drive, biquad_names(filters)))
    run.write_parameters("backup", backup, durable=True)  # on disk before the drive changes
    # The bus order: stage off, coefficients, stage on last (see ordered_writes).
    order = integral_after_kp(
        drive, ordered_writes({n: v for n, v in wanted.items() if not is_biquad_name(n)}, backup)
    )
    order += biquad_ordered_writes(wanted, backup)
    writes = []
    value_now = dict(backup)
    for name, new in order:
        param = drive.profile.object_of(name)
        writes.append(
            ParameterWrite(
                name=name,
                index=param.index,
                subindex=param.subindex,
                old=value_now.get(name),
                new=float(new),
            )
        )
        value_now[name] = float(new)
    result = ApplyResult(
        node=drive.node_id,
        run=run.name,
        identification=ident.run,
        compensator=comp.kind,
        fir_delay_s=comp.delay_s if isinstance(comp, FirCompensator) else None,
        fir_delay_samples=comp.delay_samples if isinstance(comp, FirCompensator) else None,
        notch=(
            dict(zip(("K1", "K2", "K3", "K4", "K5"), comp.coefficients, strict=True))
            if isinstance(comp, NotchCompensator)
            else None
        ),
        writes=tuple(writes),
        stored=False,
        dry_run=dry_run,
        reason=reason,
        design_interval_hz=interval,
        robust_fir=design.robust_fir,
        comparison=table,
        compensator_frf=analysis.compensator_frf(comp, model, loop),
        **extra,
    )
    if dry_run:
        run.write_result("apply", result.as_dict())
        return result
    # Any failure (a refused write, a read-back mismatch, Ctrl-C) restores the backup.
    write_with_restore(drive, order, backup)
    if store:
        try:
            drive.store_parameters()
        except BaseException:
            write_with_restore(drive, {n: backup[n] for n in wanted if n in backup}, backup)
            raise
        result = replace(result, stored=True)
    after = snapshot(drive)
    if isinstance(filters, BiquadFilterSpec):
        after.update(filter_snapshot(drive, biquad_names(filters)))
    run.write_parameters("after", after)
    run.write_result("apply", result.as_dict())
    return result


def read_apply_run(path: Path) -> Run:
    """Read an apply run, also one that was killed (truncated) or did not finish.

    A truncated file is read through a recovered copy in a temporary directory:
    the parameter backup is written durably before apply changes the drive, so
    it survives a kill.
    """
    path = Path(path)
    if is_complete(path):
        return read_run(path)
    with tempfile.TemporaryDirectory(prefix="servotune-revert-") as tmp:
        copy = recover_run(path, Path(tmp) / path.name)
        run = read_run(copy)
    run.path = path
    return run


def _changed_drive(run: Run) -> bool:
    """True when ``run`` is an apply that may have written the drive (not a dry run)."""
    if "revert" in run.results or not run.parameters.get("backup"):
        return False  # reverts back up nothing; without a backup nothing was written
    return not bool(run.results.get("apply", {}).get("dry_run", False))


def newest_apply_run(archive: Path, node: int) -> Run:
    """The newest apply (or tune) run of ``node`` that wrote the drive, whatever its end.

    Dry runs, reverts and runs that hold no parameter backup (an apply that
    failed before its backup) are passed over: they changed nothing. A newer apply run that
    cannot be read at all is refused, never skipped for an older one.

    Raises
    ------
    InputError
        No such run, or the newest one's backup cannot be read.
    """
    for summary in reversed(list_runs(archive)):
        if summary.node != node or summary.command not in ("apply", "tune"):
            continue
        try:
            found = read_apply_run(summary.path)
        except ArchiveError as exc:
            raise InputError(
                f"the newest apply run of node {node}, {summary.run} ({summary.result}), "
                f"cannot be read ({exc}); not reverting an older one: give --from RUN"
            ) from None
        if _changed_drive(found):
            return found
        if summary.result == "damaged" and "revert" not in found.results:
            # Its backup may be in a chunk that was lost: it may have written the drive.
            raise InputError(
                f"the newest apply run of node {node}, {summary.run}, is damaged and its "
                "parameter backup cannot be read; not reverting an older one: give --from RUN"
            )
    raise InputError(f"no apply run of node {node} in {archive} to revert")


def run_revert(drive: Drive, run: RunWriter, apply_run: Any) -> RevertResult:
    """Restore the parameters backed up by an earlier apply run.

    ``apply_run`` is a run read back (:func:`tuner.archive.reader.read_run`): its
    ``backup`` parameters and the names its apply result wrote are restored.
    """
    backup = apply_run.parameters.get("backup")
    if not backup:
        raise InputError(f"run {apply_run.name} holds no parameter backup")
    apply_result = apply_run.results.get("apply", {})
    # A killed apply left no result: restore everything it may have touched.
    names = ApplyResult.written_names_of(apply_result) or [
        n
        for n in backup
        if n in COMPENSATOR_PARAMETERS or n in ("speed_kp", "speed_ki") or is_biquad_name(n)
    ]
    # A tune run's gain step changed the gains after the backup: restore them too.
    gain_names = RaiseGainResult.written_names_of(apply_run.results.get("raise_gain", {}))
    names += [n for n in gain_names if n not in names]
    filter_names = [n for n in dict.fromkeys(names) if is_biquad_name(n)]
    before = snapshot(drive)
    before.update(filter_snapshot(drive, filter_names))
    run.write_parameters("before", before, durable=True)
    # The same safe order as apply; a failure restores what was there before the revert.
    wanted = {n: backup[n] for n in dict.fromkeys(names) if n in backup}
    pairs = ordered_writes({n: v for n, v in wanted.items() if not is_biquad_name(n)}, before)
    pairs += biquad_ordered_writes(wanted, before)
    write_with_restore(drive, pairs, before)
    after = snapshot(drive)
    after.update(filter_snapshot(drive, filter_names))
    run.write_parameters("after", after)
    result = RevertResult(
        node=drive.node_id,
        run=run.name,
        reverted=apply_run.name,
        restored={n: backup[n] for n in dict.fromkeys(names) if n in backup},
    )
    run.write_result("revert", result.as_dict())
    return result


GainMode = Literal["raise", "fit"]


def run_raise_gain(
    drive: Drive,
    run: RunWriter,
    ident: IdentifyResult,
    opts: VerifyOptions,
    design: DesignOptions | None = None,
    store: bool = False,
    *,
    mode: GainMode = "raise",
    filters: TorqueFilter | None = None,
) -> RaiseGainResult:
    """Set the largest speed-loop gains that keep the margins, with the active compensator.

    Kp and Ki scale together (the drive's PI zero stays). The margins must hold,
    with a little headroom, for a resonance anywhere in the design interval (and at
    least +-``opts.required_drift``). Where the present gains miss the pass criteria
    (the margins at the identified resonance, or the drift ``verify`` requires),
    the largest gains that meet them are set, lower ones; ``mode="raise"`` also
    raises gains that pass when there is room, ``mode="fit"`` leaves them. When no
    gain meets the margins the gains stay and the result says so.

    The gains are backed up into the run (``gain_backup``, on disk first), written
    in the order that keeps every intermediate setting inside the old and new ones
    (Ki first when lowering, Kp first when raising), read back, and restored on any
    failure; ``apply --revert`` restores them with the compensator. ``filters``: what
    the drive can run (:func:`drive_compensator`).
    """
    if filters is None:
        filters = drive_filters(drive)
    design = design or DesignOptions()
    model = ident.model.params()
    loop = loop_structure(drive)
    before = present_gains(drive)
    comp = drive_compensator(drive, loop, filters)
    need = opts.required_drift
    lo, hi = design_interval(ident, design.allowance)
    f0 = model.resonance_hz
    interval = (min(lo, f0 * (1.0 - need)), max(hi, f0 * (1.0 + need)))
    k = largest_gain_multiplier(
        model,
        loop,
        before,
        comp,
        min_gm_db=opts.min_gm_db + GAIN_HEADROOM_DB,
        min_pm_deg=opts.min_pm_deg + GAIN_HEADROOM_DEG,
        resonance_ci_hz=interval,
    )
    present_ok = margins(model, loop, before, comp).meets(opts.min_gm_db, opts.min_pm_deg)
    present_ok = present_ok and drift_range(
        model, loop, before, comp, opts.min_gm_db, opts.min_pm_deg
    ).covers(need)
    limits = f"{opts.min_gm_db:g} dB / {opts.min_pm_deg:g} deg over resonance +-{100 * need:g} %"
    if k <= 0.0:
        action, reason = "kept", f"no speed-loop gain keeps {limits}: gains left as they are"
    elif not present_ok and k < 1.0:
        action = "lowered"
        reason = f"the present gains miss {limits}: lowered to x{k:.2f}"
    elif mode == "raise" and k > 1.0:
        action, reason = "raised", f"raised to x{k:.2f}, the largest keeping {limits}"
    elif present_ok:
        action = "kept"
        room = (
            f"x{k:.2f} possible with --raise-gain"
            if k > 1.0
            else f"no room to raise them: x{k:.2f} with the design headroom "
            f"of {GAIN_HEADROOM_DB:g} dB / {GAIN_HEADROOM_DEG:g} deg"
        )
        reason = f"the present gains keep {limits} ({room})"
    else:
        action = "kept"
        reason = f"the present gains miss {limits} and no lower gain does better (x{k:.2f})"
    new = before.scaled(k) if action in ("raised", "lowered") else before
    bw_before = bandwidth(model, loop, before, comp)
    bw_after = bandwidth(model, loop, new, comp)
    # Lowering: Ki first, so the intermediate (old Kp, new Ki) is the old loop with
    # less integral action; raising: Kp first, the new loop with less integral action.
    order = ("speed_ki", "speed_kp") if action == "lowered" else ("speed_kp", "speed_ki")
    if drive.profile.speed_integral != "gain":  # Ki follows Kp (integral_after_kp)
        order = ("speed_kp", "speed_ki")
    values = {"speed_kp": new.kp, "speed_ki": new.ki}
    old = {"speed_kp": before.kp, "speed_ki": before.ki}
    writes: tuple[ParameterWrite, ...] = ()
    if new is not before:
        writes = tuple(
            ParameterWrite(
                name=name,
                index=drive.profile.object_of(name).index,
                subindex=drive.profile.object_of(name).subindex,
                old=old[name],
                new=float(values[name]),
            )
            for name in order
        )
        run.write_parameters("gain_backup", snapshot(drive), durable=True)
        try:
            write_parameters(drive, {name: values[name] for name in order})
            if store:
                drive.store_parameters()
        except BaseException:
            # Back in the reverse order, so the intermediate is again between the two.
            for name in reversed(order):
                drive.write(name, old[name])
            raise
        run.write_parameters("after", snapshot(drive))

    def point(g: SpeedGains, bw: Bandwidth) -> GainPoint:
        return GainPoint(
            kp=g.kp,
            ki=g.ki,
            relative_gain=g.relative_gain(model),
            bandwidth_hz=bw.closed_loop_3db_hz,
            crossover_hz=bw.crossover_hz,
        )

    bw_change = bw_after.closed_loop_3db_hz / bw_before.closed_loop_3db_hz - 1.0
    result = RaiseGainResult(
        before=point(before, bw_before),
        after=point(new, bw_after),
        multiplier=k,
        raised=action == "raised",
        stored=store and bool(writes),
        action=action,
        reason=reason,
        bandwidth_change=bw_change if math.isfinite(bw_change) else math.nan,
        writes=writes,
    )
    run.write_result("raise_gain", result.as_dict())
    return result
