"""``servotune identify | apply | verify | tune``: thin commands over :mod:`tuner.commissioning`."""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import can
import click

from drivers.capture import Capture
from drivers.cia402 import Drive, open_drive
from drivers.cia402.experiment import SafetyLimits
from tuner.archive import RunWriter
from tuner.archive.reader import newest_run, read_run, resolve_run
from tuner.cli.formatting import emit_json, emit_table, fmt
from tuner.cli.options import BusOptions, archive_option, bus_options, json_option
from tuner.commissioning import analysis, drive_state
from tuner.commissioning import apply as applying
from tuner.commissioning import identify as session
from tuner.commissioning import verify as verifying
from tuner.errors import EXIT_VERIFICATION_FAILED, InputError

# --- plumbing --------------------------------------------------------------------------


class _FrameBuffer(can.Listener):
    """Holds the frames of the connection until the run file exists, then forwards them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[can.Message] = []
        self._run: RunWriter | None = None

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if self._run is None:
                self._pending.append(msg)
                return
            run = self._run
        run.add_frame(msg)

    def attach(self, run: RunWriter) -> None:
        with self._lock:
            pending, self._pending = self._pending, []
            self._run = run
        for msg in pending:
            run.add_frame(msg)


def _sim_state_file(bus: BusOptions, archive: Path) -> Path | None:
    # The in-process virtual drive keeps its "flash" in the archive, so that
    # `apply --sim --store` and a later `verify --sim` see the same drive.
    if not bus.sim:
        return None
    archive.mkdir(parents=True, exist_ok=True)
    return archive / f".sim-state-node{bus.node}.json"


@contextlib.contextmanager
def drive_run(command: str, bus: BusOptions, archive: Path) -> Iterator[tuple[Drive, RunWriter]]:
    """Connect to the drive, then open this command's run file; close both on exit."""
    frames = _FrameBuffer()
    with (
        open_drive(
            **bus.drive_kwargs(),
            sim_state_file=_sim_state_file(bus, archive),
            listeners=[frames],
        ) as drive,
        RunWriter.create(archive, command, bus.node, sys.argv) as run,
    ):
        frames.attach(run)
        run.write_identity(drive_state.identity_dict(drive))
        yield drive, run


class _Progress:
    """A progress bar on stderr while the axis moves (quiet when stderr is not a terminal)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._bar: Any = None
        self._label = ""
        self._done = 0

    def __call__(self, label: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if label != self._label or self._bar is None:
            self.close()
            self._bar = click.progressbar(length=total, label=f"{label:<11}", file=sys.stderr)
            self._bar.__enter__()
            self._label, self._done = label, 0
        self._bar.update(done - self._done)
        self._done = done
        if done >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None


def _band(value: str | None) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(x) for x in value.split(":"))
    except ValueError:
        raise click.BadParameter(
            f"expected F1:F2 in Hz, got {value!r}", param_hint="--band"
        ) from None
    if not 0.0 < lo < hi:
        raise click.BadParameter(f"need 0 < F1 < F2, got {value!r}", param_hint="--band")
    return (lo, hi)


def identify_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Options of the excitation experiment, shared by identify, verify and tune."""
    decorators = [
        click.option(
            "--excitation",
            type=click.Choice(["prbs", "chirp", "multisine", "step"]),
            default="prbs",
            show_default=True,
            help="Signal injected as torque.",
        ),
        click.option(
            "--amplitude",
            type=click.FloatRange(min=0.0, min_open=True),
            metavar="NM",
            help="Excitation amplitude, N m [5 % of rated torque].",
        ),
        click.option(
            "--duration",
            type=click.FloatRange(0.1, 600.0),
            default=4.0,
            show_default=True,
            metavar="S",
            help="Excitation length, s.",
        ),
        click.option("--band", metavar="F1:F2", help="Band searched for the resonance, Hz."),
        click.option(
            "--speed",
            "speed_rad_s",
            type=float,
            default=5.0,
            show_default=True,
            metavar="RAD/S",
            help="Constant speed held while exciting.",
        ),
        click.option(
            "--max-torque",
            type=click.FloatRange(min=0.0, min_open=True),
            metavar="NM",
            help="Torque clamp of the experiment [10 % of rated].",
        ),
        click.option(
            "--max-speed",
            type=click.FloatRange(min=0.0, min_open=True),
            default=60.0,
            show_default=True,
            metavar="RAD/S",
            help="Speed window: leaving it stops the experiment.",
        ),
        click.option(
            "--max-travel",
            type=click.FloatRange(min=0.0, min_open=True),
            default=62.8,
            show_default=True,
            metavar="RAD",
            help="Travel window from the start position.",
        ),
    ]
    for decorator in reversed(decorators):
        func = decorator(func)
    return func


def _identify_opts(kw: dict[str, Any], **extra: Any) -> session.IdentifyOptions:
    limits = SafetyLimits(
        torque_nm=kw.pop("max_torque"),
        speed_rad_s=kw.pop("max_speed"),
        travel_rad=kw.pop("max_travel"),
    )
    speed = kw.pop("speed_rad_s")
    if abs(speed) >= limits.speed_rad_s:
        raise click.BadParameter(
            f"--speed {speed:g} is outside the speed window (--max-speed {limits.speed_rad_s:g})",
            param_hint="--speed",
        )
    return session.IdentifyOptions(
        excitation=kw.pop("excitation"),
        amplitude_nm=kw.pop("amplitude"),
        duration_s=kw.pop("duration"),
        band_hz=_band(kw.pop("band")),
        speed_rad_s=speed,
        limits=limits,
        **extra,
    )


def _newest_identification(archive: Path, node: int, source: str | None) -> dict[str, Any]:
    if source is not None:
        run = read_run(resolve_run(archive, source))
        if "identify" not in run.results:
            raise InputError(f"run {run.name} holds no identification")
        return run.results["identify"]
    found = newest_run(archive, node=node, has_result="identify")
    if found is None:
        raise InputError(
            f"no identification of node {node} in {archive}: run `servotune identify` first "
            "(or give --from RUN)"
        )
    return read_run(found.path).results["identify"]


# --- human output ----------------------------------------------------------------------


def _show_identify(r: Mapping[str, Any]) -> None:
    ci = r.get("resonance_ci_hz") or [None, None]
    rows = [
        ("run", r.get("run")),
        (
            "resonance",
            f"{fmt(r.get('resonance_hz'), '.2f', 'Hz')}  "
            f"(95 %: {fmt(ci[0], '.2f')} .. {fmt(ci[1], '.2f')} Hz)",
        ),
        ("antiresonance", fmt(r.get("antiresonance_hz"), ".2f", "Hz")),
        ("damping", fmt(r.get("damping"), ".4f")),
        ("T_osc", fmt((r.get("t_osc_s") or float("nan")) * 1e3, ".3f", "ms")),
        ("coherence", fmt(r.get("coherence"), ".3f")),
        ("modes", ", ".join(f"{m['hz']:.1f} Hz" for m in r.get("modes", [])) or "-"),
        ("lost cycles", r.get("lost_cycles")),
    ]
    if r.get("ringdown"):
        rows.append(
            (
                "ring-down",
                f"{fmt(r['ringdown'].get('hz'), '.2f', 'Hz')}, "
                f"damping {fmt(r['ringdown'].get('damping'), '.4f')}",
            )
        )
    emit_table(rows, "identify:")
    for w in r.get("warnings", []):
        click.echo(f"warning: {w}", err=True)


def _show_apply(r: Mapping[str, Any]) -> None:
    rows: list[tuple[str, Any]] = [("run", r.get("run")), ("compensator", r["compensator"])]
    if r.get("fir_delay_s") is not None:
        rows.append(
            ("FIR delay", f"{r['fir_delay_s'] * 1e3:.4f} ms ({r['fir_delay_samples']:.2f} samples)")
        )
    if r.get("notch"):
        rows.append(("notch", " ".join(f"{k}={v:.7g}" for k, v in r["notch"].items())))
    rows.append(("reason", r["reason"]))
    verb = "would write" if r.get("dry_run") else "wrote"
    for w in r["writes"]:
        rows.append(
            (
                verb,
                f"{w['name']} 0x{w['index']:04X}:{w['subindex']} "
                f"{fmt(w['old'], '.7g')} -> {w['new']:.7g}",
            )
        )
    rows.append(("stored", "yes" if r.get("stored") else "no (lost at power-off; --store)"))
    emit_table(rows, "apply:")


def _show_verify(r: Mapping[str, Any]) -> None:
    m = r["measured"]
    rows = [
        ("run", r.get("run")),
        ("compensator", r.get("compensator")),
        (
            "gain margin",
            f"model {fmt(r['gain_margin_db'], '.1f', 'dB')}, "
            f"measured {fmt(m['gain_margin_db'], '.1f', 'dB')}",
        ),
        (
            "phase margin",
            f"model {fmt(r['phase_margin_deg'], '.1f', 'deg')}, "
            f"measured {fmt(m['phase_margin_deg'], '.1f', 'deg')}",
        ),
        (
            "max stable G",
            f"{fmt(r['max_stable_gain']['compensated'], '.3g')} compensated, "
            f"{fmt(r['max_stable_gain']['uncompensated'], '.3g')} without",
        ),
        ("gain multiplier", fmt(r["gain_multiplier"], ".3g", "x present gains")),
        (
            "detuning",
            "  ".join(f"{d['shift']:+.0%}:{d['max_stable_gain']:.2g}" for d in r["detuning"]),
        ),
        (
            "speed step",
            f"overshoot {r['step']['overshoot']:.1%}, residual at f_osc "
            f"{r['step']['residual_oscillation']:.2%}",
        ),
    ]
    if r.get("load_step"):
        rows.append(
            (
                "load step",
                f"speed dip {r['load_step']['peak_deviation']:.3g} rad/s, "
                f"residual {r['load_step']['residual_amplitude']:.3g} rad/s",
            )
        )
    for w in r.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    failed = [k for k, ok in r["checks"].items() if not ok]
    rows.append(("result", "PASSED" if r["passed"] else "FAILED: " + ", ".join(failed)))
    emit_table(rows, "verify:")


def design_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Options of the compensator design, shared by apply and tune."""
    decorators = [
        click.option(
            "--notch-damping",
            type=click.FloatRange(0.05, 1.0),
            default=0.5,
            show_default=True,
            help="Pole damping of the notch.",
        ),
        click.option(
            "--allowance",
            type=click.FloatRange(0.0, 0.3),
            default=session.DEFAULT_ALLOWANCE,
            show_default=True,
            help="How far the resonance may move in service (fraction); the design "
            "must keep the margins over it.",
        ),
        click.option(
            "--exact-fir",
            is_flag=True,
            help="FIR delay exactly T_osc/2 (the paper), not biased to the safe side.",
        ),
    ]
    for decorator in reversed(decorators):
        func = decorator(func)
    return func


# --- commands --------------------------------------------------------------------------


@click.command()
@bus_options
@archive_option
@json_option
@identify_options
@click.option(
    "--loop-gain",
    type=click.FloatRange(0.0, 1.0, min_open=True),
    metavar="X",
    help="Run the experiment at X times the present speed-loop gains (restored after).",
)
@click.option("--open-loop", is_flag=True, help="Cyclic synchronous torque instead of velocity.")
@click.option("--from-run", metavar="RUN", help="Analyse the capture of an earlier run (no bus).")
@click.option(
    "--from-csv",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    multiple=True,
    metavar="FILE",
    help="Analyse recorded CSV data (no bus).",
)
@click.option(
    "--feedback",
    type=click.Choice(["motor", "load"]),
    default="motor",
    show_default=True,
    help="Speed sensor side of --from-csv data.",
)
@click.option(
    "--time-column", default="time_s", show_default=True, help="CSV column of the sample time, s."
)
@click.option(
    "--sample-rate",
    "sample_rate_hz",
    type=click.FloatRange(min=0.0, min_open=True),
    help="CSV sample rate, Hz (instead of a time column).",
)
@click.option(
    "--torque-column",
    default="torque_nm",
    show_default=True,
    help="CSV column of the torque demand, N m.",
)
@click.option(
    "--speed-column",
    default="speed_rad_s",
    show_default=True,
    help="CSV column of the measured speed, rad/s.",
)
@click.option(
    "--injected-column",
    help="CSV column of the injected torque offset, N m "
    "(closed-loop data); without it the data are taken as open loop.",
)
def identify(
    bus: BusOptions,
    archive: Path,
    as_json: bool,
    loop_gain: float | None,
    open_loop: bool,
    from_run: str | None,
    from_csv: tuple[Path, ...],
    feedback: str,
    **kw: Any,
) -> int:
    """Excite the axis, log speed and torque, find the resonance."""
    if not (from_run or from_csv):
        for key in (
            "time_column",
            "sample_rate_hz",
            "torque_column",
            "speed_column",
            "injected_column",
        ):
            kw.pop(key)
    opts = _identify_opts(kw, loop_gain=loop_gain, open_loop=open_loop)
    if from_run or from_csv:
        columns = {
            k: kw.pop(k)
            for k in (
                "time_column",
                "sample_rate_hz",
                "torque_column",
                "speed_column",
                "injected_column",
            )
        }
        result = _identify_offline(archive, bus.node, from_run, from_csv, feedback, opts, columns)
    else:
        progress = _Progress(not as_json)
        try:
            with drive_run("identify", bus, archive) as (drive, run):
                result = session.run_identify(drive, run, opts, progress)
        finally:
            progress.close()
    emit_json(result) if as_json else _show_identify(result)
    return 0


def _identify_offline(
    archive: Path,
    node: int,
    from_run: str | None,
    from_csv: tuple[Path, ...],
    feedback: str,
    opts: session.IdentifyOptions,
    csv_columns: dict[str, Any],
) -> dict[str, Any]:
    if from_run and from_csv:
        raise click.UsageError("give --from-run or --from-csv, not both")
    if from_run:
        source = read_run(resolve_run(archive, from_run))
        cap = source.captures.get("identify")
        if cap is None:
            raise InputError(f"run {source.name} holds no identification capture")
        capture = Capture.from_dict(
            {
                **cap.signals,
                "sample_period_s": cap.sample_period_s,
                "mode": "torque" if cap.meta.get("open_loop") else "velocity",
            }
        )
        node = source.node if source.node is not None else node
        records = [capture]
        recorded = analysis.loop_from_meta(cap.meta)
    else:
        records = [analysis.capture_from_csv(path, **csv_columns) for path in from_csv]
        # Without an injected-torque column the torque demand itself is the excitation.
        recorded = {
            "feedback": feedback,
            "skip": 0,
            "open_loop": csv_columns.get("injected_column") is None,
        }
    with RunWriter.create(archive, "identify", node, sys.argv) as run:
        result = analysis.identify_records(records, band_hz=opts.band_hz, **recorded)
        result.update(
            {"node": node, "run": run.name, "source": from_run or [str(p) for p in from_csv]}
        )
        run.write_result("identify", result)
    return result


@click.command()
@bus_options
@archive_option
@json_option
@click.option(
    "--compensator",
    type=click.Choice(["auto", "fir", "notch", "none"]),
    default="auto",
    show_default=True,
    help="Compensator to design.",
)
@click.option(
    "--from",
    "from_run",
    metavar="RUN",
    help="Identification run to design from [newest of this node].",
)
@click.option("--store", is_flag=True, help="Make the values permanent (0x1010).")
@click.option("--dry-run", is_flag=True, help="Show the writes, write nothing.")
@click.option("--revert", is_flag=True, help="Restore the values backed up by the newest apply.")
@click.option(
    "--notch-damping",
    type=click.FloatRange(0.05, 1.0),
    default=0.5,
    show_default=True,
    help="Pole damping of the notch.",
)
def apply(
    bus: BusOptions,
    archive: Path,
    as_json: bool,
    compensator: str,
    from_run: str | None,
    store: bool,
    dry_run: bool,
    revert: bool,
    notch_damping: float,
) -> int:
    """Design the FIR or notch compensator and write it into the drive."""
    if revert:
        source = newest_run(archive, node=bus.node, has_result="apply")
        if from_run is not None:
            source_path = resolve_run(archive, from_run)
        elif source is None:
            raise InputError(f"no apply run of node {bus.node} in {archive} to revert")
        else:
            source_path = source.path
        apply_run = read_run(source_path)
        with drive_run("apply", bus, archive) as (drive, run):
            result = applying.run_revert(drive, run, apply_run)
            if store:
                drive.store_parameters()
        if as_json:
            emit_json(result)
        else:
            emit_table(
                [(k, v) for k, v in result["restored"].items()], f"reverted {result['reverted']}:"
            )
        return 0
    ident = _newest_identification(archive, bus.node, from_run)
    with drive_run("apply", bus, archive) as (drive, run):
        result = applying.run_apply(
            drive,
            run,
            ident,
            mode=compensator,
            store=store,
            dry_run=dry_run,
            notch_zeta_p=notch_damping,
        )
    emit_json(result) if as_json else _show_apply(result)
    return 0


def verify_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Pass criteria of verify (and tune)."""
    decorators = [
        click.option(
            "--min-gm",
            type=float,
            default=8.0,
            show_default=True,
            metavar="DB",
            help="Smallest gain margin that passes.",
        ),
        click.option(
            "--min-pm",
            type=float,
            default=45.0,
            show_default=True,
            metavar="DEG",
            help="Smallest phase margin that passes.",
        ),
        click.option(
            "--max-residual",
            type=click.FloatRange(min=0.0),
            default=0.02,
            show_default=True,
            help="Largest residual oscillation after the step (fraction of the step).",
        ),
        click.option(
            "--step",
            "step_rad_s",
            type=float,
            default=10.5,
            show_default=True,
            metavar="RAD/S",
            help="Speed reference step.",
        ),
    ]
    for decorator in reversed(decorators):
        func = decorator(func)
    return func


def _verify_opts(
    kw: dict[str, Any], iopts: session.IdentifyOptions, allow_none: bool = False
) -> session.VerifyOptions:
    return session.VerifyOptions(
        min_gm_db=kw.pop("min_gm"),
        min_pm_deg=kw.pop("min_pm"),
        max_residual=kw.pop("max_residual"),
        step_rad_s=kw.pop("step_rad_s"),
        allow_none=allow_none,
        identify=iopts,
    )


@click.command()
@bus_options
@archive_option
@json_option
@identify_options
@verify_options
@click.option(
    "--from",
    "from_run",
    metavar="RUN",
    help="Identification run with the model [newest of this node].",
)
@click.option("--allow-none", is_flag=True, help="Verify even with no compensator active.")
def verify(
    bus: BusOptions, archive: Path, as_json: bool, from_run: str | None, allow_none: bool, **kw: Any
) -> int:
    """Measure the loop with the compensator in; check gain and phase margin."""
    iopts = _identify_opts(kw)
    opts = _verify_opts(kw, iopts, allow_none)
    ident = _newest_identification(archive, bus.node, from_run)
    progress = _Progress(not as_json)
    try:
        with drive_run("verify", bus, archive) as (drive, run):
            result = verifying.run_verify(drive, run, ident, opts, progress)
            code = 0 if result["passed"] else EXIT_VERIFICATION_FAILED
            run.close("ok" if code == 0 else "failed", code)
    finally:
        progress.close()
    emit_json(result) if as_json else _show_verify(result)
    return code


@click.command()
@bus_options
@archive_option
@json_option
@identify_options
@verify_options
@click.option(
    "--compensator",
    type=click.Choice(["auto", "fir", "notch", "none"]),
    default="auto",
    show_default=True,
    help="Compensator to design.",
)
@click.option(
    "--raise-gain",
    is_flag=True,
    help="Also set the largest speed-loop gains that keep the margins.",
)
@click.option("--store", is_flag=True, help="Make the values permanent (0x1010).")
def tune(
    bus: BusOptions,
    archive: Path,
    as_json: bool,
    compensator: str,
    raise_gain: bool,
    store: bool,
    **kw: Any,
) -> int:
    """Identify, apply and verify in one run (optionally raise the gain)."""
    iopts = _identify_opts(kw)
    opts = _verify_opts(kw, iopts, allow_none=compensator == "none")
    progress = _Progress(not as_json)
    out: dict[str, Any] = {}
    try:
        with drive_run("tune", bus, archive) as (drive, run):
            out["identify"] = session.run_identify(drive, run, iopts, progress)
            out["apply"] = applying.run_apply(
                drive, run, out["identify"], mode=compensator, store=store
            )
            if raise_gain:
                out["raise_gain"] = applying.run_raise_gain(
                    drive, run, out["identify"], opts, store=store
                )
            out["verify"] = verifying.run_verify(drive, run, out["identify"], opts, progress)
            code = 0 if out["verify"]["passed"] else EXIT_VERIFICATION_FAILED
            run.close("ok" if code == 0 else "failed", code)
    finally:
        progress.close()
    if as_json:
        emit_json(out)
    else:
        _show_identify(out["identify"])
        _show_apply(out["apply"])
        if raise_gain:
            rg = out["raise_gain"]
            emit_table(
                [
                    (
                        "before",
                        f"Kp {rg['before']['kp']:.4g}, G "
                        f"{rg['before']['relative_gain']:.3g}, bandwidth "
                        f"{fmt(rg['before']['bandwidth_hz'], '.1f', 'Hz')}",
                    ),
                    (
                        "after",
                        f"Kp {rg['after']['kp']:.4g}, G {rg['after']['relative_gain']:.3g}, "
                        f"bandwidth {fmt(rg['after']['bandwidth_hz'], '.1f', 'Hz')}"
                        if rg["raised"]
                        else f"not raised: the present gains already use the margins "
                        f"(x{rg['multiplier']:.2f} possible)",
                    ),
                ],
                "raise gain:",
            )
        _show_verify(out["verify"])
    return code
