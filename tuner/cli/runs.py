"""``servotune runs list|show|export|recover``: the archive of run files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

# The archive's reader (numpy, mcap, python-can) is imported in the commands' bodies:
# a TAB completion of a run name loads this module and needs none of it.
from tuner.cli.options import archive_option, json_option, run_argument
from tuner.errors import InputError

_SHOW_PARAMETER_ROWS = 40


@click.group("runs")
def runs() -> None:
    """The archive of run files: list, show, export, recover.

    RUN is a file path, a run name, a unique prefix of one, or `latest`.
    """


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip()]
    lines += [
        "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows
    ]
    return "\n".join(lines)


@runs.command("list")
@archive_option
@json_option
def list_command(archive: Path, as_json: bool) -> int:
    """List the runs in the archive, oldest first."""
    from tuner.archive import list_runs

    summaries = list_runs(archive)
    if as_json:
        click.echo(json.dumps([s.as_json() for s in summaries]))
        return 0
    if not summaries:
        click.echo(f"no runs in {archive}")
        return 0
    rows = [
        [s.run, s.command, "-" if s.node is None else str(s.node), s.started, s.result, s.summary]
        for s in summaries
    ]
    click.echo(_table(rows, ["RUN", "COMMAND", "NODE", "STARTED", "RESULT", "SUMMARY"]))
    return 0


def _scalars(obj: dict[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    """Flatten a result to key/value text, leaving out long arrays (the FRF data)."""
    items: list[tuple[str, str]] = []
    for key, value in obj.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            items += _scalars(value, f"{name}.")
        elif isinstance(value, list) and len(value) > 8:
            items.append((name, f"[{len(value)} values]"))
        elif isinstance(value, list):
            items.append((name, "[" + ", ".join(_short(v) for v in value) + "]"))
        else:
            items.append((name, _short(value)))
    return items


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return json.dumps(value) if isinstance(value, (dict, list)) else str(value)


@runs.command("show")
@run_argument
@archive_option
@json_option
def show_command(run: str, archive: Path, as_json: bool) -> int:
    """Show one run's metadata, drive snapshot, captures and results."""
    from tuner.archive import read_run, resolve_run
    from tuner.archive.format import to_jsonable

    data = read_run(resolve_run(archive, run))
    captures: dict[str, dict[str, Any]] = {
        name: {
            "samples": c.n_samples,
            "sample_period_s": c.sample_period_s,
            "signals": list(c.signals),
            "meta": c.meta,
        }
        for name, c in data.captures.items()
    }
    if as_json:
        obj = {
            "run": data.name,
            "path": str(data.path),
            "status": data.status,
            "meta": data.meta,
            "end": data.end,
            "identity": data.identity,
            "parameters": data.parameters,
            "captures": captures,
            "results": data.results,
        }
        click.echo(json.dumps(to_jsonable(obj)))
        return 0
    meta = data.meta
    click.echo(f"run       {data.name}")
    click.echo(f"file      {data.path}")
    click.echo(f"command   {meta.get('command_line', meta.get('command'))}")
    click.echo(f"node      {meta.get('node')}")
    click.echo(f"started   {meta.get('started')} on {meta.get('host')}")
    click.echo(f"version   servotune {meta.get('tool_version')}")
    end = data.end or {}
    error = f" ({end['error']})" if end.get("error") else ""
    click.echo(f"status    {data.status}, exit code {end.get('exit_code')}{error}")
    if data.identity:
        ident = ", ".join(f"{k}={v}" for k, v in data.identity.items())
        click.echo(f"identity  {ident}")
    for tag, params in data.parameters.items():
        click.echo(f"parameters ({tag}): {len(params)}")
        for key, value in list(params.items())[:_SHOW_PARAMETER_ROWS]:
            click.echo(f"  {key} = {value}")
    for name, c in captures.items():
        click.echo(
            f"capture   {name}: {c['samples']} samples at {c['sample_period_s'] * 1e3:g} ms "
            f"({', '.join(c['signals'])})"
        )
    for kind, result in data.results.items():
        click.echo(f"result    {kind}")
        for key, value in _scalars(result):
            click.echo(f"  {key} = {value}")
    return 0


@runs.command("export")
@run_argument
@click.option(
    "--samples",
    type=click.Path(dir_okay=False, path_type=Path),
    metavar="FILE.csv",
    help="Write the samples of one capture to a CSV file.",
)
@click.option("--capture", metavar="NAME", help="Which capture (when the run holds several).")
@click.option(
    "--frames",
    type=click.Path(dir_okay=False, path_type=Path),
    metavar="FILE.log|.asc|.blf",
    help="Write the CAN frames (candump .log, Vector .asc or .blf).",
)
@archive_option
def export_command(
    run: str, samples: Path | None, capture: str | None, frames: Path | None, archive: Path
) -> int:
    """Export a run's samples to CSV and/or its CAN frames to a CAN log file."""
    from tuner.archive import resolve_run
    from tuner.archive.export import export_frames, export_samples_csv

    if samples is None and frames is None:
        raise InputError("runs export needs --samples FILE.csv and/or --frames FILE.log")
    if capture is not None and samples is None:
        raise InputError("--capture needs --samples")
    path = resolve_run(archive, run)
    if samples is not None:
        name, rows = export_samples_csv(path, samples, capture)
        click.echo(f"wrote {rows} samples of capture {name} to {samples}")
    if frames is not None:
        count = export_frames(path, frames)
        click.echo(f"wrote {count} frames to {frames}")
    return 0


@runs.command("recover")
@run_argument
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    metavar="FILE",
    help="The new file (default <run>-recovered.mcap next to it).",
)
@archive_option
def recover_command(run: str, out: Path | None, archive: Path) -> int:
    """Make a valid copy of a truncated run file (a run that was killed)."""
    from tuner.archive import read_run, recover_run, resolve_run

    path = resolve_run(archive, run)
    target = recover_run(path, out)
    data = read_run(target)
    samples = sum(c.n_samples for c in data.captures.values())
    click.echo(
        f"recovered {path.name} into {target}: {len(data.results)} results, "
        f"{samples} samples in {len(data.captures)} captures"
    )
    return 0
