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
    compensator_writes,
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
    GainPoint,
    IdentifyResult,
    ParameterWrite,
    RaiseGainResult,
    RevertResult,
)
from tuner.design.compensators import (
    FirCompensator,
    NotchCompensator,
    choose_compensator,
)
from tuner.design.gains import largest_gain_multiplier
from tuner.design.loop import SpeedGains
from tuner.design.margins import Bandwidth, bandwidth, drift_range, margins
from tuner.errors import ArchiveError, InputError

#: Headroom the gain design keeps above the pass limits, so that a measurement's
#: scatter does not turn a loop designed exactly onto the limit into a failure.
GAIN_HEADROOM_DB = 1.0
GAIN_HEADROOM_DEG = 3.0


def run_apply(
    drive: Drive,
    run: RunWriter,
    ident: IdentifyResult,
    design: DesignOptions | None = None,
    *,
    store: bool = False,
    dry_run: bool = False,
) -> ApplyResult:
    """Design the compensator for the identified model and write it into the drive.

    ``auto`` compares none, FIR and notch by the largest speed-loop gain that keeps
    8 dB / 45 deg over the whole design interval (:func:`design_interval`): a bare
    stability limit says nothing of how well the resonance is damped below it.
    Unless ``design.exact_fir``, the FIR delay is biased to the safe side of its
    stability cliff.
    """
    design = design or DesignOptions()
    model = ident.model.params()
    loop = loop_structure(drive)
    gains = present_gains(drive)
    interval = design_interval(ident, design.allowance)
    choice = choose_compensator(
        design.compensator,
        model,
        loop,
        gains,
        interval,
        notch_zeta_p=design.notch_damping,
        robust_fir=design.robust_fir,
        criterion="tuned_gain",
    )
    comp = choice.compensator
    wanted = compensator_writes(comp)
    missing = [name for name in wanted if not drive.has(name)]
    if missing:
        raise ProfileError(
            f"profile {drive.profile.name!r} lacks the objects to write a {comp.kind} "
            f"compensator: {', '.join(missing)}"
        )
    backup = snapshot(drive)
    run.write_parameters("backup", backup, durable=True)  # on disk before the drive changes
    # The bus order: stage off, coefficients, stage on last (see ordered_writes).
    order = ordered_writes(wanted, backup)
    writes = []
    value_now = dict(backup)
    for name, new in order:
        param = drive.profile.parameter(name)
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
        reason=choice.reason,
        design_interval_hz=interval,
        robust_fir=design.robust_fir,
        comparison=tuple(
            DesignCandidate(
                compensator=r.kind,
                nominal_gain=r.nominal_gain,
                worst_case_gain=r.worst_case_gain,
                worst_shift=r.worst_case_shift,
                note=r.note,
            )
            for r in choice.table
        ),
        compensator_frf=analysis.compensator_frf(comp, model, loop),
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
    run.write_parameters("after", snapshot(drive))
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
        n for n in backup if n in COMPENSATOR_PARAMETERS or n in ("speed_kp", "speed_ki")
    ]
    # A tune run's gain step changed the gains after the backup: restore them too.
    gain_names = RaiseGainResult.written_names_of(apply_run.results.get("raise_gain", {}))
    names += [n for n in gain_names if n not in names]
    before = snapshot(drive)
    run.write_parameters("before", before, durable=True)
    # The same safe order as apply; a failure restores what was there before the revert.
    write_with_restore(drive, {n: backup[n] for n in dict.fromkeys(names) if n in backup}, before)
    after = snapshot(drive)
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
    failure; ``apply --revert`` restores them with the compensator.
    """
    design = design or DesignOptions()
    model = ident.model.params()
    loop = loop_structure(drive)
    before = present_gains(drive)
    comp = active_compensator(drive, loop)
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
    values = {"speed_kp": new.kp, "speed_ki": new.ki}
    old = {"speed_kp": before.kp, "speed_ki": before.ki}
    writes: tuple[ParameterWrite, ...] = ()
    if new is not before:
        writes = tuple(
            ParameterWrite(
                name=name,
                index=drive.profile.parameter(name).index,
                subindex=drive.profile.parameter(name).subindex,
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
