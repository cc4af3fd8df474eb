"""``servotune tune``: identify, apply and verify in one run (optionally raise the gain)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from tuner.cli.apply import show_apply
from tuner.cli.formatting import emit_json, emit_table, fmt
from tuner.cli.identify import show_identify
from tuner.cli.options import (
    archive_option,
    bus_options,
    design_options,
    identify_options,
    json_option,
    store_option,
    verify_options,
)
from tuner.cli.progress import Progress
from tuner.cli.verify import close_with_verdict, show_verify
from tuner.commissioning.options import BusOptions, DesignOptions, IdentifyOptions, VerifyOptions
from tuner.commissioning.results import RaiseGainResult
from tuner.commissioning.run import drive_run
from tuner.commissioning.tune import run_tune


def show_raise_gain(rg: RaiseGainResult) -> None:
    """Print the gains before and after ``--raise-gain``, for people."""
    b, a = rg.before, rg.after
    emit_table(
        [
            (
                "before",
                f"Kp {b.kp:.4g}, G {b.relative_gain:.3g}, bandwidth "
                f"{fmt(b.bandwidth_hz, '.1f', 'Hz')}",
            ),
            (
                "after",
                f"Kp {a.kp:.4g}, G {a.relative_gain:.3g}, bandwidth "
                f"{fmt(a.bandwidth_hz, '.1f', 'Hz')}"
                if rg.raised
                else f"not raised: the present gains already use the margins "
                f"(x{rg.multiplier:.2f} possible)",
            ),
        ],
        "raise gain:",
    )


@click.command()
@bus_options
@archive_option
@json_option
@identify_options()
@verify_options
@design_options
@click.option(
    "--raise-gain",
    is_flag=True,
    help="Also set the largest speed-loop gains that keep the margins.",
)
@store_option
def tune(
    bus: BusOptions,
    archive: Path,
    as_json: bool,
    identify_opts: IdentifyOptions,
    verify_opts: VerifyOptions,
    design: DesignOptions,
    raise_gain: bool,
    store: bool,
) -> int:
    """Identify, apply and verify in one run (optionally raise the gain)."""
    verify_opts.check_window(identify_opts)
    with (
        Progress(not as_json) as progress,
        drive_run("tune", bus, archive, sys.argv) as (
            drive,
            run,
        ),
    ):
        out = run_tune(
            drive,
            run,
            identify_opts,
            design,
            verify_opts,
            raise_gain=raise_gain,
            store=store,
            progress=progress,
        )
        code = close_with_verdict(run, out.verify.passed)
    if as_json:
        emit_json(out)
    else:
        show_identify(out.identify)
        show_apply(out.apply)
        if out.raise_gain is not None:
            show_raise_gain(out.raise_gain)
        show_verify(out.verify)
    return code
