"""``servotune verify``: measure the loop with the compensator in, check the margins."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import click

from tuner.archive import RunWriter
from tuner.cli.axes import for_each_axis, single_axis
from tuner.cli.formatting import emit_table, fmt, motion_plan, warn
from tuner.cli.options import (
    archive_option,
    bus_options,
    confirm_motion,
    identify_options,
    result_json_options,
    verify_options,
)
from tuner.cli.progress import Progress
from tuner.commissioning.identify import newest_identification
from tuner.commissioning.options import BusOptions, IdentifyOptions, VerifyOptions
from tuner.commissioning.results import VerifyResult
from tuner.commissioning.run import drive_run
from tuner.commissioning.verify import drift_text, run_verify
from tuner.errors import EXIT_OK, EXIT_VERIFICATION_FAILED


def _pct(value: float, spec: str = ".1f") -> str:
    """A fraction as per cent; non-finite as ``-``."""
    return fmt(100.0 * value if math.isfinite(value) else math.nan, spec, "%")


def _measured(value: float, unit: str, std: float = math.nan) -> str:
    """A measured margin with its 95 % scatter, or ``not measured`` where none was located."""
    if not math.isfinite(value):
        return "not measured"
    if math.isfinite(std) and 1.96 * std >= 0.05:
        return f"measured {value:.1f} +-{1.96 * std:.1f} {unit}"
    return "measured " + fmt(value, ".1f", unit)


def _shift(shift: float) -> str:
    """A relative resonance shift as a signed per cent, never ``-0 %``."""
    pct = round(100.0 * shift)
    return "0%" if pct == 0 else f"{pct:+d}%"


def show_verify(r: VerifyResult) -> None:
    """Print a verification and its verdict, for people (warnings on stderr)."""
    m = r.measured
    std_db, std_deg = (
        (r.measured_std.gain_margin_db, r.measured_std.phase_margin_deg)
        if r.measured_std is not None
        else (math.nan, math.nan)
    )
    rows: list[tuple[str, object]] = [
        ("run", r.run),
        ("designed from", r.identification or "-"),
        ("compensator", r.compensator),
        (
            "gain margin",
            f"model {fmt(r.gain_margin_db, '.1f', 'dB')}, "
            f"{_measured(m.gain_margin_db, 'dB', std_db)}"
            f" (pass >= {r.limits.min_gm_db:g} dB)",
        ),
        (
            "phase margin",
            f"model {fmt(r.phase_margin_deg, '.1f', 'deg')}, "
            f"{_measured(m.phase_margin_deg, 'deg', std_deg)}"
            f" (pass >= {r.limits.min_pm_deg:g} deg)",
        ),
        (
            "closed loop",
            "stable (model poles)" if r.checks.closed_loop_stable else "UNSTABLE (model poles)",
        ),
    ]
    if r.drift is not None:
        lo, hi = r.drift.stable
        rows.append(
            (
                "drift",
                f"holds margins for resonance {drift_text(r.drift)}, stable "
                f"{fmt(100 * lo, '+.1f', '%')} .. {fmt(100 * hi, '+.1f', '%')} "
                f"(need +-{100 * r.drift.min_drift:g} %)",
            )
        )
    rows += [
        (
            "gain G",
            f"{fmt(r.relative_gain, '.3g')} now (relative speed-loop gain "
            "G = Kp / ((Jm + Jl) omega_p), the paper's)",
        ),
        (
            "max stable G",
            f"{fmt(r.max_stable_gain.compensated, '.3g')} compensated, "
            f"{fmt(r.max_stable_gain.uncompensated, '.3g')} without (the G at which the "
            "loop becomes unstable: no margin left)",
        ),
        (
            "gain multiplier",
            fmt(r.gain_multiplier, ".3g", "")
            + " (factor on the present Kp and Ki that reaches max stable G)",
        ),
        ("bandwidth", f"{fmt(r.bandwidth_hz, '.1f', 'Hz')} closed loop (-3 dB)"),
        (
            "detuning",
            "max stable gain multiplier by resonance shift: "
            + "  ".join(f"{_shift(d.shift)}:{d.max_stable_gain:.2g}" for d in r.detuning),
        ),
        (
            "speed step",
            f"{fmt(r.step.step_size, '.3g', 'rad/s')}: overshoot {_pct(r.step.overshoot)}, "
            f"settled (5 %) after {fmt(r.step.recovery_s * 1e3, '.0f', 'ms')}, residual at "
            f"f_osc {_pct(r.step.residual_oscillation, '.2f')} of the step "
            f"(pass <= {100 * r.limits.max_residual:g} %)",
        ),
    ]
    if r.load_step is not None:
        ls = r.load_step
        recovery = (
            fmt(ls.recovery_s * 1e3, ".0f", "ms")
            if math.isfinite(ls.recovery_s)
            else "not within the capture"
        )
        rows.append(
            (
                "load step",
                f"{fmt(ls.step_size, '.3g', 'N m')}: peak speed deviation "
                f"{fmt(ls.peak_deviation, '.3g', 'rad/s')}, recovered after {recovery}, "
                f"residual at f_osc {fmt(ls.residual_amplitude, '.3g', 'rad/s')}",
            )
        )
    for w in r.warnings:
        warn(w)
    if r.passed:
        verdict = "PASSED" + (
            " (margins not measured taken from the model: --model-only)"
            if r.model_only
            and not (math.isfinite(m.gain_margin_db) and math.isfinite(m.phase_margin_deg))
            else ""
        )
        rows.append(("result", verdict))
    else:
        rows.append(("result", "FAILED: " + ", ".join(r.checks.failed)))
        for reason in r.reasons:
            rows.append(("because", reason))
    emit_table(rows, "verify:")


def close_with_verdict(run: RunWriter, passed: bool) -> int:
    """Close the run with the verdict as its status; return the exit code (0 passed, 1 failed)."""
    code = EXIT_OK if passed else EXIT_VERIFICATION_FAILED
    run.close("ok" if passed else "failed", code)
    return code


@click.command()
@bus_options
@archive_option
@result_json_options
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
    bus: list[BusOptions],
    archive: Path,
    as_json: str | None,
    identify_opts: IdentifyOptions,
    verify_opts: VerifyOptions,
    from_run: str | None,
    allow_none: bool,
) -> int:
    """Measure the loop with the compensator in; check gain and phase margin."""
    opts = replace(verify_opts, allow_none=allow_none)
    opts.check_window(identify_opts)
    if from_run is not None:
        single_axis(bus, "verify --from")
    confirm_motion(bus[0], motion_plan(identify_opts, opts, identifies=False), "verify")

    def run_one(axis: BusOptions) -> tuple[int, VerifyResult]:
        ident = newest_identification(archive, axis.node, from_run)
        with Progress(not as_json) as progress:
            progress.stage("connect")
            with drive_run("verify", axis, archive, sys.argv) as (drive, run):
                result = run_verify(drive, run, ident, opts, identify_opts, progress)
                return close_with_verdict(run, result.passed), result

    return for_each_axis(bus, as_json, run_one, show_verify, quiet_after=True)
