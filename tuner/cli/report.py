"""``servotune report RUN [RUN ...] --out FILE.html [--png-dir DIR]``: one run or several."""

from __future__ import annotations

from pathlib import Path

import click

from tuner.cli.options import archive_option, complete_run_names


@click.command("report")
@click.argument(
    "runs", metavar="RUN...", nargs=-1, required=True, shell_complete=complete_run_names
)
@click.option(
    "--out",
    "-o",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    metavar="FILE.html",
    help="The HTML report to write (self-contained).",
)
@click.option(
    "--png-dir",
    type=click.Path(file_okay=False, path_type=Path),
    metavar="DIR",
    help="Also write each plot as a PNG into DIR.",
)
@archive_option
def report(runs: tuple[str, ...], out: Path, png_dir: Path | None, archive: Path) -> int:
    """Bode plots (FRF, model, compensator, loop with margins) and step responses of RUN.

    RUN is a file path, a run name, a unique prefix of one, or `latest`. The page
    opens with the verdict and the numbers that matter. Several RUNs are overlaid
    on shared axes (before/after a change, or several axes).
    Needs matplotlib (pip install 'servotune[plot]').
    """
    # Imported here: plotting pulls in scipy and matplotlib, which other commands do not need.
    from tuner.archive import read_run, resolve_run
    from tuner.report import require_matplotlib, write_report

    require_matplotlib()  # before reading a long run
    data = [read_run(resolve_run(archive, run)) for run in runs]
    written = write_report(data, out, png_dir)
    click.echo(
        f"wrote {written[0]}" + (f" and {len(written) - 1} PNGs" if len(written) > 1 else "")
    )
    return 0
