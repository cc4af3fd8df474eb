"""Several axes in one command (``--node 1,2,3``): one after another, a summary at the end.

Each axis runs the whole single-node command (its own connection and run file);
the drive link's context disables that drive before the next axis is touched, so
no two axes ever move at once. A failure on one axis is reported and the next
axis runs, unless the bus itself failed, an axis could not be confirmed disabled
(then the rest are not tried) or the user interrupted. The exit code is the worst
of the axes' codes.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import click

from drivers.errors import BusError, DriveError, DriveStateUnknownError
from drivers.nmt import enter_pre_operational
from tuner.archive.format import to_jsonable
from tuner.cli.formatting import emit_json
from tuner.commissioning.options import BusOptions
from tuner.commissioning.results import Record
from tuner.errors import EXIT_INTERRUPTED, InputError, exit_code_for, one_line_message

#: Runs the command on one axis; returns its exit code and its result (an object
#: with ``as_dict()`` or a JSON-ready mapping).
RunOne = Callable[[BusOptions], tuple[int, Any]]


def single_axis(buses: Sequence[BusOptions], what: str) -> BusOptions:
    """The one axis of a command that takes one ``--node``; InputError for several."""
    if len(buses) != 1:
        raise InputError(f"{what} takes one --node, got {', '.join(str(b.node) for b in buses)}")
    return buses[0]


def _mode(as_json: str | bool | None) -> str:
    return as_json if isinstance(as_json, str) else "full"


def _as_dict(result: Any, mode: str = "full") -> dict[str, Any]:
    if isinstance(result, Record):
        data = result.as_dict(full=mode != "summary")
    else:
        data = result.as_dict() if hasattr(result, "as_dict") else dict(result)
    return dict(to_jsonable(data))


def _verdict(code: int) -> str:
    return {0: "ok", 1: "verification failed"}.get(code, f"exit {code}")


def for_each_axis(
    buses: Sequence[BusOptions],
    as_json: str | bool | None,
    run_one: RunOne,
    show: Callable[[Any], None],
    *,
    quiet_after: bool = False,
) -> int:
    """Run a command on each axis of ``buses`` in turn; print and return the worst exit code.

    Parameters
    ----------
    buses : sequence of BusOptions
        One per axis, in the order given on the command line.
    as_json : str, bool or None
        Print JSON: one object for one axis (as before), a list of objects (each
        with ``node``) for several; ``"summary"`` leaves a result's arrays out
        (``--json``), ``"full"`` or ``True`` keeps them.
    run_one : callable
        The command on one axis: returns (exit code, result).
    show : callable
        Prints one axis's result for people.
    quiet_after : bool
        The command runs experiments: put each axis into NMT PRE-OPERATIONAL
        after it (its PDOs stop) before the next axis starts. Read-only
        commands leave the NMT state alone.

    Returns
    -------
    int
        The worst exit code (0 < 1 < 2 < 3 < 70 < 130).
    """
    if len(buses) == 1:  # the single-node command as it always was: errors propagate
        code, result = run_one(buses[0])
        emit_json(result, _mode(as_json)) if as_json else show(result)
        return code
    objects: list[dict[str, Any]] = []
    rows: list[tuple[str, str, str]] = []
    worst = 0
    stop_reason: str | None = None
    for bus in buses:
        if stop_reason is not None:
            objects.append({"node": bus.node, "error": stop_reason, "exit_code": None})
            rows.append((str(bus.node), stop_reason, "-"))
            continue
        if not as_json:
            click.echo(f"== node {bus.node} ==")
        try:
            try:
                code, result = run_one(bus)
            except BusError:
                raise  # no bus to send on
            except BaseException:
                if quiet_after:
                    _quiet(bus)
                raise
            if quiet_after:
                _quiet(bus)
        except (Exception, KeyboardInterrupt) as exc:
            code = exit_code_for(exc)
            if code == 70 and ("--debug" in sys.argv or os.environ.get("SERVOTUNE_DEBUG")):
                traceback.print_exc()
            message = one_line_message(exc).removeprefix("error: ")
            click.echo(f"error: node {bus.node}: {message}", err=True)
            objects.append({"node": bus.node, "error": message, "exit_code": code})
            rows.append((str(bus.node), f"error (exit {code}): {message}", "-"))
            worst = max(worst, code)
            if isinstance(exc, KeyboardInterrupt):
                stop_reason = "not run (interrupted)"
            elif isinstance(exc, BusError):
                stop_reason = "not run (the bus failed)"
            elif isinstance(exc, DriveStateUnknownError):
                # Never two axes moving at once: one that may still be enabled stops the rest.
                stop_reason = f"not run (node {bus.node} may still be enabled)"
            continue
        data = _as_dict(result, _mode(as_json))
        if "node" not in data:
            data = {"node": bus.node, **data}
        objects.append(data)
        if not as_json:
            show(result)
        rows.append((str(bus.node), _verdict(code), str(data.get("run") or "-")))
        worst = max(worst, code)
    if as_json:
        emit_json(objects)
    else:
        _summary(rows)
    return EXIT_INTERRUPTED if stop_reason == "not run (interrupted)" else worst


def _quiet(bus: BusOptions) -> None:
    """Leave the axis silent (NMT PRE-OPERATIONAL) before the next one starts.

    The experiment left it disabled but OPERATIONAL, sending its TPDOs on every
    SYNC of the next axis. A private ``--sim`` drive needs nothing; a failure
    here is the next axis's to report.
    """
    if bus.sim:
        return
    with contextlib.suppress(DriveError):
        enter_pre_operational(bus.interface, bus.channel, bus.bitrate, bus.node)


def _summary(rows: list[tuple[str, str, str]]) -> None:
    header = ("node", "result", "run")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(3)]
    click.echo("summary")
    for row in [header, *rows]:
        click.echo("  " + "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
