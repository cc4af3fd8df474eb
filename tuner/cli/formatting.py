"""Printing results: one JSON object for scripts, or aligned text for people."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

import click

from tuner.archive.format import to_jsonable
from tuner.commissioning.results import Record


def emit_json(obj: Any, mode: str | None = "full") -> None:
    """Print one JSON object on stdout (a mapping, a list, or a result with ``as_dict()``).

    Parameters
    ----------
    obj
        What to print.
    mode
        ``"summary"`` (``--json``): a result without its arrays (the FRFs, kept in
        the run file); ``"full"`` (``--json-full``, and anything not a result): all.
    """
    if isinstance(obj, Record):
        obj = obj.as_dict(full=mode != "summary")
    elif hasattr(obj, "as_dict"):
        obj = obj.as_dict()
    click.echo(json.dumps(to_jsonable(obj), indent=2, sort_keys=False))


def emit_table(rows: Iterable[tuple[str, Any]], title: str | None = None) -> None:
    """Print ``label: value`` rows, aligned, for people."""
    rows = list(rows)
    if title:
        click.echo(title)
    width = max((len(label) for label, _ in rows), default=0)
    for label, value in rows:
        click.echo(f"  {label.ljust(width)}  {value}")


def fmt(value: float | None, spec: str = ".4g", unit: str = "") -> str:
    """Format a number with its unit; ``None``/non-finite shows as ``-``."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    text = format(value, spec)
    return f"{text} {unit}".rstrip()
