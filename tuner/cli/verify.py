"""``servotune verify``: measure the loop with the compensator in, check the margins."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import click

from tuner.archive import RunWriter
from tuner.cli.formatting import emit_json, emit_table, fmt
from tuner.cli.options import (
    archive_option,
    bus_options,
    identify_options,
    json_option,
    verify_options,
)
from tuner.cli.progress import Progress
from tuner.commissioning.identify import newest_identification
from tuner.commissioning.options import BusOptions, IdentifyOptions, VerifyOptions
from tuner.commissioning.results import VerifyResult
from tuner.commissioning.run import drive_run
from tuner.commissioning.verify import run_verify
from tuner.errors import EXIT_OK, EXIT_VERIFICATION_FAILED


def show_verify(r: VerifyResult) -> None:
    """Print a verification and its verdict, for people (warnings on stderr)."""
    m = r.measured
    rows = [
        ("run", r.run),
        ("compensator", r.compensator),
        (
            "gain margin",
            f"model {fmt(r.gain_margin_db, '.1f', 'dB')}, "
            f"measured {fmt(m.gain_margin_db, '.1f', 'dB')}",
        ),
        (
            "phase margin",
            f"model {fmt(r.phase_margin_deg, '.1f', 'deg')}, "
            f"measured {fmt(m.phase_margin_deg, '.1f', 'deg')}",
        ),
        (
            "max stable G",
            f"{fmt(r.max_stable_gain.compensated, '.3g')} compensated, "
            f"{fmt(r.max_stable_gain.uncompensated, '.3g')} without",
        ),
        ("gain multiplier", fmt(r.gain_multiplier, ".3g", "x present gains")),
        (
            "detuning",
            "  ".join(f"{d.shift:+.0%}:{d.max_stable_gain:.2g}" for d in r.detuning),
        ),
        (
            "speed step",
            f"overshoot {r.step.overshoot:.1%}, residual at f_osc "
            f"{r.step.residual_oscillation:.2%}",
        ),
    ]
    if r.load_step is not None:
        rows.append(
            (
                "load step",
                f"speed dip {r.load_step.peak_deviation:.3g} rad/s, "
                f"residual {r.load_step.residual_amplitude:.3g} rad/s",
            )
        )
    for w in r.warnings:
        click.echo(f"warning: {w}", err=True)
    rows.append(("result", "PASSED" if r.passed else "FAILED: " + ", ".join(r.checks.failed)))
    emit_table(rows, "verify:")


def close_with_verdict(run: RunWriter, passed: bool) -> int:
    """Close the run with the verdict as its status; return the exit code (0 passed, 1 failed)."""
    code = EXIT_OK if passed else EXIT_VERIFICATION_FAILED
    run.close("ok" if passed else "failed", code)
    return code


@click.command()
@bus_options
@archive_option
@json_option
@identify_options()
@verify_options
@click.option(
    "--from",
    "from_run",
    metavar="RUN",
    help="Identification run with the model [newest of this node].",
)
@click.option("--allow-none", is_flag=True, help="Verify even with no compensator active.")
def verify(
    bus: BusOptions,
    archive: Path,
    as_json: bool,
    identify_opts: IdentifyOptions,
    verify_opts: VerifyOptions,
    from_run: str | None,
    allow_none: bool,
) -> int:
    """Measure the loop with the compensator in; check gain and phase margin."""
    opts = replace(verify_opts, allow_none=allow_none)
    opts.check_window(identify_opts)
    ident = newest_identification(archive, bus.node, from_run)
    with (
        Progress(not as_json) as progress,
        drive_run("verify", bus, archive, sys.argv) as (
            drive,
            run,
        ),
    ):
        result = run_verify(drive, run, ident, opts, identify_opts, progress)
        code = close_with_verdict(run, result.passed)
    emit_json(result) if as_json else show_verify(result)
    return code
