"""``servotune scan``: the nodes on the bus, their identity and the profile that fits."""

from __future__ import annotations

import time

import click

from drivers.bus import describe, open_bus, resolve_bus_config, shutdown_quietly
from drivers.errors import NodeNotFoundError
from drivers.scan import ANSWER_WINDOW_S, ScannedNode, scan_bus
from tuner.cli.formatting import emit_json
from tuner.cli.options import json_option


def _hex(value: int | None) -> str:
    return "-" if value is None else f"0x{value:08X}"


def _print(found: list[ScannedNode], elapsed_s: float) -> None:
    header = ("node", "vendor id", "product code", "revision", "device type", "NMT", "profile")
    rows = [
        (
            str(n.node),
            _hex(n.vendor_id),
            _hex(n.product_code),
            _hex(n.revision),
            _hex(n.device_type),
            n.nmt_state,
            n.profile or "- (generic-cia402)",
        )
        for n in found
    ]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        click.echo("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    click.echo(f"{len(found)} node(s) in {elapsed_s:.2f} s")


@click.command("scan")
@click.option("--interface", "-i", metavar="NAME", help="python-can interface.")
@click.option("--channel", "-c", metavar="CHANNEL", help="python-can channel.")
@click.option("--bitrate", "-b", type=click.IntRange(min=1), metavar="BIT/S", help="Bit rate.")
@click.option(
    "--wait",
    "wait_s",
    type=click.FloatRange(0.0, 600.0),
    default=0.0,
    show_default=True,
    metavar="S",
    help="Scan again until a node answers or S seconds have passed (drives still booting).",
)
@json_option
def scan(
    interface: str | None, channel: str | None, bitrate: int | None, wait_s: float, as_json: bool
) -> int:
    """List the nodes on the bus: identity, NMT state and matched profile.

    Every node id 1..127 is asked for 0x1000 (device type) at once; each node
    that answers is read for 0x1018 (vendor id, product code, revision). Nothing
    is written to any node.
    """
    config = resolve_bus_config(interface, channel, bitrate)
    bus = open_bus(interface, channel, bitrate)
    try:
        start = time.monotonic()
        found = scan_bus(bus)
        while not found and time.monotonic() - start < wait_s:
            found = scan_bus(bus)
        elapsed_s = time.monotonic() - start
    finally:
        shutdown_quietly(bus)
    if not found:
        raise NodeNotFoundError(
            f"no node answered on {describe(config)} (SDO read of 0x1000 on node ids "
            f"1..127, {ANSWER_WINDOW_S:g} s)"
        )
    if as_json:
        emit_json([n.as_dict() for n in found])
    else:
        _print(found, elapsed_s)
    return 0
