"""Options shared by every drive command, defined once (architecture.md).

``@bus_options`` adds ``--interface --channel --bitrate --node --profile --sim
--sim-plant`` to a click command and hands the command one :class:`BusOptions`
as the keyword argument ``bus``. ``@json_option`` adds ``--json`` as ``as_json``.
Values not given are left ``None`` so that python-can's own configuration
(``~/.canrc``, ``CAN_INTERFACE``, ``CAN_CHANNEL``) can fill them later.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import click

from tuner.archive.format import ARCHIVE_ENVVAR, DEFAULT_ARCHIVE_DIR

F = TypeVar("F", bound=Callable[..., Any])


@dataclass(frozen=True)
class BusOptions:
    """Where the drive is: a CAN bus and node, or the in-process virtual drive.

    Attributes
    ----------
    interface, channel : str or None
        python-can interface name and channel; ``None`` defers to python-can's
        configuration.
    bitrate : int or None
        Bit rate in bit/s, ``None`` to leave the interface's setting.
    node : int
        CANopen node id, 1..127.
    profile : str or None
        Name of a shipped drive profile or path of a profile TOML file.
    sim : bool
        Start the virtual drive in this process on a private ``virtual`` bus.
    sim_plant : pathlib.Path or None
        Plant TOML file of the virtual drive (only with ``sim``).
    """

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    node: int = 1
    profile: str | None = None
    sim: bool = False
    sim_plant: Path | None = None

    def drive_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`drivers.cia402.open_drive` for these options."""
        return {
            "interface": self.interface,
            "channel": self.channel,
            "bitrate": self.bitrate,
            "node": self.node,
            "profile": self.profile,
            "sim": self.sim,
            "sim_plant": self.sim_plant,
        }


_BUS_OPTION_NAMES = ("interface", "channel", "bitrate", "node", "profile", "sim", "sim_plant")


def bus_options(func: F) -> F:
    """Add the shared bus options to a click command (see module docstring)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        values = {name: kwargs.pop(name) for name in _BUS_OPTION_NAMES}
        if values["sim_plant"] is not None and not values["sim"]:
            raise click.UsageError("--sim-plant needs --sim")
        if values["sim"] and (values["interface"] or values["channel"]):
            raise click.UsageError("--sim runs its own bus: drop --interface/--channel")
        kwargs["bus"] = BusOptions(**values)
        return func(*args, **kwargs)

    decorators = [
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
    for decorator in reversed(decorators):
        wrapper = decorator(wrapper)
    return wrapper  # type: ignore[return-value]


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
