"""The option groups of the commands, each defined once, each handing over one typed object.

* ``@bus_options``: ``--interface --channel --bitrate --node --profile --sim
  --sim-plant`` as ``bus`` (:class:`~tuner.commissioning.options.BusOptions`). Values
  not given are left ``None`` so that python-can's own configuration (``~/.canrc``,
  ``CAN_INTERFACE``, ``CAN_CHANNEL``) can fill them later.
* ``@identify_options()``: the excitation experiment and its safety windows as
  ``identify_opts`` (:class:`~tuner.commissioning.options.IdentifyOptions`);
  ``loop_options=True`` adds ``--loop-gain`` and ``--open-loop`` (``identify`` only).
* ``@csv_options``: the columns of ``identify --from-csv`` as ``csv``.
* ``@design_options``: ``--compensator --notch-damping --allowance --exact-fir`` as
  ``design`` (:class:`~tuner.commissioning.options.DesignOptions`).
* ``@verify_options``: the pass criteria (``--min-gm --min-pm --max-residual
  --min-drift --model-only``) and the speed step as ``verify_opts``.
* ``@json_option`` adds ``--json`` as ``as_json``, ``@archive_option`` ``--archive``,
  ``@store_option`` ``--store`` (apply, tune).

The objects check their values (finite, in range) and raise
:class:`tuner.errors.InputError`, which the CLI prints as one ``error:`` line.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from tuner.archive.format import ARCHIVE_ENVVAR, DEFAULT_ARCHIVE_DIR
from tuner.commissioning.options import (
    COMPENSATOR_MODES,
    DEFAULT_ALLOWANCE,
    EXCITATIONS,
    MAX_ALLOWANCE,
    BusOptions,
    CsvOptions,
    DesignOptions,
    IdentifyOptions,
    VerifyOptions,
    safety_limits,
)

F = TypeVar("F", bound=Callable[..., Any])


_BUS_OPTION_NAMES = ("interface", "channel", "bitrate", "node", "profile", "sim", "sim_plant")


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
        click.option(
            "--node",
            "-n",
            type=click.IntRange(1, 127),
            default=1,
            show_default=True,
            help="CANopen node id of the drive.",
        ),
        click.option(
            "--profile",
            "-p",
            metavar="NAME|FILE",
            help="Drive profile: a shipped name (virtual, generic-cia402) or a TOML file.",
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
    ]
    return _group(func, options, _BUS_OPTION_NAMES, "bus", lambda v: BusOptions(**v))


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
)


def _identify_opts(values: dict[str, Any]) -> IdentifyOptions:
    return IdentifyOptions(
        excitation=values["excitation"],
        amplitude_nm=values["amplitude"],
        duration_s=values["duration"],
        band_hz=_band(values["band"]),
        speed_rad_s=values["speed_rad_s"],
        loop_gain=values.get("loop_gain"),
        open_loop=bool(values.get("open_loop", False)),
        limits=safety_limits(values["max_torque"], values["max_speed"], values["max_travel"]),
    )


def identify_options(*, loop_options: bool = False) -> Callable[[F], F]:
    """Options of the excitation experiment, shared by identify, verify and tune.

    ``loop_options`` adds ``--loop-gain`` and ``--open-loop`` (the identify command's).
    """
    options = [
        click.option(
            "--excitation",
            type=click.Choice(EXCITATIONS),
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
        ]
        names = (*names, "loop_gain", "open_loop")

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
            "--kp",
            "kp_nm_s_rad",
            type=float,
            metavar="N_M_S/RAD",
            help="Speed-loop Kp during closed-loop CSV data.",
        ),
        click.option(
            "--ki",
            "ki_nm_rad",
            type=float,
            metavar="N_M/RAD",
            help="Speed-loop Ki during closed-loop CSV data [0].",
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
        "kp_nm_s_rad",
        "ki_nm_rad",
        "control_period_s",
        "current_loop_pole_rad_s",
        "loop_from_run",
    )

    def make(values: dict[str, Any]) -> CsvOptions:
        if values.get("delimiter") == "\\t":  # a tab is hard to type on a command line
            values = {**values, "delimiter": "\t"}
        return CsvOptions(**values)

    return _group(func, options, names, "csv", make)


def design_options(func: F) -> F:
    """Options of the compensator design (apply, tune), handed over as ``design``."""
    options = [
        click.option(
            "--compensator",
            type=click.Choice(COMPENSATOR_MODES),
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
            type=click.FloatRange(0.0, MAX_ALLOWANCE),
            default=DEFAULT_ALLOWANCE,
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
    return _group(func, options, names, "design", lambda v: DesignOptions(**v))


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
            type=click.FloatRange(0.0, MAX_ALLOWANCE),
            default=None,
            metavar="FRACTION",
            help="Resonance drift either way over which the margins must hold to pass "
            f"[the design allowance, {DEFAULT_ALLOWANCE:g}].",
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
    return _group(func, options, names, "verify_opts", lambda v: VerifyOptions(**v))


def store_option(func: F) -> F:
    """Add ``--store``: make written values permanent (0x1010), as ``store``."""
    return click.option("--store", is_flag=True, help="Make the values permanent (0x1010).")(func)


def json_option(func: F) -> F:
    """Add ``--json``: print one JSON object on stdout for scripts."""
    return click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")(
        func
    )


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
