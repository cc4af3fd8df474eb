"""Plots of one run: Bode plots with coherence, the compensator, the loop with its
margins, step responses; written as PNGs and one self-contained HTML page.

What the report reads (the ``as_dict()`` of :mod:`tuner.commissioning.results`)
------------------------------------------------------------------------------
An FRF is an object ``{freq_hz: [...], re: [...], im: [...], coherence: [...]}``
(arrays of one length; ``coherence`` optional).

``results["identify"]``
    ``frf`` (measured speed per torque, (rad/s)/(N m)), ``model`` {jm, jl, ks, kv}
    (drawn as Wm, or Wl when ``feedback`` is ``"load"``), optional ``model_frf``
    (drawn instead of the model's own response), ``resonance_hz``,
    ``antiresonance_hz`` (marked), and any scalars for the table
    (``resonance_ci_hz``, ``damping``, ``t_osc_s``, ``coherence``, ``lost_cycles``...).
``results["apply"]``
    ``compensator`` (fir|notch|none), ``fir_delay_s``, optional ``compensator_frf``
    (an FRF without coherence); without it an FIR is drawn as
    0.5 + 0.5 exp(-j w fir_delay_s), a notch is not drawn.
``results["verify"]``
    ``open_loop`` (measured loop gain, an FRF), ``model_open_loop`` and
    ``model_open_loop_uncompensated`` (optional model curves), ``gain_margin_db``,
    ``phase_margin_deg``, ``measured`` {gain_margin_db, phase_margin_deg},
    optional ``gain_crossover_hz`` / ``phase_crossover_hz`` (else found in the
    measured loop), ``passed``, ``step`` {overshoot, residual_oscillation}, ...
Captures named ``step*``, ``load_step*`` or ``ringdown*``
    Time responses: ``t_s`` (else the sample index times the period) against
    ``speed_rad_s``, ``load_speed_rad_s``, ``speed_reference_rad_s`` (any present),
    and ``torque_demand_nm`` / ``torque_nm`` / ``load_torque_nm`` in a second axis.

Whatever a run lacks is left out; a run with nothing to plot gives a page with
the table only. matplotlib (the ``plot`` extra) is imported only here, lazily,
with the Agg canvas (no display, no global backend switch).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from identification.twomass import TwoMassParams
from tuner.archive.reader import Run, RunCapture
from tuner.errors import InputError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MISSING_MATPLOTLIB = "servotune report needs matplotlib: pip install 'servotune[plot]'"
STEP_PREFIXES = ("step", "load_step", "ringdown")
SPEED_SIGNALS = ("speed_reference_rad_s", "speed_rad_s", "load_speed_rad_s")
TORQUE_SIGNALS = ("torque_demand_nm", "torque_nm", "load_torque_nm")
_FIG_SIZE_IN = (8.0, 6.0)
_DPI = 110


@dataclass(frozen=True)
class Plot:
    """One figure of the report: ``name`` (file part), ``title``, PNG bytes."""

    name: str
    title: str
    png: bytes


@dataclass(frozen=True)
class Frf:
    """A frequency response: frequencies, Hz, shape (n,); complex values, shape (n,)."""

    freq_hz: np.ndarray
    value: np.ndarray
    coherence: np.ndarray | None = None

    @property
    def magnitude_db(self) -> np.ndarray:
        """20 log10 |value|, dB."""
        return np.asarray(20.0 * np.log10(np.maximum(np.abs(self.value), 1e-300)))

    @property
    def phase_deg(self) -> np.ndarray:
        """Unwrapped phase, degrees."""
        return np.asarray(np.degrees(np.unwrap(np.angle(self.value))))

    def phase_near(self, reference: Frf | None) -> np.ndarray:
        """Phase in degrees within 180 deg of a reference curve's phase.

        Unwrapping noisy measured bins through a response's zeros can slip by
        360 deg; drawn beside a model, each bin takes the turn nearest to it.
        """
        if reference is None:
            return self.phase_deg
        ref = np.interp(self.freq_hz, reference.freq_hz, reference.phase_deg)
        raw = np.degrees(np.angle(self.value))
        return np.asarray(ref + (raw - ref + 180.0) % 360.0 - 180.0)


def _figure_class() -> type[Figure]:
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise InputError(MISSING_MATPLOTLIB) from exc
    return Figure


def require_matplotlib() -> None:
    """Raise :class:`InputError` with the install hint if matplotlib is missing."""
    _figure_class()


def frf_from(obj: Any) -> Frf | None:
    """Parse an FRF object of a result (see module docstring); ``None`` if absent or bad."""
    if not isinstance(obj, Mapping):
        return None
    try:
        freq = np.asarray(obj["freq_hz"], dtype=float)
        value = np.asarray(obj["re"], dtype=float) + 1j * np.asarray(obj["im"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None
    if freq.ndim != 1 or freq.shape != value.shape or len(freq) < 2:
        return None
    coherence = None
    if obj.get("coherence") is not None:
        coh = np.asarray(obj["coherence"], dtype=float)
        coherence = coh if coh.shape == freq.shape else None
    keep = freq > 0  # log axes
    return Frf(freq[keep], value[keep], None if coherence is None else coherence[keep])


def model_frf(identify: Mapping[str, Any], freq_hz: np.ndarray) -> Frf | None:
    """The fitted model's response at ``freq_hz`` (or the result's own ``model_frf``)."""
    given = frf_from(identify.get("model_frf"))
    if given is not None:
        return given
    model = identify.get("model")
    if not isinstance(model, Mapping):
        return None
    try:
        params = TwoMassParams(
            jm=float(model["jm"]),
            jl=float(model["jl"]),
            ks=float(model["ks"]),
            kv=float(model["kv"]),
        )
    except (KeyError, TypeError, ValueError):
        return None
    s = 2j * np.pi * freq_hz
    load = identify.get("feedback") == "load"
    return Frf(freq_hz, params.load_speed_tf(s) if load else params.motor_speed_tf(s))


def compensator_frf(apply: Mapping[str, Any], freq_hz: np.ndarray) -> Frf | None:
    """The compensator's response: the result's ``compensator_frf``, or the ideal FIR."""
    given = frf_from(apply.get("compensator_frf"))
    if given is not None:
        return given
    delay_s = apply.get("fir_delay_s")
    if apply.get("compensator") == "fir" and isinstance(delay_s, (int, float)) and delay_s > 0:
        return Frf(freq_hz, 0.5 + 0.5 * np.exp(-2j * np.pi * freq_hz * float(delay_s)))
    return None


def crossovers(loop: Frf) -> tuple[float | None, float | None]:
    """Gain crossover (first |L| = 1 from above) and phase crossover, Hz.

    The phase crossover is where L crosses the negative real axis with the
    largest |L| (the one that sets the gain margin), found by interpolating
    the sign change of Im L; so phase wrapping does not matter.
    """
    mag = np.abs(loop.value)
    f = loop.freq_hz
    gain_xo: float | None = None
    above = mag >= 1.0
    for k in range(len(f) - 1):
        if above[k] and not above[k + 1]:
            t = (0.0 - math.log(mag[k])) / (math.log(mag[k + 1]) - math.log(mag[k]))
            gain_xo = float(f[k] * (f[k + 1] / f[k]) ** t)
            break
    phase_xo: float | None = None
    worst = -1.0
    im = loop.value.imag
    for k in range(len(f) - 1):
        if im[k] == 0.0 or im[k] * im[k + 1] < 0:
            t = 0.0 if im[k] == 0.0 else im[k] / (im[k] - im[k + 1])
            re = loop.value.real[k] + t * (loop.value.real[k + 1] - loop.value.real[k])
            if re < 0 and -re > worst:
                worst = -re
                phase_xo = float(f[k] + t * (f[k + 1] - f[k]))
    return gain_xo, phase_xo


def _png(fig: Figure) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    return buffer.getvalue()


def _bode_axes(fig: Figure, with_coherence: bool) -> tuple[Axes, Axes, Axes | None]:
    rows = 3 if with_coherence else 2
    ratios = [3, 2, 1][:rows]
    axes = fig.subplots(rows, 1, sharex=True, gridspec_kw={"height_ratios": ratios})
    for ax in axes:
        ax.set_xscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("magnitude, dB")
    axes[1].set_ylabel("phase, deg")
    axes[-1].set_xlabel("frequency, Hz")
    return axes[0], axes[1], axes[2] if with_coherence else None


def _plot_identify(figure: type[Figure], identify: Mapping[str, Any]) -> Plot | None:
    measured = frf_from(identify.get("frf"))
    if measured is None:
        return None
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    mag_ax, ph_ax, coh_ax = _bode_axes(fig, measured.coherence is not None)
    mag_ax.plot(measured.freq_hz, measured.magnitude_db, ".", ms=2.5, label="measured")
    model = model_frf(identify, measured.freq_hz)
    ph_ax.plot(measured.freq_hz, measured.phase_near(model), ".", ms=2.5)
    if model is not None:
        mag_ax.plot(model.freq_hz, model.magnitude_db, "-", lw=1.5, label="fitted model")
        ph_ax.plot(model.freq_hz, model.phase_deg, "-", lw=1.5)
    if coh_ax is not None and measured.coherence is not None:
        coh_ax.plot(measured.freq_hz, measured.coherence, "-", lw=1.0, color="tab:green")
        coh_ax.set_ylim(0.0, 1.05)
        coh_ax.set_ylabel("coherence")
    for key, style, label in (
        ("resonance_hz", "--", "resonance"),
        ("antiresonance_hz", ":", "antiresonance"),
    ):
        value = identify.get(key)
        if isinstance(value, (int, float)) and value > 0:
            for ax in (mag_ax, ph_ax):
                ax.axvline(value, ls=style, color="tab:red", lw=1.0)
            mag_ax.annotate(
                f"{label} {value:.1f} Hz",
                (value, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -12 if style == "--" else -24),
                textcoords="offset points",
                color="tab:red",
                fontsize=8,
            )
    mag_ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("Measured frequency response (speed per torque) and fitted model")
    return Plot("frf", "Identification: FRF, coherence and fitted model", _png(fig))


def _plot_compensator(
    figure: type[Figure], apply: Mapping[str, Any], freq: np.ndarray
) -> Plot | None:
    comp = compensator_frf(apply, freq)
    if comp is None:
        return None
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    mag_ax, ph_ax, _ = _bode_axes(fig, False)
    mag_ax.plot(comp.freq_hz, comp.magnitude_db, "-", lw=1.5)
    ph_ax.plot(comp.freq_hz, comp.phase_deg, "-", lw=1.5)
    mag_ax.set_ylim(max(-60.0, float(np.min(comp.magnitude_db)) - 3.0), 3.0)
    name = str(apply.get("compensator", "compensator"))
    detail = ""
    if isinstance(apply.get("fir_delay_s"), (int, float)):
        detail = f", delay {apply['fir_delay_s'] * 1e3:.3f} ms"
    fig.suptitle(f"Compensator: {name}{detail}")
    return Plot("compensator", "Compensator frequency response", _png(fig))


def _number(obj: Mapping[str, Any], *path: str) -> float | None:
    value: Any = obj
    for key in path:
        if not isinstance(value, Mapping):
            return None
        value = value.get(key)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _plot_loop(figure: type[Figure], verify: Mapping[str, Any]) -> Plot | None:
    measured = frf_from(verify.get("open_loop"))
    model = frf_from(verify.get("model_open_loop"))
    uncompensated = frf_from(verify.get("model_open_loop_uncompensated"))
    main = measured or model
    if main is None:
        return None
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    mag_ax, ph_ax, coh_ax = _bode_axes(fig, measured is not None and measured.coherence is not None)
    if uncompensated is not None:
        mag_ax.plot(
            uncompensated.freq_hz,
            uncompensated.magnitude_db,
            "-",
            lw=1.0,
            color="0.6",
            label="model, uncompensated",
        )
        ph_ax.plot(uncompensated.freq_hz, uncompensated.phase_deg, "-", lw=1.0, color="0.6")
    if model is not None:
        mag_ax.plot(
            model.freq_hz,
            model.magnitude_db,
            "-",
            lw=1.5,
            color="tab:orange",
            label="model, compensated",
        )
        ph_ax.plot(model.freq_hz, model.phase_deg, "-", lw=1.5, color="tab:orange")
    if measured is not None:
        mag_ax.plot(
            measured.freq_hz,
            measured.magnitude_db,
            ".",
            ms=2.5,
            color="tab:blue",
            label="measured, compensated",
        )
        ph_ax.plot(measured.freq_hz, measured.phase_near(model), ".", ms=2.5, color="tab:blue")
        if coh_ax is not None and measured.coherence is not None:
            coh_ax.plot(measured.freq_hz, measured.coherence, "-", lw=1.0, color="tab:green")
            coh_ax.set_ylim(0.0, 1.05)
            coh_ax.set_ylabel("coherence")
    mag_ax.axhline(0.0, color="k", lw=0.8)
    found_gain_xo, found_phase_xo = crossovers(main)
    gain_xo = _number(verify, "gain_crossover_hz") or found_gain_xo
    phase_xo = _number(verify, "phase_crossover_hz") or found_phase_xo
    gm = _number(verify, "measured", "gain_margin_db") or _number(verify, "gain_margin_db")
    pm = _number(verify, "measured", "phase_margin_deg") or _number(verify, "phase_margin_deg")
    if phase_xo is not None:
        level = float(np.interp(phase_xo, main.freq_hz, main.magnitude_db))
        mag_ax.annotate(
            "",
            xy=(phase_xo, 0.0),
            xytext=(phase_xo, level),
            arrowprops={"arrowstyle": "<->", "color": "tab:red", "shrinkA": 0, "shrinkB": 0},
        )
        label = f"GM {gm:.1f} dB" if gm is not None else f"GM {-level:.1f} dB"
        mag_ax.annotate(
            f"{label}\nat {phase_xo:.0f} Hz",
            (phase_xo, level / 2.0),
            xytext=(5, 0),
            textcoords="offset points",
            color="tab:red",
            fontsize=8,
        )
    if gain_xo is not None:
        phase = float(np.interp(gain_xo, main.freq_hz, main.phase_deg))
        floor = -180.0 + 360.0 * round((phase + 180.0) / 360.0 - 0.5)
        ph_ax.axhline(floor, color="k", lw=0.8)
        ph_ax.annotate(
            "",
            xy=(gain_xo, floor),
            xytext=(gain_xo, phase),
            arrowprops={"arrowstyle": "<->", "color": "tab:purple", "shrinkA": 0, "shrinkB": 0},
        )
        label = f"PM {pm:.1f} deg" if pm is not None else f"PM {phase - floor:.1f} deg"
        ph_ax.annotate(
            f"{label}\nat {gain_xo:.0f} Hz",
            (gain_xo, (phase + floor) / 2.0),
            xytext=(5, 0),
            textcoords="offset points",
            color="tab:purple",
            fontsize=8,
        )
    mag_ax.legend(loc="lower left", fontsize=8)
    verdict = verify.get("passed")
    suffix = "" if verdict is None else (": passed" if verdict else ": FAILED")
    fig.suptitle(f"Open loop with the compensator, margins marked{suffix}")
    return Plot("loop", "Verification: compensated open loop and margins", _png(fig))


def _time_axis(capture: RunCapture) -> np.ndarray:
    if "t_s" in capture.signals:
        return np.asarray(capture.signals["t_s"], dtype=float)
    return np.arange(capture.n_samples) * capture.sample_period_s


def _plot_step(figure: type[Figure], capture: RunCapture) -> Plot | None:
    speeds = [s for s in SPEED_SIGNALS if s in capture.signals]
    torques = [s for s in TORQUE_SIGNALS if s in capture.signals]
    if not speeds and not torques:
        return None
    t = _time_axis(capture)
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    rows = (1 if speeds else 0) + (1 if torques else 0)
    axes = np.atleast_1d(fig.subplots(rows, 1, sharex=True))
    row = 0
    if speeds:
        for signal in speeds:
            style = "--" if signal == "speed_reference_rad_s" else "-"
            axes[row].plot(t, capture.signals[signal], style, lw=1.2, label=signal)
        axes[row].set_ylabel("speed, rad/s")
        axes[row].legend(fontsize=8)
        row += 1
    if torques:
        for signal in torques:
            axes[row].plot(t, capture.signals[signal], "-", lw=1.0, label=signal)
        axes[row].set_ylabel("torque, N m")
        axes[row].legend(fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time, s")
    fig.suptitle(f"Time response: {capture.name}")
    return Plot(f"capture-{capture.name}", f"Time response: {capture.name}", _png(fig))


def make_plots(run: Run) -> list[Plot]:
    """Every plot the run's results and captures allow, in reading order.

    Raises
    ------
    InputError
        matplotlib is not installed.
    """
    figure = _figure_class()
    plots: list[Plot] = []
    identify = run.results.get("identify", {})
    apply = run.results.get("apply", {})
    verify = run.results.get("verify", {})
    for plot in (
        _plot_identify(figure, identify),
        _plot_compensator(figure, apply, _frequency_grid(run)),
        _plot_loop(figure, verify),
    ):
        if plot is not None:
            plots.append(plot)
    for name, capture in run.captures.items():
        if name.startswith(STEP_PREFIXES):
            plot = _plot_step(figure, capture)
            if plot is not None:
                plots.append(plot)
    return plots


def _frequency_grid(run: Run) -> np.ndarray:
    for kind, key in (("identify", "frf"), ("verify", "open_loop")):
        frf = frf_from(run.results.get(kind, {}).get(key))
        if frf is not None:
            return frf.freq_hz
    return np.geomspace(1.0, 1000.0, 400)


def key_numbers(run: Run) -> list[tuple[str, str]]:
    """The table of the report: result scalars as (``kind.key``, text); arrays left out."""
    rows: list[tuple[str, str]] = []

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for key, item in value.items():
                walk(f"{prefix}.{key}", item)
        elif isinstance(value, list):
            if len(value) <= 4 and all(not isinstance(v, (Mapping, list)) for v in value):
                rows.append((prefix, ", ".join(_text(v) for v in value)))
            elif value and all(isinstance(v, Mapping) for v in value) and len(value) <= 12:
                for i, item in enumerate(value):
                    walk(f"{prefix}[{i}]", item)
        else:
            rows.append((prefix, _text(value)))

    for kind, result in run.results.items():
        walk(kind, result)
    return rows


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def render_html(run: Run, plots: list[Plot]) -> str:
    """A self-contained HTML page: run metadata, the key numbers, the plots (inline PNG)."""
    esc = html.escape
    meta = run.meta
    head = [
        ("run", run.name),
        ("command", str(meta.get("command_line", meta.get("command", "")))),
        ("node", str(meta.get("node"))),
        ("started", str(meta.get("started"))),
        ("status", run.status),
        ("servotune", str(meta.get("tool_version"))),
    ]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>servotune report {esc(run.name)}</title>",
        "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto;}"
        "table{border-collapse:collapse;margin-bottom:1.5em}"
        "td,th{border:1px solid #ccc;padding:2px 8px;text-align:left;font-size:90%}"
        "td.num{font-family:monospace}img{max-width:100%}</style>",
        "</head><body>",
        f"<h1>servotune report: {esc(run.name)}</h1>",
        "<table>",
    ]
    parts += [f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in head]
    parts.append("</table>")
    rows = key_numbers(run)
    if rows:
        parts.append("<h2>Key numbers</h2><table><tr><th>quantity</th><th>value</th></tr>")
        parts += [f'<tr><td>{esc(k)}</td><td class="num">{esc(v)}</td></tr>' for k, v in rows]
        parts.append("</table>")
    if not plots:
        parts.append("<p>This run holds no frequency responses or step captures to plot.</p>")
    for plot in plots:
        data = base64.b64encode(plot.png).decode("ascii")
        parts.append(f"<h2>{esc(plot.title)}</h2>")
        parts.append(f'<img alt="{esc(plot.title)}" src="data:image/png;base64,{data}">')
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report(run: Run, out_html: Path, png_dir: Path | None = None) -> list[Path]:
    """Write the HTML report (and the PNGs into ``png_dir``); return the files written."""
    plots = make_plots(run)
    written: list[Path] = []
    try:
        if png_dir is not None:
            png_dir.mkdir(parents=True, exist_ok=True)
            for plot in plots:
                path = png_dir / f"{run.name}-{plot.name}.png"
                path.write_bytes(plot.png)
                written.append(path)
        out_html.write_text(render_html(run, plots), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write the report: {exc}") from exc
    written.insert(0, out_html)
    return written
