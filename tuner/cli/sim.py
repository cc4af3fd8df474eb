"""``servotune sim``: run the virtual two-mass drive as a CAN node until stopped.

The node reacts to the host's SYNC (each SYNC advances its simulated time by
the communication cycle period), so the same node runs in real time on a bus
driven by a real-time host. Ends on Ctrl-C, SIGTERM or SIGHUP with exit code 130
(interrupted), after leaving the bus.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from pathlib import Path
from types import FrameType

import can
import click

from drivers.bus import NO_BUS_MESSAGE, open_bus, shutdown_quietly
from drivers.errors import BusError
from drivers.virtual.families import FAMILIES
from drivers.virtual.hub import BusHub
from drivers.virtual.node import VirtualDrive
from drivers.virtual.plant import default_plant, load_plant
from tuner.cli.options import node_list_option
from tuner.errors import EXIT_INTERRUPTED

POLL_S = 0.1


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def _state_file_of(state_file: Path | None, node: int, several: bool) -> Path | None:
    """One flash per node: with several nodes, ``FILE`` becomes ``FILE-stem.nodeN.suffix``."""
    if state_file is None or not several:
        return state_file
    return state_file.with_name(f"{state_file.stem}.node{node}{state_file.suffix}")


@click.command("sim")
@click.option("--interface", "-i", metavar="NAME", help="python-can interface (remote, ...).")
@click.option("--channel", "-c", metavar="CHANNEL", help="python-can channel.")
@click.option("--bitrate", "-b", type=click.IntRange(min=1), metavar="BIT/S", help="Bit rate.")
@node_list_option("Node id; several (1,2,3) run as separate drives, each with its own plant.")
@click.option(
    "--plant",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    metavar="FILE",
    help="Plant TOML file (default: the paper's test bench).",
)
@click.option(
    "--state-file",
    type=click.Path(dir_okay=False, path_type=Path),
    metavar="FILE",
    help="Where stored parameters (0x1010) are kept across restarts "
    "(several nodes: FILE's name gets .nodeN before its suffix).",
)
@click.option(
    "--emulate",
    metavar="FAMILY[,FAMILY...]",
    help="Present a real drive family: its identity, vendor objects and units "
    f"({', '.join(sorted(FAMILIES))}); one per --node, or one for all.",
)
def sim(
    interface: str | None,
    channel: str | None,
    bitrate: int | None,
    node: tuple[int, ...],
    plant: Path | None,
    state_file: Path | None,
    emulate: str | None,
) -> int:
    """Run the virtual two-mass CiA 402 drive on a CAN bus until Ctrl-C.

    The drive advances its simulation by one communication cycle per SYNC
    from the host. Stored parameters survive a restart with --state-file.
    Several --node ids host that many drives on the bus, each with its own
    plant (a copy of --plant) and state. --emulate FAMILY makes a drive look
    like that family's (its identity, objects and units; Ingenia's two biquads
    run on the torque reference). Ctrl-C, SIGTERM and SIGHUP end it with exit
    code 130.
    """
    families = _families(emulate, len(node))
    if threading.current_thread() is threading.main_thread():
        # A closed terminal (SIGHUP) or a service manager (SIGTERM) stops it like Ctrl-C.
        for name in ("SIGTERM", "SIGHUP"):
            if hasattr(signal, name):
                signal.signal(getattr(signal, name), _raise_interrupt)
    several = len(node) > 1
    with contextlib.ExitStack() as stack:
        drives: list[VirtualDrive] = []
        configs = [load_plant(plant) if plant is not None else default_plant() for _ in node]
        bus = _open(interface, channel, bitrate)
        stack.callback(shutdown_quietly, bus)
        label = str(bus.channel_info)
        # Several nodes read the one connection through a hub (drivers/virtual/hub.py).
        hub = BusHub(bus) if several else None
        for node_id, config, family in zip(node, configs, families, strict=True):
            node_bus: can.BusABC = bus if hub is None else hub.tap()
            drive = VirtualDrive(
                node_bus,
                node_id=node_id,
                plant=config,
                state_file=_state_file_of(state_file, node_id, several),
                emulate=family,
            )
            drives.append(stack.enter_context(drive))
        if hub is not None:
            stack.enter_context(hub)
        try:  # from the banner on: a signal may come as soon as it is out
            ids = ", ".join(str(n) for n in node)
            named = [f for f in families if f]
            as_family = f", emulating {', '.join(named)}" if named else ""
            click.echo(
                f"servotune sim: node{'s' if several else ''} {ids} on {label} "
                f"(plant {plant.name if plant else 'paper.toml'}{as_family}); Ctrl-C to stop",
            )
            shown = {d.node_id: "" for d in drives}
            while True:
                for drive in drives:
                    if drive.bus_error is not None:
                        raise BusError(
                            f"node {drive.node_id}: lost the CAN bus ({drive.bus_error}); "
                            "the drive faulted (torque off)"
                        )
                    status = f"NMT {drive.nmt_state}, CiA 402 {drive.state.name}"
                    if status != shown[drive.node_id]:
                        click.echo(f"node {drive.node_id}: {status}")
                        shown[drive.node_id] = status
                time.sleep(POLL_S)
        except KeyboardInterrupt:
            for drive in drives:
                click.echo(f"node {drive.node_id}: stopped after {drive.time_s:.3f} s simulated")
    # Only a signal ends it: the exit code says "interrupted", as for every command.
    return EXIT_INTERRUPTED


def _families(emulate: str | None, n_nodes: int) -> list[str | None]:
    """One family (or ``None``: servotune's own drive) per node, from ``--emulate``."""
    if emulate is None:
        return [None] * n_nodes
    names = [n.strip() for n in emulate.split(",")]
    for name in names:
        if name not in FAMILIES:
            raise click.BadParameter(
                f"unknown family {name!r} (choose from {', '.join(sorted(FAMILIES))})",
                param_hint="'--emulate'",
            )
    if len(names) == 1:
        return [names[0]] * n_nodes
    if len(names) != n_nodes:
        raise click.BadParameter(
            f"{len(names)} families for {n_nodes} nodes: give one, or one per --node",
            param_hint="'--emulate'",
        )
    return list(names)


def _open(interface: str | None, channel: str | None, bitrate: int | None) -> can.BusABC:
    try:
        return open_bus(interface, channel, bitrate)
    except BusError as exc:
        if str(exc) == NO_BUS_MESSAGE:  # its hint at --sim makes no sense here
            raise BusError(
                "no CAN bus given: pass --interface and --channel "
                "(or set CAN_INTERFACE/CAN_CHANNEL or ~/.canrc)"
            ) from None
        raise
