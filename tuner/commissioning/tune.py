"""``tune``: identify, apply, set the gains that keep the margins, and verify in one run."""

from __future__ import annotations

from dataclasses import replace

from drivers.cia402 import Drive
from tuner.archive import RunWriter
from tuner.commissioning.apply import GainMode, run_apply, run_raise_gain
from tuner.commissioning.drive_state import drive_filters
from tuner.commissioning.identify import Progress, run_identify
from tuner.commissioning.options import DesignOptions, IdentifyOptions, VerifyOptions
from tuner.commissioning.results import TuneResult
from tuner.commissioning.verify import OPEN_LOOP_SETTLE_S, check_travel, run_verify
from tuner.design.compensators import TorqueFilter
from tuner.errors import InputError


def run_tune(
    drive: Drive,
    run: RunWriter,
    iopts: IdentifyOptions,
    design: DesignOptions,
    vopts: VerifyOptions,
    *,
    raise_gain: bool = False,
    keep_gains: bool = False,
    store: bool = False,
    progress: Progress | None = None,
    filters: TorqueFilter | None = None,
) -> TuneResult:
    """Identify, design and write the compensator, set the gains, verify.

    After the compensator, the gain step (:func:`run_raise_gain`) lowers gains that
    miss the margins or the drift allowance to the largest that meet them and, with
    ``raise_gain``, raises gains that have room; ``keep_gains`` skips it. Its result
    is in the tune result when it was asked for (``raise_gain``) or changed the
    gains. The drift verify requires defaults to the design allowance.
    Verification designed with ``--compensator none``, or where the design chose none,
    is allowed to find no compensator.
    The window of the verify step is checked before the axis first moves.
    ``filters``: what the drive can run (:func:`run_apply`), passed to every step.
    """
    if filters is None:
        filters = drive_filters(drive)
    if raise_gain and keep_gains:
        raise InputError("--raise-gain and --keep-gains exclude each other")
    vopts = replace(
        vopts,
        allow_none=vopts.allow_none or design.compensator == "none",
        min_drift=design.allowance if vopts.min_drift is None else vopts.min_drift,
    )
    vopts.check_window(iopts)
    check_travel(iopts, vopts, OPEN_LOOP_SETTLE_S + iopts.duration_s)
    ident = run_identify(drive, run, iopts, progress)
    if progress is not None:
        progress("design, writes", 0, 0)
    applied = run_apply(drive, run, ident, design, store=store, filters=filters)
    if applied.compensator == "none":
        # The design found the axis best without one: verify that, not "run apply first".
        vopts = replace(vopts, allow_none=True)
    raised = None
    if not keep_gains:
        mode: GainMode = "raise" if raise_gain else "fit"
        step = run_raise_gain(
            drive, run, ident, vopts, design, store=store, mode=mode, filters=filters
        )
        raised = step if raise_gain or step.writes else None
    verified = run_verify(drive, run, ident, vopts, iopts, progress, filters=filters)
    return TuneResult(identify=ident, apply=applied, raise_gain=raised, verify=verified)
