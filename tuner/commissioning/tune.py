"""``tune``: identify, apply and verify in one run, optionally raising the gains between."""

from __future__ import annotations

from dataclasses import replace

from drivers.cia402 import Drive
from tuner.archive import RunWriter
from tuner.commissioning.apply import run_apply, run_raise_gain
from tuner.commissioning.identify import Progress, run_identify
from tuner.commissioning.options import DesignOptions, IdentifyOptions, VerifyOptions
from tuner.commissioning.results import TuneResult
from tuner.commissioning.verify import run_verify


def run_tune(
    drive: Drive,
    run: RunWriter,
    iopts: IdentifyOptions,
    design: DesignOptions,
    vopts: VerifyOptions,
    *,
    raise_gain: bool = False,
    store: bool = False,
    progress: Progress | None = None,
) -> TuneResult:
    """Identify, design and write the compensator, optionally raise the gains, verify.

    Verification designed with ``--compensator none`` is allowed to find no compensator.
    The window of the verify step is checked before the axis first moves.
    """
    vopts = replace(vopts, allow_none=vopts.allow_none or design.compensator == "none")
    vopts.check_window(iopts)
    ident = run_identify(drive, run, iopts, progress)
    applied = run_apply(drive, run, ident, design, store=store)
    raised = run_raise_gain(drive, run, ident, vopts, design, store=store) if raise_gain else None
    verified = run_verify(drive, run, ident, vopts, iopts, progress)
    return TuneResult(identify=ident, apply=applied, raise_gain=raised, verify=verified)
