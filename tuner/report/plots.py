"""The figures of a report (matplotlib, Agg canvas, imported lazily by the caller).

Every figure says what it shows: curves named in words with units, the resonance
marked wherever it matters, margins and crossings marked, notes where a curve is
a different quantity from its neighbour.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from tuner.archive.reader import Run, RunCapture
from tuner.report.data import (
    Frf,
    all_crossings,
    compensator_frf,
    figure_class,
    frf_from,
    model_frf,
    number,
    pair,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

STEP_PREFIXES = ("step", "load_step", "ringdown")
SPEED_SIGNALS = ("speed_reference_rad_s", "speed_rad_s", "load_speed_rad_s")
TORQUE_SIGNALS = ("torque_demand_nm", "torque_nm", "load_torque_nm")
#: Legends in words, with units.
SIGNAL_LABELS = {
    "speed_reference_rad_s": "speed reference, rad/s",
    "speed_rad_s": "motor speed, rad/s",
    "load_speed_rad_s": "load speed, rad/s",
    "torque_demand_nm": "torque demand, N m",
    "torque_nm": "motor torque, N m",
    "load_torque_nm": "load torque, N m",
}
CAPTURE_TITLES = {
    "step": "Speed step",
    "load_step": "Load torque step",
    "ringdown": "Ring-down after a torque pulse",
}
_FIG_SIZE_IN = (8.0, 6.0)
_DPI = 110
_NOTE = {"fontsize": 8, "color": "0.25", "style": "italic"}
_BOX = {"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.85}
#: Time shown before a step: enough to see the level before it, not the spin-up.
_PRE_STEP_S = 0.05


@dataclass(frozen=True)
class Plot:
    """One figure of the report: ``name`` (file part), ``title``, PNG bytes, ``caption``."""

    name: str
    title: str
    png: bytes
    caption: str = ""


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


def _mark_frequencies(
    axes: Sequence[Axes], marks: Sequence[tuple[float, str, str]], label_ax: Axes
) -> None:
    """Vertical lines at ``(hz, style, text)``; labels on alternating sides and heights.

    Two marks close together (resonance and antiresonance) get their labels on
    their outer sides, so that neither label runs across the other's line.
    """
    ordered = sorted(marks)
    for i, (hz, style, text) in enumerate(ordered):
        for ax in axes:
            ax.axvline(hz, ls=style, color="tab:red", lw=1.0)
        left = i == 0 and len(ordered) > 1
        label_ax.annotate(
            text,
            (hz, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(-3 if left else 3, -10 - 12 * i),
            textcoords="offset points",
            ha="right" if left else "left",
            va="top",
            color="tab:red",
            fontsize=8,
            bbox=_BOX,
        )


def _resonance_marks(identify: Mapping[str, Any]) -> list[tuple[float, str, str]]:
    marks = []
    for key, style, label in (
        ("resonance_hz", "--", "resonance"),
        ("antiresonance_hz", ":", "antiresonance"),
    ):
        value = number(identify, key)
        if value is not None and value > 0:
            marks.append((value, style, f"{label} {value:.1f} Hz"))
    return marks


def plot_identify(figure: type[Figure], identify: Mapping[str, Any]) -> Plot | None:
    """Measured FRF with coherence, the fitted model, resonance and antiresonance marked."""
    measured = frf_from(identify.get("frf"))
    if measured is None:
        return None
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    mag_ax, ph_ax, coh_ax = _bode_axes(fig, measured.coherence is not None)
    closed = bool(identify.get("closed_loop"))
    measured_label = (
        "measured: closed-loop estimate, (rad/s)/(N m)" if closed else "measured, (rad/s)/(N m)"
    )
    mag_ax.plot(measured.freq_hz, measured.magnitude_db, ".", ms=2.5, label=measured_label)
    model = model_frf(identify, measured.freq_hz)
    ph_ax.plot(measured.freq_hz, measured.phase_near(model), ".", ms=2.5)
    if model is not None:
        mag_ax.plot(model.freq_hz, model.magnitude_db, "-", lw=1.5, label="fitted plant model")
        ph_ax.plot(model.freq_hz, model.phase_deg, "-", lw=1.5)
    if coh_ax is not None and measured.coherence is not None:
        coh_ax.plot(measured.freq_hz, measured.coherence, "-", lw=1.0, color="tab:green")
        coh_ax.set_ylim(0.0, 1.05)
        coh_ax.set_ylabel("coherence")
    axes = [mag_ax, ph_ax] + ([coh_ax] if coh_ax is not None else [])
    _mark_frequencies(axes, _resonance_marks(identify), mag_ax)
    mag_ax.legend(loc="lower left", fontsize=8)
    caption = "Speed per torque: dots measured, line the two-mass model fitted to them."
    if closed and model is not None:
        caption += (
            " The measured curve is the closed-loop estimate (the speed loop was on and "
            "damps the peak); the model is the plant alone, so its peak is higher: "
            "different quantities, not a misfit."
        )
    title = "Identification: frequency response (speed per torque)"
    if closed and model is not None:
        # Said on the figure too: a PNG is often looked at without the page.
        title += "\nmeasured: closed-loop estimate; model: the plant alone (peaks differ)"
    fig.suptitle(title, fontsize=10 if closed else None)
    return Plot("frf", "Identification: FRF, coherence and fitted model", _png(fig), caption)


def frequency_range(run: Run) -> tuple[float, float]:
    """The frequency range of the run's measured curves, Hz (the axis all Bode plots share)."""
    for kind, key in (("identify", "frf"), ("verify", "open_loop")):
        frf = frf_from(run.results.get(kind, {}).get(key))
        if frf is not None:
            return float(frf.freq_hz[0]), float(frf.freq_hz[-1])
    return 1.0, 1000.0


def compensator_grid(lo_hz: float, hi_hz: float, fir_delay_s: float | None) -> np.ndarray:
    """Frequencies for the compensator plot: log-spaced, plus each FIR zero and its flanks.

    The FIR 0.5 + 0.5 exp(-s T) is zero at odd multiples of 1/(2T); a plain log grid
    steps over those notches, so they are added with neighbours 0.1 % either side.
    """
    grid = np.geomspace(lo_hz, hi_hz, 1500)
    if fir_delay_s is not None and fir_delay_s > 0:
        first = 1.0 / (2.0 * fir_delay_s)
        zeros = first * (2 * np.arange(int(hi_hz / first / 2) + 2) + 1)
        zeros = zeros[(zeros >= lo_hz) & (zeros <= hi_hz)]
        extra = np.concatenate([zeros * (1 + d) for d in (-1e-3, -1e-4, 0.0, 1e-4, 1e-3)])
        grid = np.unique(np.concatenate([grid, extra[(extra >= lo_hz) & (extra <= hi_hz)]]))
    return grid


def plot_compensator(
    figure: type[Figure],
    apply: Mapping[str, Any],
    identify: Mapping[str, Any],
    range_hz: tuple[float, float],
) -> Plot | None:
    """The compensator on the same frequency axis as the FRF, the resonance marked."""
    delay_s = number(apply, "fir_delay_s") if apply.get("compensator") == "fir" else None
    grid = compensator_grid(*range_hz, delay_s)
    if delay_s is not None and delay_s > 0:
        comp: Frf | None = Frf(grid, 0.5 + 0.5 * np.exp(-2j * np.pi * grid * delay_s))
    else:
        comp = compensator_frf(apply, grid)
    if comp is None:
        return None
    keep = (comp.freq_hz >= range_hz[0]) & (comp.freq_hz <= range_hz[1])
    if np.count_nonzero(keep) >= 2:
        comp = Frf(comp.freq_hz[keep], comp.value[keep])
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    mag_ax, ph_ax, _ = _bode_axes(fig, False)
    mag_ax.plot(comp.freq_hz, comp.magnitude_db, "-", lw=1.5, label="compensator, dB")
    ph_ax.plot(comp.freq_hz, comp.phase_deg, "-", lw=1.5)
    mag_ax.set_ylim(max(-60.0, float(np.min(comp.magnitude_db)) - 3.0), 3.0)
    mag_ax.set_xlim(*range_hz)
    interval = pair(apply, "design_interval_hz")
    if interval is not None:
        for ax in (mag_ax, ph_ax):
            ax.axvspan(*interval, color="tab:red", alpha=0.15, lw=0)
    _mark_frequencies([mag_ax, ph_ax], _resonance_marks(identify)[:1], mag_ax)
    name = str(apply.get("compensator", "compensator"))
    caption = f"The {name} compensator's response on the identification's frequency axis"
    if delay_s is not None:
        caption += (
            f"; FIR 0.5 + 0.5 exp(-s T), T = {delay_s * 1e3:.3f} ms, zeros at odd "
            f"multiples of {1.0 / (2.0 * delay_s):.1f} Hz"
        )
    caption += "."
    if interval is not None:
        caption += (
            f" Shaded: the resonance interval the design holds over, "
            f"{interval[0]:.1f} .. {interval[1]:.1f} Hz."
        )
    fig.suptitle(f"Compensator: {name}, resonance marked")
    return Plot("compensator", "Compensator frequency response", _png(fig), caption)


def _mark_crossings(mag_ax: Axes, ph_ax: Axes, loop: Frf) -> str:
    """Mark every 0 dB and -180 deg crossing of ``loop``; return them in words."""
    xs = all_crossings(loop)
    for hz in xs.gain_hz:
        mag_ax.plot([hz], [0.0], "o", ms=5, mfc="none", color="tab:purple")
        phase = float(np.interp(hz, loop.freq_hz, loop.phase_deg))
        ph_ax.plot([hz], [phase], "o", ms=5, mfc="none", color="tab:purple")
    for hz, level in zip(xs.phase_hz, xs.phase_level_db, strict=True):
        mag_ax.plot([hz], [level], "s", ms=5, mfc="none", color="tab:red")
        phase = float(np.interp(hz, loop.freq_hz, loop.phase_deg))
        ph_ax.plot([hz], [phase], "s", ms=5, mfc="none", color="tab:red")
    gain_text = ", ".join(f"{hz:.0f}" for hz in xs.gain_hz) or "none"
    phase_text = (
        ", ".join(
            f"{hz:.0f} Hz (GM {-level:.1f} dB)"
            for hz, level in zip(xs.phase_hz, xs.phase_level_db, strict=True)
        )
        or "none"
    )
    return f"0 dB crossings (circles): {gain_text} Hz. -180 deg crossings (squares): {phase_text}."


def plot_loop(figure: type[Figure], verify: Mapping[str, Any], tune: bool = False) -> Plot | None:
    """The open loop, measured and model, with and without the compensator; margins marked."""
    measured = frf_from(verify.get("open_loop"))
    model = frf_from(verify.get("model_open_loop"))
    uncompensated = frf_from(verify.get("model_open_loop_uncompensated"))
    main = measured or model
    if main is None:
        return None
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    mag_ax, ph_ax, coh_ax = _bode_axes(fig, measured is not None and measured.coherence is not None)
    if uncompensated is not None:
        label = "before: model without compensator" if tune else "model without compensator"
        mag_ax.plot(
            uncompensated.freq_hz, uncompensated.magnitude_db, "-", lw=1.0, color="0.6",
            label=label,
        )  # fmt: skip
        ph_ax.plot(uncompensated.freq_hz, uncompensated.phase_deg, "-", lw=1.0, color="0.6")
    if model is not None:
        label = "after: model with compensator" if tune else "model with compensator"
        mag_ax.plot(model.freq_hz, model.magnitude_db, "-", lw=1.5, color="tab:orange", label=label)
        ph_ax.plot(model.freq_hz, model.phase_deg, "-", lw=1.5, color="tab:orange")
    if measured is not None:
        mag_ax.plot(
            measured.freq_hz, measured.magnitude_db, ".", ms=2.5, color="tab:blue",
            label="measured with compensator",
        )  # fmt: skip
        ph_ax.plot(measured.freq_hz, measured.phase_near(model), ".", ms=2.5, color="tab:blue")
        if coh_ax is not None and measured.coherence is not None:
            coh_ax.plot(measured.freq_hz, measured.coherence, "-", lw=1.0, color="tab:green")
            coh_ax.set_ylim(0.0, 1.05)
            coh_ax.set_ylabel("coherence")
    mag_ax.axhline(0.0, color="k", lw=0.8)
    for k in range(-3, 1):
        ph_ax.axhline(-180.0 + 360.0 * k, color="k", lw=0.6, ls="--")
    # Crossings of the model where there is one: the measured bins' noise would add
    # spurious crossings wherever |L| hovers near 0 dB.
    smooth = model or main
    lo, hi = (float(np.min(smooth.phase_deg)), float(np.max(smooth.phase_deg)))
    ph_ax.set_ylim(lo - 30.0, hi + 30.0)
    crossing_text = _mark_crossings(mag_ax, ph_ax, smooth)
    if smooth is model and measured is not None:
        crossing_text = "Crossings of the model with the compensator. " + crossing_text
    gm = number(verify, "measured", "gain_margin_db")
    pm = number(verify, "measured", "phase_margin_deg")
    gm_model = number(verify, "gain_margin_db")
    pm_model = number(verify, "phase_margin_deg")
    margins = [
        text
        for text in (
            _margin_text("GM", "dB", gm, gm_model),
            _margin_text("PM", "deg", pm, pm_model),
        )
        if text
    ]
    # Margins in the title line, not beside the curves: nothing is overprinted.
    verdict = verify.get("passed")
    head = "Open loop before and after the compensator" if tune else "Open loop"
    suffix = "" if verdict is None else (": passed" if verdict else ": FAILED")
    fig.suptitle(f"{head}{suffix}\n" + ";  ".join(margins), fontsize=10)
    mag_ax.legend(loc="lower left", fontsize=8)
    caption = (
        "Loop gain L = controller x compensator x plant. " + crossing_text + " Each -180 deg "
        "crossing below 0 dB gives a gain margin; the smallest is the loop's."
    )
    return Plot("loop", "Verification: open loop and margins", _png(fig), caption)


def _time_axis(capture: RunCapture) -> np.ndarray:
    if "t_s" in capture.signals:
        return np.asarray(capture.signals["t_s"], dtype=float)
    return np.arange(capture.n_samples) * capture.sample_period_s


def _event_index(capture: RunCapture) -> int | None:
    for key in ("step_index", "pulse_index"):
        value = capture.meta.get(key) if isinstance(capture.meta, Mapping) else None
        if isinstance(value, int) and 0 <= value < capture.n_samples:
            return value
    return None


def _ringdown_envelope(
    t: np.ndarray, speed: np.ndarray, start: int, hz: float, damping: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The fitted decay A exp(-zeta 2 pi f (t - t0)) around the free response's mean."""
    period = 1.0 / hz
    after = t >= t[start]
    if np.count_nonzero(after) < 4:
        return None
    tt, x = t[after], speed[after]
    centre = float(np.mean(x[tt >= tt[0] + 0.5 * (tt[-1] - tt[0])]))
    first = tt <= tt[0] + 2 * period
    k0 = int(np.argmax(np.abs(x[first] - centre)))
    amplitude = float(abs(x[first][k0] - centre))
    t0 = float(tt[first][k0])
    te = tt[tt >= t0]
    env = amplitude * np.exp(-damping * 2 * math.pi * hz * (te - t0))
    return te, centre + env, centre - env


def plot_capture(
    figure: type[Figure],
    capture: RunCapture,
    verify: Mapping[str, Any],
    identify: Mapping[str, Any],
) -> Plot | None:
    """A time response from shortly before its step or pulse, metrics marked."""
    speeds = [s for s in SPEED_SIGNALS if s in capture.signals]
    torques = [s for s in TORQUE_SIGNALS if s in capture.signals]
    if not speeds and not torques:
        return None
    t = _time_axis(capture)
    event = _event_index(capture)
    start = 0
    if event is not None:
        # From shortly before the step: the spin-up to the working speed is not the response.
        start = max(0, int(np.searchsorted(t, t[event] - _PRE_STEP_S)))
    t0 = t[event] if event is not None else t[0]
    tt = (t[start:] - t0) * 1e3
    fig = figure(figsize=_FIG_SIZE_IN, layout="constrained")
    rows = (1 if speeds else 0) + (1 if torques else 0)
    axes = np.atleast_1d(fig.subplots(rows, 1, sharex=True))
    kind = next((p for p in ("load_step", "step", "ringdown") if capture.name.startswith(p)), "")
    notes: list[str] = []
    row = 0
    if speeds:
        ax = axes[row]
        for signal in speeds:
            style = "--" if signal == "speed_reference_rad_s" else "-"
            ax.plot(tt, capture.signals[signal][start:], style, lw=1.2, label=SIGNAL_LABELS[signal])
        ax.set_ylabel("speed, rad/s")
        main = np.asarray(capture.signals.get("speed_rad_s", capture.signals[speeds[0]]))[start:]
        metrics = verify.get("load_step" if kind == "load_step" else "step")
        if kind == "step" and isinstance(metrics, Mapping) and event is not None:
            notes += _mark_step(ax, tt, main, metrics)
        if kind == "load_step":
            quantum = number(verify, "speed_quantum_rad_s")
            dip = number(metrics, "peak_deviation") if isinstance(metrics, Mapping) else None
            if quantum is not None and (dip is None or dip < 20 * quantum):
                notes.append(
                    f"The motor speed moves in steps of {quantum:.3g} rad/s (the speed "
                    "measurement's resolution): the trace is dominated by that quantum."
                )
        if kind == "ringdown":
            ring = identify.get("ringdown")
            hz, damping = number(ring, "hz"), number(ring, "damping")
            if hz is not None and damping is not None and event is not None:
                pulse = capture.meta.get("pulse_samples", 0)
                first = event - start + (pulse if isinstance(pulse, int) else 0)
                env = _ringdown_envelope(tt * 1e-3, main, min(first, len(tt) - 1), hz, damping)
                if env is not None:
                    te, up, down = env
                    label = f"fitted decay: {hz:.1f} Hz, damping ratio {damping:.4f}"
                    ax.plot(te * 1e3, up, "-", color="tab:red", lw=1.0, label=label)
                    ax.plot(te * 1e3, down, "-", color="tab:red", lw=1.0)
        ax.legend(fontsize=8, loc="best")
        row += 1
    if torques:
        ax = axes[row]
        for signal in torques:
            ax.plot(tt, capture.signals[signal][start:], "-", lw=1.0, label=SIGNAL_LABELS[signal])
        ax.set_ylabel("torque, N m")
        ax.legend(fontsize=8, loc="best")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    what = "pulse" if kind == "ringdown" else "step"
    axes[-1].set_xlabel(f"time from the {what}, ms" if event is not None else "time, ms")
    title = CAPTURE_TITLES.get(kind, "Time response")
    quantum_note = next((n for n in notes if n.startswith("The motor speed moves")), None)
    if quantum_note is not None:
        quantum = number(verify, "speed_quantum_rad_s")
        fig.suptitle(
            f"{title} ({capture.name})\nspeed measured in steps of {quantum:.3g} rad/s: "
            "the trace shows that quantum",
            fontsize=10,
        )
    else:
        fig.suptitle(f"{title} ({capture.name})")
    return Plot(f"capture-{capture.name}", f"{title}: {capture.name}", _png(fig), " ".join(notes))


def _mark_step(
    ax: Axes, t_ms: np.ndarray, speed: np.ndarray, metrics: Mapping[str, Any]
) -> list[str]:
    """Mark the overshoot peak and the settling time of a speed step."""
    notes = []
    after = t_ms >= 0
    overshoot = number(metrics, "overshoot")
    if overshoot is not None and np.any(after):
        k = int(np.argmax(np.where(after, speed, -np.inf)))
        ax.annotate(
            f"overshoot {100 * overshoot:.1f} %",
            (t_ms[k], speed[k]),
            xytext=(-110, 12),
            textcoords="offset points",
            arrowprops={"arrowstyle": "->", "color": "tab:red"},
            color="tab:red",
            fontsize=8,
            bbox=_BOX,
        )
        notes.append(f"Overshoot {100 * overshoot:.1f} % of the step.")
    recovery = number(metrics, "recovery_s")
    if recovery is not None:
        ax.axvline(recovery * 1e3, color="tab:green", ls="--", lw=1.0, label="settled within 5 %")
        notes.append(f"Settled within 5 % of the step {recovery * 1e3:.0f} ms after it.")
    return notes


def make_plots(run: Run) -> list[Plot]:
    """Every plot the run's results and captures allow, in reading order.

    Raises
    ------
    InputError
        matplotlib is not installed.
    """
    figure = figure_class()
    identify = run.results.get("identify", {})
    apply = run.results.get("apply", {})
    verify = run.results.get("verify", {})
    tune = run.command == "tune" or "tune" in str(run.meta.get("command", ""))
    plots = [
        plot_identify(figure, identify),
        plot_compensator(figure, apply, identify, frequency_range(run)),
        plot_loop(figure, verify, tune=tune),
    ]
    for name, capture in run.captures.items():
        if name.startswith(STEP_PREFIXES):
            plots.append(plot_capture(figure, capture, verify, identify))
    return [p for p in plots if p is not None]


def _margin_text(name: str, unit: str, measured: float | None, model: float | None) -> str:
    """``GM 9.3 dB measured / 12.7 dB model`` from what is known, ``""`` for neither."""
    parts = [
        f"{value:.1f} {unit} {what}"
        for value, what in ((measured, "measured"), (model, "model"))
        if value is not None
    ]
    return f"{name} {' / '.join(parts)}" if parts else ""
