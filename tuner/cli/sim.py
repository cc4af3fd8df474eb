"""``servotune sim``: run the virtual two-mass drive as a CAN node until stopped.

The node reacts to the host's SYNC (each SYNC advances its simulated time by
the communication cycle period), so the same node runs in real time on a bus
driven by a real-time host. Ends on Ctrl-C, SIGTERM or SIGHUP with exit code 130
(interrupted), after leaving the bus.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from types import FrameType

import click

from drivers.bus import NO_BUS_MESSAGE, open_bus, shutdown_quietly
from drivers.errors import BusError
from drivers.virtual.families import FAMILIES
from drivers.virtual.node import VirtualDrive
from drivers.virtual.plant import default_plant, load_plant
from tuner.errors import EXIT_INTERRUPTED

POLL_S = 0.1


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@click.command("sim")
@click.option("--interface", "-i", metavar="NAME", help="python-can interface (remote, ...).")
@click.option("--channel", "-c", metavar="CHANNEL", help="python-can channel.")
@click.option("--bitrate", "-b", type=click.IntRange(min=1), metavar="BIT/S", help="Bit rate.")
@click.option(
    "--node", "-n", type=click.IntRange(1, 127), default=1, show_default=True, help="Node id."
)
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
    help="Where stored parameters (0x1010) are kept across restarts.",
)
@click.option(
    "--emulate",
    type=click.Choice(sorted(FAMILIES)),
    metavar="FAMILY",
    help="Present a real drive family: its identity, vendor objects and units.",
)
def sim(
    interface: str | None,
    channel: str | None,
    bitrate: int | None,
    node: int,
    plant: Path | None,
    state_file: Path | None,
    emulate: str | None,
) -> int:
    """Run the virtual two-mass CiA 402 drive on a CAN bus until Ctrl-C.

    The drive advances its simulation by one communication cycle per SYNC
    from the host. Stored parameters survive a restart with --state-file.
    --emulate FAMILY makes it look like that family's drive (its identity,
    objects and units; Ingenia's two biquads run on the torque reference).
    Ctrl-C, SIGTERM and SIGHUP end it with exit code 130.
    """
    config = load_plant(plant) if plant is not None else default_plant()
    if threading.current_thread() is threading.main_thread():
        # A closed terminal (SIGHUP) or a service manager (SIGTERM) stops it like Ctrl-C.
        for name in ("SIGTERM", "SIGHUP"):
            if hasattr(signal, name):
                signal.signal(getattr(signal, name), _raise_interrupt)
    try:
        bus = open_bus(interface, channel, bitrate)
    except BusError as exc:
        if str(exc) == NO_BUS_MESSAGE:  # its hint at --sim makes no sense here
            raise BusError(
                "no CAN bus given: pass --interface and --channel "
                "(or set CAN_INTERFACE/CAN_CHANNEL or ~/.canrc)"
            ) from None
        raise
    try:
        with VirtualDrive(
            bus, node_id=node, plant=config, state_file=state_file, emulate=emulate
        ) as drive:
            try:  # from the banner on: a signal may come as soon as it is out
                as_family = f", emulating {emulate}" if emulate else ""
                click.echo(
                    f"servotune sim: node {node} on {bus.channel_info} "
                    f"(plant {plant.name if plant else 'paper.toml'}{as_family}); Ctrl-C to stop",
                )
                shown = ""
                while True:
                    if drive.bus_error is not None:
                        raise BusError(
                            f"node {node}: lost the CAN bus ({drive.bus_error}); the drive "
                            "faulted (torque off)"
                        )
                    status = f"NMT {drive.nmt_state}, CiA 402 {drive.state.name}"
                    if status != shown:
                        click.echo(f"node {node}: {status}")
                        shown = status
                    time.sleep(POLL_S)
            except KeyboardInterrupt:
                click.echo(f"node {node}: stopped after {drive.time_s:.3f} s simulated")
    finally:
        shutdown_quietly(bus)
    # Only a signal ends it: the exit code says "interrupted", as for every command.
    return EXIT_INTERRUPTED
