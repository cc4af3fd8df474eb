"""Several runs on one set of axes: before/after a change, or several axes of a machine."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tuner.archive.reader import Run
from tuner.report.data import figure_class, frf_from, model_frf, number
from tuner.report.plots import Plot, _bode_axes, _event_index, _png, _time_axis

_FIG_SIZE_IN = (8.0, 6.0)


def _label(run: Run) -> str:
    return f"{run.name} (node {run.meta.get('node', '?')})"


def overlay_plots(runs: Sequence[Run]) -> list[Plot]:
    """The FRFs, the open loops and the speed steps of ``runs``, each kind on one figure.

    Raises
    ------
    InputError
        matplotlib is not installed.
    """
    figure = figure_class()
    plots: list[Plot] = []
    for kind, key, name, title, what in (
        (
            "identify",
            "frf",
            "frf",
            "Identified frequency responses",
            "speed per torque, (rad/s)/(N m)",
        ),
        ("verify", "open_loop", "loop", "Measured open loops", "loop gain with the compensator"),
    ):
        curves = [(r, frf_from(r.results.get(kind, {}).get(key))) for r in runs]
        shown = [(r, f) for r, f in curves if f is not None]
        if not shown:
            continue
        fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
        mag_ax, ph_ax, _ = _bode_axes(fig, False)
        for i, (run, frf) in enumerate(shown):
            colour = f"C{i % 10}"
            mag_ax.plot(frf.freq_hz, frf.magnitude_db, "-", lw=1.0, color=colour, label=_label(run))
            # Each run's measured phase beside its own model: no 360 deg slips from noise.
            result = run.results.get(kind, {})
            model = (
                model_frf(result, frf.freq_hz)
                if kind == "identify"
                else frf_from(result.get("model_open_loop"))
            )
            ph_ax.plot(frf.freq_hz, frf.phase_near(model), "-", lw=1.0, color=colour)
            res = number(run.results.get("identify", {}), "resonance_hz")
            if res is not None:
                for ax in (mag_ax, ph_ax):
                    ax.axvline(res, ls="--", lw=0.8, color=colour)
        if kind == "verify":
            mag_ax.axhline(0.0, color="k", lw=0.8)
        mag_ax.legend(loc="lower left", fontsize=8)
        fig.suptitle(f"{title}: {len(shown)} runs overlaid")
        caption = f"{what}; one colour per run, dashed lines at each run's identified resonance."
        plots.append(Plot(name, title, _png(fig), caption))
    steps = [(r, r.captures.get("step")) for r in runs]
    shown_steps = [(r, c) for r, c in steps if c is not None and "speed_rad_s" in c.signals]
    if shown_steps:
        fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
        ax = fig.subplots(1, 1)
        for i, (run, capture) in enumerate(shown_steps):
            t = _time_axis(capture)
            event = _event_index(capture)
            t0 = t[event] if event is not None else t[0]
            keep = t >= t0 - 0.05
            speed = np.asarray(capture.signals["speed_rad_s"])
            ax.plot((t[keep] - t0) * 1e3, speed[keep], "-", lw=1.0, color=f"C{i % 10}",
                    label=f"motor speed, rad/s: {_label(run)}")  # fmt: skip
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("time from the step, ms")
        ax.set_ylabel("speed, rad/s")
        ax.legend(fontsize=8)
        fig.suptitle(f"Speed steps: {len(shown_steps)} runs overlaid")
        plots.append(
            Plot(
                "step",
                "Speed steps",
                _png(fig),
                "Motor speed after the same reference step.",
            )
        )
    return plots
