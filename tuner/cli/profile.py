"""``servotune profile new --eds FILE``: a profile skeleton for a drive that is not shipped."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from drivers.eds import read_device_description
from drivers.profile import parse_profile
from drivers.profile_skeleton import render_skeleton
from tuner.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@click.group("profile")
def profile() -> None:
    """Profiles of drives: write a skeleton from an EDS/XDF file."""


@profile.command("new")
@click.option(
    "--eds",
    "eds",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    metavar="FILE",
    help="The drive's object dictionary: EDS/DCF (CiA 306) or Ingenia XDF.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    metavar="FILE",
    help="Write the profile here (refused if it exists) instead of to stdout.",
)
@click.option("--name", metavar="NAME", help="Profile name [from the product name].")
def new(eds: Path, out: Path | None, name: str | None) -> int:
    """Write a profile skeleton: identity, standard objects, vendor objects to confirm.

    Vendor objects whose names look like speed-loop gains or torque/current
    reference filters are written as commented entries: confirm each against
    the vendor's manual (unit, scale) and uncomment it. Use the result with
    --profile FILE.
    """
    text = render_skeleton(read_device_description(eds), name)
    # What is written must load: a skeleton that does not is a bug here, not the user's.
    parse_profile(tomllib.loads(text), out)
    if out is None:
        click.echo(text, nl=False)
        return 0
    try:
        with out.open("x", encoding="utf-8") as file:
            file.write(text)
    except FileExistsError:
        raise InputError(f"{out} exists: choose another --out or remove it") from None
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
    click.echo(f"wrote {out}: check the commented entries, then use --profile {out}", err=True)
    return 0
