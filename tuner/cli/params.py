"""``servotune params save FILE`` / ``params load FILE``: the tuning objects to a file and back."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from tuner.cli.axes import single_axis
from tuner.cli.formatting import emit_json, emit_table, fmt
from tuner.cli.options import archive_option, bus_options, json_option, store_option
from tuner.commissioning.options import BusOptions
from tuner.commissioning.params import load_params, read_params_file, save_params
from tuner.commissioning.run import connect, drive_run


@click.group("params")
def params() -> None:
    """Save the drive's tuning objects to a TOML file, or load them back."""


@params.command("save")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@bus_options
@archive_option
@json_option
def save(file: Path, bus: list[BusOptions], archive: Path, as_json: bool) -> int:
    """Write the profile's tuning objects (gains, compensator) and the identity to FILE."""
    with connect(single_axis(bus, "params save"), archive) as drive:
        result = save_params(drive, file)
    if as_json:
        emit_json(result)
    else:
        rows = [(name, fmt(value, ".9g")) for name, value in result.parameters.items()]
        emit_table(rows, f"node {result.node} (profile {result.profile}) -> {result.file}")
    return 0


@params.command("load")
@click.argument("file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@bus_options
@archive_option
@json_option
@store_option
def load(file: Path, bus: list[BusOptions], archive: Path, as_json: bool, store: bool) -> int:
    """Write the values of FILE into the drive (same drive family only), read them back.

    Refused before any write when FILE was saved from another drive family,
    names objects the profile lacks or holds values out of range. The writes
    go in the safe order (compensator off while its coefficients change) and
    the previous values are restored if one fails.
    """
    content = read_params_file(file)  # a bad file fails before the bus is opened
    with drive_run("params-load", single_axis(bus, "params load"), archive, sys.argv) as (
        drive,
        run,
    ):
        result = load_params(drive, run, content, str(file), store=store)
    if as_json:
        emit_json(result)
    else:
        rows = [(name, fmt(value, ".9g")) for name, value in result.parameters.items()]
        rows.append(("stored", "yes (0x1010)" if result.stored else "no"))
        emit_table(rows, f"node {result.node} <- {result.file} (run {result.run})")
    return 0
