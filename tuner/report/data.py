"""What the report reads from a run: frequency responses, model curves, crossings.

The plots are in :mod:`tuner.report.plots`, the page in :mod:`tuner.report.html`.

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

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from identification.twomass import TwoMassParams
from tuner.errors import InputError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

MISSING_MATPLOTLIB = "servotune report needs matplotlib: pip install 'servotune[plot]'"
STEP_PREFIXES = ("step", "load_step", "ringdown")
SPEED_SIGNALS = ("speed_reference_rad_s", "speed_rad_s", "load_speed_rad_s")
TORQUE_SIGNALS = ("torque_demand_nm", "torque_nm", "load_torque_nm")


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


def figure_class() -> type[Figure]:
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise InputError(MISSING_MATPLOTLIB) from exc
    return Figure


def require_matplotlib() -> None:
    """Raise :class:`InputError` with the install hint if matplotlib is missing."""
    figure_class()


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


@dataclass(frozen=True)
class Crossings:
    """Every crossing of a loop that bears on stability, Hz.

    ``gain_hz``: where |L| passes 0 dB (either way); ``phase_hz``: where L passes
    the negative real axis (phase -180 deg modulo 360), with ``phase_level_db``
    the |L| there (its negative is the gain margin of that crossing).
    """

    gain_hz: tuple[float, ...]
    phase_hz: tuple[float, ...]
    phase_level_db: tuple[float, ...]


def all_crossings(loop: Frf) -> Crossings:
    """Every 0 dB and -180 deg crossing of ``loop`` (interpolated between bins)."""
    f = loop.freq_hz
    mag_db = loop.magnitude_db
    gains: list[float] = []
    for k in range(len(f) - 1):
        a, b = mag_db[k], mag_db[k + 1]
        if (a >= 0.0) != (b >= 0.0):
            t = a / (a - b)
            gains.append(float(f[k] * (f[k + 1] / f[k]) ** t))
    phases: list[float] = []
    levels: list[float] = []
    im, re = loop.value.imag, loop.value.real
    for k in range(len(f) - 1):
        if im[k] * im[k + 1] < 0 or (im[k] == 0.0 and k > 0):
            t = 0.0 if im[k] == 0.0 else im[k] / (im[k] - im[k + 1])
            re_x = re[k] + t * (re[k + 1] - re[k])
            if re_x < 0:
                phases.append(float(f[k] + t * (f[k + 1] - f[k])))
                levels.append(float(20.0 * math.log10(max(-re_x, 1e-300))))
    return Crossings(tuple(gains), tuple(phases), tuple(levels))


def number(obj: Any, *path: str) -> float | None:
    """The finite number at ``obj[path[0]][path[1]]...``, or ``None`` (booleans are not numbers)."""
    value: Any = obj
    for key in path:
        if not isinstance(value, Mapping):
            return None
        value = value.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def pair(obj: Any, key: str) -> tuple[float, float] | None:
    """A finite (lo, hi) pair at ``obj[key]``, or ``None``."""
    value = obj.get(key) if isinstance(obj, Mapping) else None
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        return None
    try:
        lo, hi = float(value[0]), float(value[1])
    except (TypeError, ValueError):
        return None
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) else None
