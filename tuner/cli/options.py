"""The option groups of the commands, each defined once, each handing over one typed object.

* ``@bus_options``: ``--interface --channel --bitrate --node --profile --sim
  --sim-plant`` as ``bus``: a list of
  :class:`~tuner.commissioning.options.BusOptions`, one per ``--node`` id (``--node
  1,2,3`` names several axes; :mod:`tuner.cli.axes` runs a command on each). Values
  not given are left ``None`` so that python-can's own configuration (``~/.canrc``,
  ``CAN_INTERFACE``, ``CAN_CHANNEL``) can fill them later. ``--yes`` is kept in the
  click context for :func:`confirm_motion` (commands that move the axis call it).
* ``@identify_options()``: the excitation experiment and its safety windows as
  ``identify_opts`` (:class:`~tuner.commissioning.options.IdentifyOptions`);
  ``loop_options=True`` adds ``--loop-gain`` and ``--open-loop`` (``identify`` only).
* ``@csv_options``: the columns of ``identify --from-csv`` as ``csv``.
* ``@design_options``: ``--compensator --notch-damping --allowance --exact-fir`` as
  ``design`` (:class:`~tuner.commissioning.options.DesignOptions`).
* ``@verify_options``: the pass criteria (``--min-gm --min-pm --max-residual
  --min-drift --model-only``) and the speed step as ``verify_opts``.
* ``@json_option`` adds ``--json`` as ``as_json``; ``@result_json_options`` (identify,
  apply, verify, tune) ``--json`` (summary) and ``--json-full`` as ``as_json``
  (``None``, ``"summary"`` or ``"full"``); ``@archive_option`` ``--archive``,
  ``@store_option`` ``--store`` (apply, tune).

The objects check their values (finite, in range) and raise
:class:`tuner.errors.InputError`, which the CLI prints as one ``error:`` line.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from tuner.archive.format import ARCHIVE_ENVVAR, DEFAULT_ARCHIVE_DIR
from tuner.errors import InputError

if TYPE_CHECKING:
    from types import ModuleType

    from tuner.commissioning.options import BusOptions, CsvOptions, IdentifyOptions


def _opts() -> ModuleType:
    """tuner.commissioning.options, imported on first use: it pulls in the drive layer
    (python-can, canopen), which a TAB completion of a run name must not wait for."""
    import tuner.commissioning.options as module

    return module


def __getattr__(name: str) -> Any:
    # The option types were importable from here: still are, on first use.
    if name in ("BusOptions", "CsvOptions", "DesignOptions", "IdentifyOptions", "VerifyOptions"):
        return getattr(_opts(), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


F = TypeVar("F", bound=Callable[..., Any])


_BUS_OPTION_NAMES = (
    "interface",
    "channel",
    "bitrate",
    "node",
    "profile",
    "sim",
    "sim_plant",
    "sim_emulate",
)


class NodeList(click.ParamType):
    """``--node 1,2,3``: one or more CANopen node ids (1..127), each once, in the order given."""

    name = "ID[,ID...]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, tuple):
            return value
        if isinstance(value, int):
            value = str(value)
        nodes: list[int] = []
        for part in str(value).split(","):
            try:
                node = int(part.strip(), 0)
            except ValueError:
                self.fail(
                    f"expected node ids 1..127 separated by commas, got {value!r}", param, ctx
                )
            if not 1 <= node <= 127:
                self.fail(f"node id {node} is not in 1..127", param, ctx)
            if node in nodes:
                self.fail(f"node {node} is given twice", param, ctx)
            nodes.append(node)
        return tuple(nodes)


NODE_LIST = NodeList()


def node_list_option(help_text: str) -> Callable[[F], F]:
    """``--node/-n ID[,ID...]`` as ``node``: a tuple of node ids (default ``(1,)``)."""
    return click.option(
        "--node", "-n", type=NODE_LIST, default="1", show_default=True, help=help_text
    )


def _bus_options_per_node(values: dict[str, Any]) -> list[BusOptions]:
    """One :class:`BusOptions` per ``--node`` id (the axes in the order given)."""
    return [_opts().BusOptions(**{**values, "node": node}) for node in values["node"]]


def _group(
    func: F,
    options: list[Callable[[Any], Any]],
    names: tuple[str, ...],
    kwarg: str,
    build: Callable[[dict[str, Any]], Any],
) -> F:
    """Add ``options`` to a command; hand it ``build(values of names)`` as ``kwarg``."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        values = {name: kwargs.pop(name) for name in names}
        kwargs[kwarg] = build(values)
        return func(*args, **kwargs)

    for decorator in reversed(options):
        wrapper = decorator(wrapper)
    return wrapper  # type: ignore[return-value]


def bus_options(func: F) -> F:
    """Add the shared bus options to a click command (see module docstring)."""
    options = [
        click.option(
            "--interface",
            "-i",
            metavar="NAME",
            help="python-can interface (socketcan, pcan, kvaser, remote, ...).",
        ),
        click.option(
            "--channel",
            "-c",
            metavar="CHANNEL",
            help="python-can channel (vcan0, PCAN_USBBUS1, ws://127.0.0.1:54701/, ...).",
        ),
        click.option(
            "--bitrate",
            "-b",
            type=click.IntRange(min=1),
            metavar="BIT/S",
            help="CAN bit rate in bit/s.",
        ),
        node_list_option("CANopen node id of the drive; several (1,2,3): one axis after another."),
        click.option(
            "--profile",
            "-p",
            metavar="NAME|FILE",
            help="Drive profile: a shipped name or a TOML file [picked from the drive's identity].",
        ),
        click.option(
            "--sim",
            is_flag=True,
            help="Run the virtual two-mass drive in this process instead of a bus.",
        ),
        click.option(
            "--sim-plant",
            type=click.Path(exists=True, dir_okay=False, path_type=Path),
            metavar="FILE",
            help="Plant TOML file of the virtual drive (with --sim).",
        ),
        click.option(
            "--sim-emulate",
            metavar="FAMILY",
            help="With --sim: the virtual drive emulates a shipped drive family "
            "(ingenia-everest, maxon-epos4, nanotec-c5e).",
        ),
        click.option(
            "--yes",
            "-y",
            "assume_yes",
            is_flag=True,
            help="Move the axis without asking first (needed when stdin is not a terminal).",
        ),
    ]

    def build(values: dict[str, Any]) -> list[BusOptions]:
        click.get_current_context().meta[_YES_KEY] = bool(values.pop("assume_yes"))
        return _bus_options_per_node(values)

    return _group(func, options, (*_BUS_OPTION_NAMES, "assume_yes"), "bus", build)


_YES_KEY = "servotune.assume_yes"
#: The one line a motion command refuses with when it cannot ask and was not told --yes.
NOT_CONFIRMED = (
    "stdin is not a terminal, so servotune cannot ask before the axis moves: "
    "pass --yes to move it without asking"
)


def confirm_motion(bus: BusOptions, plan: Sequence[tuple[str, str]], what: str) -> None:
    """Show what is about to move on a real bus and ask; return only if it may go ahead.

    Never asks with ``--sim`` (nothing real moves) or with ``--yes``. Called before
    connecting, so a refusal leaves the drive untouched.

    Parameters
    ----------
    bus : BusOptions
        The bus the command runs on.
    plan : sequence of (label, text)
        What will happen (mode, speed, amplitude, duration, windows), in words.
    what : str
        The command, for the question (``identify``, ``verify``, ``tune``).

    Raises
    ------
    InputError
        stdin is not a terminal (cannot ask) and ``--yes`` was not given, or the
        answer was no (exit 2: nothing was enabled).
    """
    if bus.sim:
        return
    # A bus that is not there is a bus error (exit 3), asked or not.
    from drivers.bus import resolve_bus_config

    config = resolve_bus_config(bus.interface, bus.channel, bus.bitrate)
    ctx = click.get_current_context(silent=True)
    if ctx is not None and ctx.meta.get(_YES_KEY):
        return
    if not sys.stdin.isatty():
        raise InputError(NOT_CONFIRMED)
    # Imported here: formatting pulls in the archive's JSON helpers.
    from tuner.cli.formatting import emit_table

    where = f"{config['interface']} {config.get('channel') or ''}".rstrip()
    emit_table(plan, f"{what} will move the axis of node {bus.node} on {where}:", err=True)
    if not click.confirm("Go ahead?", default=False, err=True):
        raise InputError(f"{what} not confirmed: the axis did not move")


def _band(value: str | None) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(x) for x in value.split(":"))
    except ValueError:
        raise click.BadParameter(
            f"expected F1:F2 in Hz, got {value!r}", param_hint="--band"
        ) from None
    return (lo, hi)


_POSITIVE = click.FloatRange(min=0.0, min_open=True)
_IDENTIFY_NAMES = (
    "excitation",
    "amplitude",
    "duration",
    "band",
    "speed_rad_s",
    "max_torque",
    "max_speed",
    "max_travel",
    "sync_period",
)


def _identify_opts(values: dict[str, Any]) -> IdentifyOptions:
    return _opts().IdentifyOptions(
        excitation=values["excitation"],
        amplitude_nm=values["amplitude"],
        duration_s=values["duration"],
        band_hz=_band(values["band"]),
        speed_rad_s=values["speed_rad_s"],
        loop_gain=values.get("loop_gain"),
        open_loop=bool(values.get("open_loop", False)),
        kp=values.get("kp"),
        ki=values.get("ki"),
        limits=_opts().safety_limits(
            values["max_torque"], values["max_speed"], values["max_travel"]
        ),
        sync_period_s=values["sync_period"],
    )


def identify_options(*, loop_options: bool = False) -> Callable[[F], F]:
    """Options of the excitation experiment, shared by identify, verify and tune.

    ``loop_options`` adds ``--loop-gain`` and ``--open-loop`` (the identify command's).
    """
    options = [
        click.option(
            "--excitation",
            type=click.Choice(_opts().EXCITATIONS),
            default="prbs",
            show_default=True,
            help="Signal injected as torque.",
        ),
        click.option(
            "--amplitude",
            type=_POSITIVE,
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
            type=_POSITIVE,
            metavar="NM",
            help="Bound of the torque demand (the drive's 0x6072 is set to it) [30 % of rated].",
        ),
        click.option(
            "--max-speed",
            type=_POSITIVE,
            default=60.0,
            show_default=True,
            metavar="RAD/S",
            help="Speed window: leaving it stops the experiment.",
        ),
        click.option(
            "--max-travel",
            type=_POSITIVE,
            default=62.8,
            show_default=True,
            metavar="RAD",
            help="Travel window from the start position.",
        ),
        click.option(
            "--sync-period",
            type=_POSITIVE,
            metavar="S",
            help="SYNC (capture) period of the experiment, s; a multiple of the drive's "
            "control period [as the drive has it].",
        ),
    ]
    names: tuple[str, ...] = _IDENTIFY_NAMES
    if loop_options:
        options += [
            click.option(
                "--loop-gain",
                type=click.FloatRange(0.0, 1.0, min_open=True),
                metavar="X",
                help="Run the experiment at X times the present speed-loop gains (restored after).",
            ),
            click.option(
                "--open-loop", is_flag=True, help="Cyclic synchronous torque instead of velocity."
            ),
            click.option(
                "--kp",
                type=click.FloatRange(min=0.0, min_open=True),
                metavar="NMS/RAD",
                help="Speed-loop Kp, N m s/rad: the drive's (a profile without gain objects) "
                "or the one closed-loop --from-csv data ran with.",
            ),
            click.option(
                "--ki",
                type=click.FloatRange(min=0.0),
                metavar="NM/RAD",
                help="Speed-loop Ki, N m/rad, with --kp [0].",
            ),
        ]
        names = (*names, "loop_gain", "open_loop", "kp", "ki")

    def decorate(func: F) -> F:
        return _group(func, options, names, "identify_opts", _identify_opts)

    return decorate


def csv_options(func: F) -> F:
    """Options of ``identify --from-csv`` data, handed over as ``csv`` (:class:`CsvOptions`)."""
    options = [
        click.option(
            "--feedback",
            "--feedback-side",
            "feedback",
            type=click.Choice(["motor", "load"]),
            default="motor",
            show_default=True,
            help="Speed sensor side of --from-csv data.",
        ),
        click.option(
            "--time-column",
            default="time_s",
            show_default=True,
            help="CSV column of the sample time, s.",
        ),
        click.option(
            "--sample-rate",
            "sample_rate_hz",
            type=_POSITIVE,
            help="CSV sample rate, Hz (instead of a time column).",
        ),
        click.option(
            "--torque-column",
            default="torque_nm",
            show_default=True,
            help="CSV column of the torque demand, N m.",
        ),
        click.option(
            "--speed-column",
            default="speed_rad_s",
            show_default=True,
            help="CSV column of the measured speed, rad/s.",
        ),
        click.option(
            "--injected-column",
            help="CSV column of the injected torque offset, N m "
            "(closed-loop data); without it the data are taken as open loop.",
        ),
        click.option(
            "--position-column",
            help="CSV column of the measured position, rad, differentiated into the speed "
            "(instead of --speed-column).",
        ),
        click.option(
            "--delimiter",
            default=",",
            show_default=True,
            help="CSV field separator (one character; \\t for a tab).",
        ),
        click.option(
            "--control-period",
            "control_period_s",
            type=float,
            metavar="S",
            help="Speed-loop period of closed-loop CSV data, s (with --kp).",
        ),
        click.option(
            "--current-loop-pole",
            "current_loop_pole_rad_s",
            type=float,
            metavar="RAD/S",
            help="Current-loop double pole of closed-loop CSV data, rad/s (with --kp).",
        ),
        click.option(
            "--loop-from-run",
            metavar="RUN",
            help="Take the speed loop of closed-loop CSV data from this run's capture.",
        ),
    ]
    names = (
        "feedback",
        "time_column",
        "sample_rate_hz",
        "torque_column",
        "speed_column",
        "injected_column",
        "position_column",
        "delimiter",
        "control_period_s",
        "current_loop_pole_rad_s",
        "loop_from_run",
    )

    def make(values: dict[str, Any]) -> CsvOptions:
        if values.get("delimiter") == "\\t":  # a tab is hard to type on a command line
            values = {**values, "delimiter": "\t"}
        return _opts().CsvOptions(**values)

    return _group(func, options, names, "csv", make)


def design_options(func: F) -> F:
    """Options of the compensator design (apply, tune), handed over as ``design``."""
    options = [
        click.option(
            "--compensator",
            type=click.Choice(_opts().COMPENSATOR_MODES),
            default="auto",
            show_default=True,
            help="Compensator to design.",
        ),
        click.option(
            "--notch-damping",
            type=click.FloatRange(0.05, 1.0),
            default=0.5,
            show_default=True,
            help="Pole damping of the notch.",
        ),
        click.option(
            "--allowance",
            type=click.FloatRange(0.0, _opts().MAX_ALLOWANCE),
            default=_opts().DEFAULT_ALLOWANCE,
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
    names = ("compensator", "notch_damping", "allowance", "exact_fir")
    return _group(func, options, names, "design", lambda v: _opts().DesignOptions(**v))


def verify_options(func: F) -> F:
    """Pass criteria of verify (and tune), handed over as ``verify_opts``."""
    options = [
        click.option(
            "--min-gm",
            "min_gm_db",
            type=float,
            default=8.0,
            show_default=True,
            metavar="DB",
            help="Smallest gain margin that passes.",
        ),
        click.option(
            "--min-pm",
            "min_pm_deg",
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
        click.option(
            "--min-drift",
            type=click.FloatRange(0.0, _opts().MAX_ALLOWANCE),
            default=None,
            metavar="FRACTION",
            help="Resonance drift either way over which the margins must hold to pass "
            f"[the design allowance, {_opts().DEFAULT_ALLOWANCE:g}].",
        ),
        click.option(
            "--model-only",
            is_flag=True,
            help="A margin the open-loop measurement cannot locate passes on the model "
            "alone (the verdict says so); without it, it fails as not measured.",
        ),
    ]
    names = (
        "min_gm_db",
        "min_pm_deg",
        "max_residual",
        "step_rad_s",
        "min_drift",
        "model_only",
    )
    return _group(func, options, names, "verify_opts", lambda v: _opts().VerifyOptions(**v))


def store_option(func: F) -> F:
    """Add ``--store``: make written values permanent (0x1010), as ``store``."""
    return click.option("--store", is_flag=True, help="Make the values permanent (0x1010).")(func)


def json_option(func: F) -> F:
    """Add ``--json``: print one JSON object on stdout for scripts."""
    return click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")(
        func
    )


def result_json_options(func: F) -> F:
    """Add ``--json`` (a summary) and ``--json-full`` (with the FRF arrays) as ``as_json``.

    The command receives ``as_json`` as ``None`` (text for people), ``"summary"`` or
    ``"full"``: the summary is the result without its arrays, which the run file
    holds in any case.
    """
    full = click.option(
        "--json-full",
        "as_json",
        flag_value="full",
        help="Print one JSON object with the FRF arrays too.",
    )
    summary = click.option(
        "--json",
        "as_json",
        flag_value="summary",
        help="Print one JSON object on stdout (a summary; the arrays are in the run file).",
    )
    return summary(full(func))


def complete_run_names(
    ctx: click.Context, param: click.Parameter, incomplete: str
) -> list[click.shell_completion.CompletionItem]:
    """Shell completion of a RUN argument: ``latest`` and the run names in the archive.

    Reads only the directory listing (file names), not the files, so that a TAB
    answers at once; the archive is ``--archive`` when it came before the argument,
    else ``SERVOTUNE_ARCHIVE`` or the default.
    """

    from click.shell_completion import CompletionItem

    archive = ctx.params.get("archive") or os.environ.get(ARCHIVE_ENVVAR) or DEFAULT_ARCHIVE_DIR
    try:
        names = sorted(
            (e.name[: -len(".mcap")] for e in os.scandir(archive) if e.name.endswith(".mcap")),
            reverse=True,  # newest first: the names start with their UTC time
        )
    except OSError:
        names = []
    return [CompletionItem(n) for n in ["latest", *names] if n.startswith(incomplete)]


def run_argument(func: F) -> F:
    """Add the ``RUN`` argument (a path, a run name, a unique prefix or ``latest``) as ``run``,
    with shell completion of the run names (:func:`complete_run_names`)."""
    return click.argument("run", shell_complete=complete_run_names)(func)


def archive_option(func: F) -> F:
    """Add ``--archive DIR`` (env ``SERVOTUNE_ARCHIVE``, default ``./servotune-runs``).

    The command receives it as the keyword argument ``archive`` (a
    :class:`pathlib.Path`).
    """
    return click.option(
        "--archive",
        "archive",
        type=click.Path(file_okay=False, path_type=Path),
        default=DEFAULT_ARCHIVE_DIR,
        envvar=ARCHIVE_ENVVAR,
        show_default=True,
        show_envvar=True,
        metavar="DIR",
        help="Directory of the run files.",
    )(func)
