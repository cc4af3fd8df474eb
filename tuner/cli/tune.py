"""``servotune tune``: identify, apply, set the gains and verify in one run."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import click

from tuner.cli.apply import show_apply
from tuner.cli.axes import for_each_axis, single_axis
from tuner.cli.formatting import emit_json, emit_table, fmt, motion_plan
from tuner.cli.identify import show_identify
from tuner.cli.options import (
    archive_option,
    bus_options,
    confirm_motion,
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
from tuner.commissioning.run import connect, drive_run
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


def dry_run_plan(
    bus: BusOptions,
    archive: Path,
    identify_opts: IdentifyOptions,
    verify_opts: VerifyOptions,
    design: DesignOptions,
    *,
    keep_gains: bool,
    store: bool,
) -> dict[str, object]:
    """``tune --dry-run``: read the drive over SDO and say what tune would do to it.

    The drive is never enabled and nothing is written; no run file is made.
    Returns the plan as a mapping (printed as JSON with ``--json``).
    """
    # Imported here: the drive state helpers pull in the design maths.
    from drivers.cia402.experiment import SafetyLimits
    from tuner.commissioning.drive_state import (
        active_compensator,
        feedback_side,
        loop_structure,
        present_gains,
    )

    with connect(bus, archive) as drive:
        rated = drive.rated_torque_nm
        period = drive.sample_period_s
        gains = present_gains(drive)
        feedback = feedback_side(drive)
        active = active_compensator(drive, loop_structure(drive)).kind
        state = drive.cia402_state
    limits: SafetyLimits = identify_opts.limits
    amplitude = (
        identify_opts.amplitude_nm if identify_opts.amplitude_nm is not None else 0.05 * rated
    )
    writes = {
        "fir": ["fir_delay_s", "fir_w0", "fir_w1", "compensator_type"],
        "notch": [f"notch_k{k}" for k in range(1, 6)] + ["compensator_type"],
        "none": ["compensator_type"],
    }
    kinds = ["fir", "notch", "none"] if design.compensator == "auto" else [design.compensator]
    would = sorted({name for kind in kinds for name in writes[kind]})
    if not keep_gains:
        would += ["speed_kp", "speed_ki"]
    return {
        "node": bus.node,
        "drive": {
            "state": state,
            "rated_torque_nm": rated,
            "sample_period_s": period,
            "feedback": feedback,
            "speed_kp": gains.kp,
            "speed_ki": gains.ki,
            "compensator": active,
        },
        "experiment": {
            "excitation": identify_opts.excitation,
            "open_loop": identify_opts.open_loop,
            "amplitude_nm": amplitude,
            "duration_s": identify_opts.duration_s,
            "speed_rad_s": identify_opts.speed_rad_s,
            "step_rad_s": verify_opts.step_rad_s,
            "max_torque_nm": limits.torque_clamp_nm(rated),
            "max_speed_rad_s": limits.speed_rad_s,
            "max_travel_rad": limits.travel_rad,
        },
        "compensator": design.compensator,
        "may_write": would,
        "store": store,
        "enabled": False,
        "written": False,
    }


def show_dry_run(plan: dict[str, object], rows: list[tuple[str, str]]) -> None:
    """Print ``tune --dry-run``'s plan for people."""
    drive = plan["drive"]
    exp = plan["experiment"]
    assert isinstance(drive, dict) and isinstance(exp, dict)
    emit_table(
        [
            ("state", str(drive["state"])),
            ("rated torque", fmt(drive["rated_torque_nm"], ".4g", "N m")),
            ("sample period", fmt(drive["sample_period_s"] * 1e3, ".4g", "ms")),
            ("feedback", f"{drive['feedback']} side speed sensor"),
            (
                "speed gains",
                f"Kp {drive['speed_kp']:.4g} N m s/rad, Ki {drive['speed_ki']:.4g} N m/rad",
            ),
            ("compensator", f"{drive['compensator']} (active now)"),
        ],
        f"tune --dry-run: node {plan['node']} as read over SDO:",
    )
    resolved = [(label, text) for label, text in rows if label not in ("amplitude", "windows")]
    resolved.insert(1, ("amplitude", fmt(exp["amplitude_nm"], ".4g", "N m")))
    resolved.insert(
        3,
        (
            "windows",
            f"torque demand <= {fmt(exp['max_torque_nm'], '.4g', 'N m')}, speed <= "
            f"{exp['max_speed_rad_s']:g} rad/s, travel <= "
            + (
                f"{exp['max_travel_rad']:g} rad"
                if exp["max_travel_rad"] is not None
                else "unlimited"
            )
            + " from the start",
        ),
    )
    names = plan["may_write"]
    assert isinstance(names, list)
    resolved.append(
        ("may write", ", ".join(names) + (" (stored: 0x1010)" if plan["store"] else ""))
    )
    emit_table(resolved, "tune would:")
    click.echo("dry run: the drive was not enabled and nothing was written")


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
@click.option(
    "--dry-run",
    is_flag=True,
    help="Read the drive and show what tune would do; do not enable it or write.",
)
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
    dry_run: bool,
) -> int:
    """Identify, apply, set the gains that keep the margins, verify, in one run.

    Gains that miss the margins or the drift allowance are lowered to the largest
    that meet them (--raise-gain also raises gains with room; --keep-gains leaves
    them).
    """
    if raise_gain and keep_gains:
        raise InputError("--raise-gain and --keep-gains exclude each other")
    verify_opts.check_window(identify_opts)
    plan = motion_plan(identify_opts, verify_opts, writes=True)
    if dry_run:
        planned = dry_run_plan(
            single_axis(bus, "tune --dry-run"),
            archive,
            identify_opts,
            verify_opts,
            design,
            keep_gains=keep_gains,
            store=store,
        )
        emit_json(planned) if as_json else show_dry_run(planned, plan)
        return 0
    confirm_motion(bus[0], plan, "tune")

    def run_one(axis: BusOptions) -> tuple[int, TuneResult]:
        with Progress(not as_json) as progress:
            progress.stage("connect")
            with drive_run("tune", axis, archive, sys.argv) as (drive, run):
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
