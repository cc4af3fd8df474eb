"""The report of a run (or several overlaid): plots and one self-contained HTML page.

* :mod:`tuner.report.data`: what is read from a run (FRFs, model curves, crossings).
* :mod:`tuner.report.summary`: the verdict and the numbers that matter, in words.
* :mod:`tuner.report.plots` / :mod:`tuner.report.overlay`: the figures (matplotlib,
  the ``plot`` extra, imported lazily with the Agg canvas).
* :mod:`tuner.report.html`: the page and :func:`write_report`.
"""

from __future__ import annotations

from tuner.report.data import (
    MISSING_MATPLOTLIB,
    Crossings,
    Frf,
    all_crossings,
    compensator_frf,
    crossovers,
    frf_from,
    model_frf,
    require_matplotlib,
)
from tuner.report.html import key_numbers, render_html, render_overlay_html, write_report
from tuner.report.plots import Plot, make_plots
from tuner.report.summary import Headline, Verdict, headlines, verdict

__all__ = [
    "MISSING_MATPLOTLIB",
    "Crossings",
    "Frf",
    "Headline",
    "Plot",
    "Verdict",
    "all_crossings",
    "compensator_frf",
    "crossovers",
    "frf_from",
    "headlines",
    "key_numbers",
    "make_plots",
    "model_frf",
    "render_html",
    "render_overlay_html",
    "require_matplotlib",
    "verdict",
    "write_report",
]
