"""Printing results: one JSON object for scripts, or aligned text for people."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

import click
import numpy as np


def to_jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and non-finite floats to plain JSON values."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [to_jsonable(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no inf/NaN; null means "not defined" (e.g. no crossing)
    return value


def emit_json(obj: Mapping[str, Any] | list[Any]) -> None:
    """Print one JSON object on stdout."""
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
