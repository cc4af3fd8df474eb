"""``servotune apply``: design the compensator, write it into the drive (or revert)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from tuner.archive.reader import resolve_run
from tuner.cli.axes import for_each_axis, single_axis
from tuner.cli.formatting import emit_table, fmt
from tuner.cli.options import (
    archive_option,
    bus_options,
    design_options,
    result_json_options,
    store_option,
)
from tuner.commissioning.apply import newest_apply_run, read_apply_run, run_apply, run_revert
from tuner.commissioning.identify import newest_identification
from tuner.commissioning.options import BusOptions, DesignOptions
from tuner.commissioning.results import ApplyResult, RevertResult
from tuner.commissioning.run import drive_run


def show_apply(r: ApplyResult) -> None:
    """Print what apply designed and wrote, for people."""
    rows: list[tuple[str, object]] = [
        ("run", r.run),
        ("designed from", r.identification or "-"),
        ("compensator", r.compensator),
    ]
    if r.fir_delay_s is not None and r.fir_delay_samples is not None:
        rows.append(
            ("FIR delay", f"{r.fir_delay_s * 1e3:.4f} ms ({r.fir_delay_samples:.2f} samples)")
        )
    if r.notch:
        rows.append(("notch", " ".join(f"{k}={v:.7g}" for k, v in r.notch.items())))
    rows.append(("reason", r.reason))
    rows.append(("G", "relative gain Kp / ((Jm + Jl) omega_p) each compensator allows"))
    verb = "would write" if r.dry_run else "wrote"
    for w in r.writes:
        rows.append(
            (verb, f"{w.name} 0x{w.index:04X}:{w.subindex} {fmt(w.old, '.7g')} -> {w.new:.7g}")
        )
    rows.append(("stored", "yes" if r.stored else "no (lost at power-off; --store)"))
    emit_table(rows, "apply:")


def show_revert(r: RevertResult) -> None:
    """Print what a revert restored, for people."""
    emit_table(list(r.restored.items()), f"reverted {r.reverted}:")


@click.command()
@bus_options
@archive_option
@result_json_options
@design_options
@click.option(
    "--from",
    "from_run",
    metavar="RUN",
    help="Identification run to design from [newest of this node]; with --revert, "
    "the apply run to revert.",
)
@store_option
@click.option("--dry-run", is_flag=True, help="Show the writes, write nothing.")
@click.option("--revert", is_flag=True, help="Restore the values backed up by the newest apply.")
def apply(
    bus: list[BusOptions],
    archive: Path,
    as_json: str | None,
    design: DesignOptions,
    from_run: str | None,
    store: bool,
    dry_run: bool,
    revert: bool,
) -> int:
    """Design the FIR or notch compensator and write it into the drive."""
    if from_run is not None:
        single_axis(bus, "apply --from")
    if revert:

        def revert_one(axis: BusOptions) -> tuple[int, RevertResult]:
            if from_run is not None:
                apply_run = read_apply_run(resolve_run(archive, from_run))
            else:
                apply_run = newest_apply_run(archive, axis.node)
            with drive_run("apply", axis, archive, sys.argv) as (drive, run):
                reverted = run_revert(drive, run, apply_run)
                if store:
                    drive.store_parameters()
            return 0, reverted

        return for_each_axis(bus, as_json, revert_one, show_revert)

    def apply_one(axis: BusOptions) -> tuple[int, ApplyResult]:
        ident = newest_identification(archive, axis.node, from_run)
        with drive_run("apply", axis, archive, sys.argv) as (drive, run):
            return 0, run_apply(drive, run, ident, design, store=store, dry_run=dry_run)

    return for_each_axis(bus, as_json, apply_one, show_apply)
