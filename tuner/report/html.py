"""The report page: the verdict first, the numbers that matter, the plots, the full table last.

Self-contained (images inline as data URIs, no scripts, no links out) and readable
printed (a print style sheet: no shadows, plots kept whole on a page).
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tuner.archive.reader import Run
from tuner.errors import InputError
from tuner.report.plots import Plot
from tuner.report.summary import headlines, verdict

#: Unit shown for a key by the end of its name (names carry units).
_UNITS = (
    ("_rad_s", "rad/s"),
    ("_hz", "Hz"),
    ("_db", "dB"),
    ("_deg", "deg"),
    ("_nm", "N m"),
    ("_s", "s"),
)

_STYLE = """
body{font-family:system-ui,sans-serif;max-width:62em;margin:1.5em auto;padding:0 1em;color:#222}
h1{font-size:1.4em;margin:0 0 .4em}
.banner{padding:.8em 1em;border-radius:6px;font-size:1.25em;font-weight:600;margin:.4em 0 1em}
.banner.passed{background:#e3f4e3;border:2px solid #2e7d32;color:#1b5e20}
.banner.failed{background:#fbe4e4;border:2px solid #c62828;color:#8e0000}
.banner.info{background:#eef2f8;border:2px solid #5c6f91;color:#2a3550}
.banner ul{font-size:.8em;font-weight:400;margin:.4em 0 0}
table{border-collapse:collapse;margin-bottom:1.2em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top;font-size:92%}
table.numbers{width:100%}table.numbers th{width:11em}
table.numbers td.value{font-weight:600;width:45%}
table.numbers td.meaning{color:#555}
td.num{font-family:ui-monospace,monospace}
.meta{color:#555;font-size:90%}
figure{margin:1.2em 0}
figcaption{font-size:90%;color:#444}
img{max-width:100%}
@media print{
 body{max-width:none;margin:0}
 .banner{-webkit-print-color-adjust:exact;print-color-adjust:exact}
 figure{break-inside:avoid;page-break-inside:avoid}
 details>summary{list-style:none}
}
"""


def _unit(key: str) -> str:
    leaf = key.rsplit(".", 1)[-1].split("[", 1)[0]
    for suffix, unit in _UNITS:
        if leaf.endswith(suffix):
            return unit
    return ""


def value_text(key: str, value: Any) -> str:
    """A table value as a person reads it: yes/no, hex object indices, numbers with units."""
    leaf = key.rsplit(".", 1)[-1]
    if isinstance(value, bool):
        return "yes" if value else "no"
    if value is None:
        return "-"
    if isinstance(value, int) and leaf == "index":
        return f"0x{value:04X}"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            return "-"
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        unit = _unit(key)
        return f"{text} {unit}" if unit else text
    return str(value)


def key_numbers(run: Run) -> list[tuple[str, str]]:
    """The full table: result scalars as (``kind.key``, text); arrays left out."""
    rows: list[tuple[str, str]] = []

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for key, item in value.items():
                walk(f"{prefix}.{key}", item)
        elif isinstance(value, list):
            if len(value) <= 4 and all(not isinstance(v, (Mapping, list)) for v in value):
                unit = _unit(prefix)
                text = ", ".join(value_text("", v) for v in value)
                rows.append((prefix, f"{text} {unit}" if unit else text))
            elif value and all(isinstance(v, Mapping) for v in value) and len(value) <= 12:
                for i, item in enumerate(value):
                    walk(f"{prefix}[{i}]", item)
        else:
            rows.append((prefix, value_text(prefix, value)))

    for kind, result in run.results.items():
        walk(kind, result)
    return rows


def _head(title: str) -> list[str]:
    return [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_STYLE}</style>",
        "</head><body>",
    ]


def _banner(run: Run) -> str:
    v = verdict(run)
    detail = "".join(f"<li>{html.escape(d)}</li>" for d in v.detail)
    items = f"<ul>{detail}</ul>" if detail else ""
    return f'<div class="banner {v.kind}" id="verdict">{html.escape(v.text)}{items}</div>'


def _numbers(run: Run) -> list[str]:
    rows = headlines(run)
    if not rows:
        return []
    out = ['<table class="numbers">']
    out += [
        f'<tr><th>{html.escape(h.label)}</th><td class="value">{html.escape(h.value)}</td>'
        f'<td class="meaning">{html.escape(h.meaning)}</td></tr>'
        for h in rows
    ]
    out.append("</table>")
    return out


def _meta_line(run: Run) -> str:
    meta = run.meta
    parts = [
        f"run {run.name}",
        f"node {meta.get('node')}",
        f"started {meta.get('started')}",
        f"status {run.status}",
        f"servotune {meta.get('tool_version')}",
    ]
    command = str(meta.get("command_line", meta.get("command", "")))
    return (
        f'<p class="meta">{html.escape(" · ".join(parts))}<br>'
        f"command: <code>{html.escape(command)}</code></p>"
    )


def _figures(plots: Sequence[Plot]) -> list[str]:
    out = []
    for plot in plots:
        data = base64.b64encode(plot.png).decode("ascii")
        caption = f"<br>{html.escape(plot.caption)}" if plot.caption else ""
        out.append(
            f'<figure><img alt="{html.escape(plot.title)}" src="data:image/png;base64,{data}">'
            f"<figcaption><b>{html.escape(plot.title)}</b>{caption}</figcaption></figure>"
        )
    return out


def _table(run: Run, heading: str) -> list[str]:
    rows = key_numbers(run)
    if not rows:
        return []
    out = [
        f"<details><summary>{html.escape(heading)} ({len(rows)} values)</summary>",
        "<table><tr><th>key</th><th>value</th></tr>",
    ]
    out += [
        f'<tr><td>{html.escape(k)}</td><td class="num">{html.escape(v)}</td></tr>' for k, v in rows
    ]
    out.append("</table></details>")
    return out


def render_html(run: Run, plots: list[Plot]) -> str:
    """One run's page: verdict banner, the numbers that matter, plots, the full table folded."""
    parts = _head(f"servotune report {run.name}")
    parts.append(f"<h1>servotune report: {html.escape(run.name)}</h1>")
    parts.append(_banner(run))
    parts += _numbers(run)
    parts.append(_meta_line(run))
    if not plots:
        parts.append("<p>This run holds no frequency responses or step captures to plot.</p>")
    parts += _figures(plots)
    parts += _table(run, "All recorded values")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def render_overlay_html(runs: Sequence[Run], plots: list[Plot]) -> str:
    """A page of several runs: each run's verdict and numbers, the overlaid plots, the tables."""
    names = ", ".join(r.name for r in runs)
    parts = _head(f"servotune report {names}")
    parts.append(f"<h1>servotune report: {len(runs)} runs compared</h1>")
    for run in runs:
        parts.append(f"<h2>{html.escape(run.name)}</h2>")
        parts.append(_banner(run))
        parts += _numbers(run)
    parts += _figures(plots)
    for run in runs:
        parts += _table(run, f"All recorded values of {run.name}")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report(
    runs: Run | Sequence[Run], out_html: Path, png_dir: Path | None = None
) -> list[Path]:
    """Write the HTML report of one run, or of several overlaid; return the files written.

    One run gives its own plots; several give the overlaid FRFs, loops and steps.
    Each plot is also written as ``png_dir/<run>-<plot>.png`` when ``png_dir`` is set.

    Raises
    ------
    InputError
        matplotlib is missing, or a file cannot be written.
    """
    from tuner.report.overlay import overlay_plots
    from tuner.report.plots import make_plots

    many = [runs] if isinstance(runs, Run) else list(runs)
    if len(many) == 1:
        plots = make_plots(many[0])
        page = render_html(many[0], plots)
        stem = many[0].name
    else:
        plots = overlay_plots(many)
        page = render_overlay_html(many, plots)
        stem = "overlay"
    written: list[Path] = []
    try:
        if png_dir is not None:
            png_dir.mkdir(parents=True, exist_ok=True)
            for plot in plots:
                path = png_dir / f"{stem}-{plot.name}.png"
                path.write_bytes(plot.png)
                written.append(path)
        out_html.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write the report: {exc}") from exc
    written.insert(0, out_html)
    return written
