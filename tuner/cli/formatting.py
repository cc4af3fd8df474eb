"""Printing results: one JSON object for scripts, or aligned text for people.

Text fits the terminal (``shutil.get_terminal_size``, which honours ``COLUMNS``):
values wrap at word boundaries under their column. Piped output without ``COLUMNS``
is not wrapped: one line a row, for grep and scripts. Verdicts and warnings are
coloured on a terminal; colour is off when the stream is piped or ``NO_COLOR`` is set.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import textwrap
from collections.abc import Iterable
from typing import Any

import click

from tuner.archive.format import to_jsonable
from tuner.commissioning.options import IdentifyOptions, VerifyOptions
from tuner.commissioning.results import Record

#: Width used when the terminal's cannot be known (not a terminal, no COLUMNS).
FALLBACK_COLUMNS = 100
#: Narrowest layout: below this the label column is not kept beside the values.
_MIN_VALUE_COLUMNS = 30


def terminal_columns() -> int:
    """Columns of the terminal (``COLUMNS`` wins), at least 40."""
    return max(40, shutil.get_terminal_size((FALLBACK_COLUMNS, 24)).columns)


def wrap_columns(err: bool = False) -> int | None:
    """Width to wrap a stream's text to: the terminal's, ``COLUMNS`` when piped, else none."""
    stream = sys.stderr if err else sys.stdout
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    if tty or os.environ.get("COLUMNS"):
        return terminal_columns()
    return None


def colour_enabled() -> bool | None:
    """``False`` when ``NO_COLOR`` is set, else ``None`` (click decides: on only on a TTY)."""
    return False if os.environ.get("NO_COLOR") else None


def styled(text: str) -> str:
    """``text`` with its verdict word coloured: PASSED green, FAILED/UNSTABLE red."""
    if text.startswith("PASSED"):
        return click.style("PASSED", fg="green", bold=True) + text[len("PASSED") :]
    for word in ("FAILED", "UNSTABLE"):
        if text.startswith(word):
            return click.style(word, fg="red", bold=True) + text[len(word) :]
    return text


def echo(text: str = "", err: bool = False) -> None:
    """Print a line; ANSI styles kept only on a terminal without ``NO_COLOR``."""
    click.echo(text, err=err, color=colour_enabled())


def warn(message: str) -> None:
    """Print ``warning: message`` on stderr, wrapped to the terminal, ``warning`` in yellow."""
    columns = wrap_columns(err=True)
    lines = textwrap.wrap(
        f"warning: {message}",
        width=columns if columns is not None else 1 << 30,
        subsequent_indent="  ",
        break_long_words=False,
        break_on_hyphens=False,
    )
    head = lines[0] if lines else "warning:"
    echo(click.style("warning:", fg="yellow", bold=True) + head[len("warning:") :], err=True)
    for line in lines[1:]:
        echo(line, err=True)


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


def table_lines(rows: Iterable[tuple[str, Any]], columns: int | None) -> list[str]:
    """``label  value`` rows laid out in ``columns``: values wrapped at word boundaries.

    A value's continuation lines start under the value column; when the labels
    leave less than :data:`_MIN_VALUE_COLUMNS`, values go on their own lines below
    their label, indented. No line is longer than ``columns`` unless one word is;
    ``columns`` ``None`` wraps nothing.
    """
    rows = list(rows)
    if columns is None:
        columns = 1 << 30
    width = max((len(label) for label, _ in rows), default=0)
    indent = 2 + width + 2
    beside = columns - indent >= _MIN_VALUE_COLUMNS
    out: list[str] = []
    for label, value in rows:
        text = " ".join(str(value).split()) or "-"
        if beside:
            wrapped = textwrap.wrap(
                text, width=columns - indent, break_long_words=False, break_on_hyphens=False
            )
            out.append(f"  {label.ljust(width)}  {wrapped[0]}")
            out += [" " * indent + line for line in wrapped[1:]]
        else:
            out.append(f"  {label}")
            out += textwrap.wrap(
                text,
                width=columns,
                initial_indent="    ",
                subsequent_indent="    ",
                break_long_words=False,
                break_on_hyphens=False,
            )
    return out


def emit_table(
    rows: Iterable[tuple[str, Any]], title: str | None = None, err: bool = False
) -> None:
    """Print ``label: value`` rows, aligned and wrapped to the terminal, for people.

    A value that starts with PASSED, FAILED or UNSTABLE has that word coloured.
    """
    rows = list(rows)
    if title:
        echo(title, err=err)
    width = max((len(label) for label, _ in rows), default=0)
    verdicts = {
        f"  {label.ljust(width)}  "
        for label, value in rows
        if str(value).startswith(("PASSED", "FAILED", "UNSTABLE"))
    }
    for line in table_lines(rows, wrap_columns(err)):
        prefix = next((p for p in verdicts if line.startswith(p)), None)
        echo(line if prefix is None else prefix + styled(line[len(prefix) :]), err=err)


def fmt(value: float | None, spec: str = ".4g", unit: str = "") -> str:
    """Format a number with its unit; ``None``/non-finite shows as ``-``."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    text = format(value, spec)
    return f"{text} {unit}".rstrip()


def motion_plan(
    identify: IdentifyOptions,
    verify: VerifyOptions | None = None,
    *,
    identifies: bool = True,
    writes: bool = False,
) -> list[tuple[str, str]]:
    """What a command will do to the axis, in words: the rows :func:`confirm_motion` shows.

    Parameters
    ----------
    identify : IdentifyOptions
        The excitation experiment (identify, and the open-loop measurement of verify).
    verify : VerifyOptions or None
        The verification's speed step, when the command verifies.
    identifies : bool
        The command runs the identification experiment (identify, tune).
    writes : bool
        The command writes the compensator and may change the gains (tune).
    """
    amplitude = (
        f"{identify.amplitude_nm:g} N m"
        if identify.amplitude_nm is not None
        else "5 % of the drive's rated torque"
    )
    mode = (
        f"cyclic synchronous torque (speed loop open), {identify.excitation} torque"
        if identify.open_loop
        else f"velocity control at {identify.speed_rad_s:g} rad/s with "
        f"{identify.excitation} torque added"
    )
    lim = identify.limits
    torque = f"{lim.torque_nm:g} N m" if lim.torque_nm is not None else "30 % of rated"
    travel = f"{lim.travel_rad:g} rad" if lim.travel_rad is not None else "unlimited"
    rows = [
        ("mode", mode),
        ("amplitude", amplitude),
        ("duration", f"{identify.duration_s:g} s of excitation (after 0.3 s settling)"),
        (
            "windows",
            f"torque demand <= {torque}, speed <= {lim.speed_rad_s:g} rad/s, travel <= "
            f"{travel} from the start; leaving one stops the axis",
        ),
    ]
    if identify.loop_gain is not None:
        rows.append(("gains", f"x{identify.loop_gain:g} during the experiment, restored after"))
    steps = []
    if identifies:
        steps.append("excitation, a short torque pulse (ring-down)")
    if writes:
        steps.append("compensator written (and gains that miss the margins lowered)")
    if verify is not None:
        steps.append(
            f"open-loop measurement, a speed step {identify.speed_rad_s:g} -> "
            f"{identify.speed_rad_s + verify.step_rad_s:g} rad/s, a load torque step"
        )
    rows.append(("steps", "; then ".join(steps)))
    rows.append(("after", "the drive is disabled (also on Ctrl-C, a fault or a lost bus)"))
    return rows
