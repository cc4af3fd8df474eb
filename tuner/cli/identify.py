"""``servotune identify``: excite the axis (or read recorded data), find the resonance."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import click

from tuner.cli.axes import for_each_axis, single_axis
from tuner.cli.formatting import emit_json, emit_table, fmt, motion_plan, warn
from tuner.cli.options import (
    archive_option,
    bus_options,
    confirm_motion,
    csv_options,
    identify_options,
    result_json_options,
)
from tuner.cli.progress import Progress
from tuner.commissioning.identify import identify_offline, run_identify
from tuner.commissioning.options import BusOptions, CsvOptions, IdentifyOptions
from tuner.commissioning.results import IdentifyResult
from tuner.commissioning.run import drive_run
from tuner.errors import InputError


def interval_basis(r: IdentifyResult) -> str:
    """What set the resonance interval, as one short phrase."""
    if r.interval_segments == 0:
        return "fit only" if r.interval_basis else ""
    if r.interval_basis == "segments":
        return f"widened by the spread of {r.interval_segments} segments"
    return f"fit; {r.interval_segments} segments agree"


def show_identify(r: IdentifyResult) -> None:
    """Print an identification for people (warnings on stderr)."""
    lo, hi = r.resonance_ci_hz
    rows = [
        ("run", r.run),
        (
            "resonance",
            f"{fmt(r.resonance_hz, '.2f', 'Hz')} two-mass fit  "
            f"(95 %: {fmt(lo, '.2f')} .. {fmt(hi, '.2f')} Hz"
            + (f", {basis}" if (basis := interval_basis(r)) else "")
            + ")",
        ),
        ("antiresonance", fmt(r.antiresonance_hz, ".2f", "Hz")),
        ("damping", f"{fmt(r.damping, '.4f')} (ratio zeta_p of the fit)"),
        ("T_osc", f"{fmt(r.t_osc_s * 1e3, '.3f', 'ms')} (period of the resonance)"),
        ("coherence", f"{fmt(r.coherence, '.3f')} (at the resonance, 0 .. 1)"),
        (
            "FRF peaks",
            ", ".join(
                f"{m.hz:.1f} Hz ({fmt(m.gain_db, '.0f', 'dB')}"
                f"{', designed for' if m.designed_for else ''})"
                for m in r.modes
            )
            + " (peak bins of the Welch FRF, not fitted)"
            if r.modes
            else "-",
        ),
        ("designed for", r.design_mode or "-"),
        ("95 % interval", r.interval_includes or "-"),
        ("lost cycles", f"{r.lost_cycles} SYNC periods" if r.lost_cycles is not None else "-"),
    ]
    if r.experiment is not None:
        gain = r.experiment.loop_gain
        rows.append(
            (
                "loop gain",
                ("open loop" if gain is None else f"{gain:.3g} x the present gains")
                + f" ({r.experiment.reason})",
            )
        )
        periods = [a.sync_period_s for a in r.experiment.attempts if a.sync_period_s is not None]
        if periods and abs(periods[0] - r.sample_period_s) > 1e-9 * r.sample_period_s:
            rows.append(
                (
                    "SYNC period",
                    f"{r.sample_period_s * 1e3:.4g} ms, re-planned from {periods[0] * 1e3:.4g} ms "
                    "(the resonance was too near the capture's Nyquist frequency; the drive's "
                    "own period restored after)",
                )
            )
        if r.experiment.segments > 1:
            rows.append(
                ("segments", f"{r.experiment.segments} in alternating direction (travel window)")
            )
    if r.ringdown is not None:
        rows.append(
            (
                "ring-down",
                f"{fmt(r.ringdown.hz, '.2f', 'Hz')}, damping ratio "
                f"{fmt(r.ringdown.damping, '.4f')} (fit to the free decay)",
            )
        )
    emit_table(rows, "identify:")
    for w in r.warnings:
        warn(w)


@click.command()
@bus_options
@archive_option
@result_json_options
@identify_options(loop_options=True)
@click.option("--from-run", metavar="RUN", help="Analyse the capture of an earlier run (no bus).")
@click.option(
    "--from-csv",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    multiple=True,
    metavar="FILE",
    help="Analyse recorded CSV data (no bus).",
)
@csv_options
def identify(
    bus: list[BusOptions],
    archive: Path,
    as_json: str | None,
    identify_opts: IdentifyOptions,
    from_run: str | None,
    from_csv: tuple[Path, ...],
    csv: CsvOptions,
) -> int:
    """Excite the axis, log speed and torque, find the resonance."""
    if from_run or from_csv:
        one = single_axis(bus, "identify --from-run/--from-csv")
        if identify_opts.kp is not None:
            if not from_csv:
                raise InputError("--kp/--ki describe a live drive or --from-csv data, not a run")
            # Here they are the controller the CSV data ran with.
            csv = dataclasses.replace(csv, kp_nm_s_rad=identify_opts.kp, ki_nm_rad=identify_opts.ki)
            identify_opts = dataclasses.replace(identify_opts, kp=None, ki=None)
        if from_csv:
            csv.check_loop()
        result = identify_offline(
            archive,
            one.node,
            identify_opts,
            from_run=from_run,
            from_csv=from_csv,
            csv=csv,
            argv=sys.argv,
        )
        emit_json(result, as_json) if as_json else show_identify(result)
        return 0

    confirm_motion(bus[0], motion_plan(identify_opts), "identify")

    def run_one(axis: BusOptions) -> tuple[int, IdentifyResult]:
        with Progress(not as_json) as progress:
            progress.stage("connect")
            with drive_run("identify", axis, archive, sys.argv) as (drive, run):
                return 0, run_identify(drive, run, identify_opts, progress)

    return for_each_axis(bus, as_json, run_one, show_identify, quiet_after=True)
