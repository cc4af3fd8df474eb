"""``servotune reset``: show the drive's fault, then clear it."""

from __future__ import annotations

from pathlib import Path

import click

from drivers.cia402.drive import FaultReset
from drivers.errors import DriveError
from tuner.cli.axes import single_axis
from tuner.cli.formatting import emit_json, emit_table
from tuner.cli.options import BusOptions, archive_option, bus_options, json_option
from tuner.commissioning.run import connect


def _print(node: int, result: FaultReset) -> None:
    rows = [("state", result.state_before)]
    if result.error_code is not None:
        rows.append(("error code 0x603F", result.error_text or "none"))
    rows += [("EMCY", f.text) for f in result.faults]
    emit_table(rows, title=f"node {node} before the reset")
    if result.state_before == "FAULT":
        outcome = "cleared" if result.cleared else "not cleared"
        click.echo(f"fault {outcome}: node {node} is in {result.state_after}")
    else:
        click.echo(f"no fault to clear: node {node} is in {result.state_after}")


@click.command("reset")
@bus_options
@archive_option
@json_option
def reset(bus: list[BusOptions], archive: Path, as_json: bool) -> int:
    """Show the drive's fault (error code 0x603F, EMCYs seen), then clear it.

    Sends the CiA 402 fault reset only to a drive in FAULT; a drive in any other
    state is left alone. Exit code 0 when the drive ends in SWITCH ON DISABLED,
    3 otherwise.
    """
    with connect(single_axis(bus, "reset"), archive) as drive:
        result = drive.clear_fault()
        node = drive.node_id
    if as_json:
        emit_json({"node": node, **result.to_dict()})
    else:
        _print(node, result)
    if not result.cleared:
        why = f": {result.problem}" if result.problem else ""
        raise DriveError(f"node {node} is in {result.state_after}, not SWITCH ON DISABLED{why}")
    return 0
