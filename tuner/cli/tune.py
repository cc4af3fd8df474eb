"""``servotune tune``: identify, apply, set the gains and verify in one run."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import click

from tuner.cli.apply import show_apply
from tuner.cli.axes import for_each_axis
from tuner.cli.formatting import emit_table, fmt
from tuner.cli.identify import show_identify
from tuner.cli.options import (
    archive_option,
    bus_options,
    design_options,
    identify_options,
    result_json_options,
    store_option,
    verify_options,
)
from tuner.cli.progress import Progress
from tuner.cli.verify import close_with_verdict, show_verify
from tuner.commissioning.options import BusOptions, DesignOptions, IdentifyOptions, VerifyOptions
from tuner.commissioning.results import GainPoint, RaiseGainResult, TuneResult
from tuner.commissioning.run import drive_run
from tuner.commissioning.tune import run_tune
from tuner.errors import InputError


def show_raise_gain(rg: RaiseGainResult) -> None:
    """Print the gain step of ``tune`` (before, after, what and why), for people."""
    b, a = rg.before, rg.after

    def point(p: GainPoint) -> str:
        return (
            f"Kp {p.kp:.4g} N m s/rad, Ki {p.ki:.4g} N m/rad, G {p.relative_gain:.3g}, "
            f"bandwidth {fmt(p.bandwidth_hz, '.1f', 'Hz')}"
        )

    rows: list[tuple[str, object]] = [("before", point(b))]
    if rg.action in ("raised", "lowered"):
        change = rg.bandwidth_change
        rows.append(("after", point(a)))
        rows.append(
            (
                rg.action,
                f"x{rg.multiplier:.2f} on Kp and Ki; bandwidth "
                + (
                    f"{'falls' if change < 0 else 'rises'} by {abs(100 * change):.0f} %"
                    if math.isfinite(change)
                    else "-"
                ),
            )
        )
    else:
        rows.append(("after", "not changed"))
    rows.append(("because", rg.reason))
    emit_table(rows, "gains:")


@click.command()
@bus_options
@archive_option
@result_json_options
@identify_options()
@verify_options
@design_options
@click.option(
    "--raise-gain",
    is_flag=True,
    help="Also raise the speed-loop gains to the largest that keep the margins "
    "(gains that miss them are lowered in any case).",
)
@click.option(
    "--keep-gains",
    is_flag=True,
    help="Leave the speed-loop gains as they are, even where they miss the margins.",
)
@store_option
def tune(
    bus: list[BusOptions],
    archive: Path,
    as_json: str | None,
    identify_opts: IdentifyOptions,
    verify_opts: VerifyOptions,
    design: DesignOptions,
    raise_gain: bool,
    keep_gains: bool,
    store: bool,
) -> int:
    """Identify, apply, set the gains that keep the margins, verify, in one run.

    Gains that miss the margins or the drift allowance are lowered to the largest
    that meet them (--raise-gain also raises gains with room; --keep-gains leaves
    them).
    """
    if raise_gain and keep_gains:
        raise InputError("--raise-gain and --keep-gains exclude each other")
    verify_opts.check_window(identify_opts)

    def run_one(axis: BusOptions) -> tuple[int, TuneResult]:
        with (
            Progress(not as_json) as progress,
            drive_run("tune", axis, archive, sys.argv) as (drive, run),
        ):
            out = run_tune(
                drive,
                run,
                identify_opts,
                design,
                verify_opts,
                raise_gain=raise_gain,
                keep_gains=keep_gains,
                store=store,
                progress=progress,
            )
            return close_with_verdict(run, out.verify.passed), out

    def show(out: TuneResult) -> None:
        show_identify(out.identify)
        show_apply(out.apply)
        if out.raise_gain is not None:
            show_raise_gain(out.raise_gain)
        show_verify(out.verify)

    return for_each_axis(bus, as_json, run_one, show, quiet_after=True)
