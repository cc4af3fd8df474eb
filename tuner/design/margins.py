"""Gain and phase margins, the largest stable gain, detuning robustness, bandwidth.

Public API (stable, used by :mod:`tuner.commissioning`):

* ``margins(model, loop, gains, compensator) -> Margins`` - from the model's
  open loop (:func:`tuner.design.loop.open_loop`), every crossing considered.
* ``margins_from_frf(freq_hz, open_loop_frf, coherence, coherence_min=0.8) -> Margins``
  - the same definitions on a measured open loop, low-coherence bins ignored.
* ``max_stable_gain_multiplier(model, loop, gains, compensator) -> float`` -
  the factor on (Kp, Ki) up to which the closed-loop poles stay stable.
* ``max_relative_gain_p(model, loop, compensator) -> float`` - the largest
  stable G = Kp / ((Jm + Jl) omega_p) of a P controller (the paper's number).
* ``detuning_table(model, loop, gains, compensator, shifts) -> DetuningTable``
  - the largest stable gain when the real resonance is off the identified one.
* ``worst_case_gain_multiplier(..., resonance_ci_hz)`` - the minimum of that
  over an identified resonance interval.
* ``drift_range(model, loop, gains, compensator, min_gm_db, min_pm_deg) -> DriftRange``
  - how far the real resonance may move from the identified one with the loop
  at these gains staying stable, and keeping the margins.
* ``bandwidth(model, loop, gains, compensator) -> Bandwidth`` - crossover and
  -3 dB closed-loop frequency.

Definitions
-----------
* A *phase crossing* is a frequency where L crosses the negative real axis
  (phase -180 deg mod 360), including the Nyquist frequency where a
  discrete-time L is real. Its gain margin is ``-20 log10 |L|``. Passes
  through the origin (|L| < 1e-6, the zeros of a whole-sample FIR) are not
  crossings.
  ``gain_margin_db`` is the smallest *positive* one: the gain increase at
  which the first crossing reaches -1 (for a loop that is closed-loop stable).
  Crossings with ``|L| > 1`` (negative margins, conditional stability) are
  listed in ``phase_crossings``.
* A model loop whose closed loop is *unstable* has no margins in that sense:
  its ``gain_margin_db`` is ``20 log10 k*`` (negative: the gain reduction that
  makes it stable, ``-inf`` if none does) and its ``phase_margin_deg`` is
  ``nan``. A positive margin is never reported for an unstable loop.
* A *gain crossing* is where ``|L| = 1``; its phase margin is
  ``180 + angle(L)`` wrapped to (-180, 180] deg; ``phase_margin_deg`` is the
  one smallest in magnitude over all gain crossings (the crossing nearest to
  -1 in angle; a lightly damped resonance circle crosses |L| = 1 several
  times, some of them far from -1 with phase margins near -140 deg that do
  not matter). Same choice as python-control.
* The largest stable gain multiplier k*: the closed loop ``A0 + k A1``
  (:meth:`tuner.design.loop.OpenLoop.closed_loop_matrices`) is stable for every k in
  (0, k*) (the stable region connected to zero gain). Found by a log scan of
  the spectral radius (discrete) or abscissa (continuous), seeded with the
  gains 1/|L| of all phase crossings (where poles can cross the stability
  boundary), then bisection.
* Crossings are bracketed on a log grid (3000 points a decade) and refined
  all together by a vectorised bracketed root finder to 1e-12 Hz.
"""

from __future__ import annotations

import cmath
import functools
import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, replace
from typing import cast

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from identification.twomass import TwoMassParams
from tuner.design.loop import (
    Compensator,
    ComplexArray,
    FloatArray,
    LoopStructure,
    OpenLoop,
    SpeedGains,
    detuned,
    open_loop,
)
from tuner.errors import DesignError

# Relative-gain range scanned for the stability limit (G = Kp/((Jm+Jl) omega_p)).
_G_SCAN_MIN = 1e-4
_G_SCAN_MAX = 1e3
_SCAN_PER_DECADE = 4
_BISECTION_STEPS = 60
_BISECTION_RTOL = 1e-9
# A discrete pole counts as stable inside this radius; continuous: real part below
# -tolerance * omega_p. Keeps the marginal integrator poles at low gain honest.
_STABILITY_TOLERANCE = 1e-9
_GRID_PER_DECADE = 3000
# Root refinement of the crossings: brentq's tolerance (Hz), a step cap that a
# bracketed Illinois iteration never reaches, and how many steps a bracket may
# take to halve before it is bisected.
_REFINE_XTOL = 1e-12
_REFINE_MAX_STEPS = 200
_REFINE_SLOW_STEPS = 3
# |L| below this at a sign change of Im L is a pass through the origin (a zero of
# a whole-sample FIR on the unit circle), not a crossing of the negative real axis.
_ORIGIN = 1e-6
# The robustness table of the issue: the real resonance -25 % .. +25 % off.
DEFAULT_SHIFTS: tuple[float, ...] = tuple(float(x) for x in np.linspace(-0.25, 0.25, 11))


@dataclass(frozen=True)
class Crossing:
    """One crossing of the open loop.

    Attributes
    ----------
    freq_hz : float
        Frequency of the crossing, Hz.
    margin : float
        Gain margin in dB (phase crossing) or phase margin in degrees (gain crossing).
    """

    freq_hz: float
    margin: float


@dataclass(frozen=True)
class Margins:
    """Gain and phase margins (definitions in the module docstring).

    Attributes
    ----------
    gain_margin_db : float
        Smallest positive gain margin, dB; ``inf`` without a phase crossing below 0 dB.
    gm_freq_hz : float
        Its frequency, Hz (``nan`` if none).
    phase_margin_deg : float
        Phase margin of the gain crossing nearest to -1 in angle (smallest
        magnitude), deg; ``inf`` without a crossing.
    pm_freq_hz : float
        Its frequency, Hz (``nan`` if none).
    phase_crossings : tuple of Crossing
        Every phase crossing with its gain margin (dB), ascending frequency.
    gain_crossings : tuple of Crossing
        Every gain crossing with its phase margin (deg), ascending frequency.
    closed_loop_stable : bool or None
        From the closed-loop poles (model margins); ``None`` for a measured FRF.
        An unstable loop has no meaningful margins: check this first.
    """

    gain_margin_db: float
    gm_freq_hz: float
    phase_margin_deg: float
    pm_freq_hz: float
    phase_crossings: tuple[Crossing, ...]
    gain_crossings: tuple[Crossing, ...]
    closed_loop_stable: bool | None = None

    def meets(self, min_gm_db: float, min_pm_deg: float) -> bool:
        """True if stable (where known) and both margins reach the given minimums."""
        if self.closed_loop_stable is False:
            return False
        return self.gain_margin_db >= min_gm_db and self.phase_margin_deg >= min_pm_deg


@dataclass(frozen=True)
class Bandwidth:
    """Speed-loop bandwidth.

    Attributes
    ----------
    crossover_hz : float
        Lowest frequency where |L| falls through 1, Hz (``nan`` if none).
    closed_loop_3db_hz : float
        Lowest frequency where |L/(1+L)| falls below -3 dB, Hz (``nan`` if none).
    """

    crossover_hz: float
    closed_loop_3db_hz: float


@dataclass(frozen=True)
class DetuningRow:
    """The largest stable gain with the real resonance shifted.

    Attributes
    ----------
    shift : float
        Relative shift of the real omega_p from the identified one (-0.25 = -25 %).
    resonance_hz : float
        The shifted resonance, Hz.
    max_gain_multiplier : float
        Largest stable multiplier on the given gains.
    max_relative_gain : float
        The same as G = Kp k* / ((Jm + Jl) omega_p) with the identified omega_p.
    stable_at_gains : bool
        Whether the loop with the given gains (k = 1) is stable.
    """

    shift: float
    resonance_hz: float
    max_gain_multiplier: float
    max_relative_gain: float
    stable_at_gains: bool


@dataclass(frozen=True)
class DetuningTable:
    """Rows of :class:`DetuningRow`, ascending shift."""

    rows: tuple[DetuningRow, ...]

    def worst(self, min_shift: float = -math.inf, max_shift: float = math.inf) -> DetuningRow:
        """The row with the smallest stable gain among shifts in [min_shift, max_shift]."""
        inside = [r for r in self.rows if min_shift - 1e-12 <= r.shift <= max_shift + 1e-12]
        if not inside:
            raise DesignError("no detuning row inside the requested shift interval")
        return min(inside, key=lambda r: r.max_gain_multiplier)


def frequency_grid(model: TwoMassParams, loop: LoopStructure) -> FloatArray:
    """Log-spaced analysis grid, Hz, strictly inside (0, Nyquist) (shape (n,))."""
    f_lo = 1e-3 * min(model.antiresonance_hz, model.resonance_hz)
    if loop.is_continuous:
        f_hi = 100.0 * max(loop.current_loop_pole_rad_s, model.omega_p_rad_s) / (2.0 * math.pi)
    else:
        f_hi = loop.nyquist_hz * (1.0 - 1e-9)
    decades = math.log10(f_hi / f_lo)
    n = max(int(decades * _GRID_PER_DECADE), 200)
    return np.logspace(math.log10(f_lo), math.log10(f_hi), n)


@functools.lru_cache(maxsize=256)
def _plant_on_grid(
    model: TwoMassParams, loop: LoopStructure
) -> tuple[FloatArray, ComplexArray, ComplexArray]:
    """The grid of :func:`frequency_grid`, the plant's response and z on it (read-only, cached).

    The plant depends on the model and loop only, not on the gains or the
    compensator a scan varies. ``z = exp(j 2 pi f T)`` (ones for continuous time).
    """
    f = frequency_grid(model, loop)
    plant = open_loop(model, loop, SpeedGains(kp=1.0)).plant_response(f)
    z = (
        np.ones(f.shape, dtype=np.complex128)
        if loop.is_continuous
        else np.exp(2j * np.pi * f * loop.control_period_s)
    )
    for array in (f, plant, z):
        array.setflags(write=False)
    return f, plant, z


# Each entry holds a grid's worth of complex values (about 0.2 MB): bounded.
@functools.lru_cache(maxsize=128)
def _compensator_on_grid(
    compensator: Hashable, model: TwoMassParams, loop: LoopStructure
) -> ComplexArray:
    """The compensator's response on the grid of ``model`` and ``loop`` (read-only, cached)."""
    f, _, _ = _plant_on_grid(model, loop)
    w = cast(Compensator, compensator).frequency_response(f, loop.control_period_s)
    w.setflags(write=False)
    return w


def _loop_on_grid(ol: OpenLoop) -> tuple[FloatArray, ComplexArray]:
    """The analysis grid (Hz) and L on it; equal to ``ol(grid)`` element for element.

    The same arithmetic as :meth:`OpenLoop.controller_response` in the same
    order, with what does not depend on the gains (z, the delay, the
    compensator, the plant) cached: a gain scan pays a few array products.
    """
    model, loop = ol.model, ol.loop
    f, plant, z = _plant_on_grid(model, loop)
    if loop.is_continuous:
        return f, ol.controller_response(f) * plant
    kp, ki = ol.gains.kp, ol.gains.ki
    T = loop.control_period_s
    with np.errstate(divide="ignore", invalid="ignore"):
        pi = kp + ki * T * z / (z - 1.0) if ki else np.full(f.shape, kp, dtype=complex)
    # Without a delay the factor is 1: skipped, the product being the same bits.
    resp = pi * _delay_on_grid(model, loop) if loop.computation_delay_samples else pi
    comp = ol.compensator
    if comp is not None:
        if isinstance(comp, Hashable):
            try:
                w = _compensator_on_grid(comp, model, loop)
            except TypeError:  # a frozen dataclass with an unhashable field
                w = comp.frequency_response(f, T)
        else:
            w = comp.frequency_response(f, T)
        resp = resp * w
    return f, resp * plant


@functools.lru_cache(maxsize=64)
def _delay_on_grid(model: TwoMassParams, loop: LoopStructure) -> ComplexArray:
    """``z^-d`` of the computation delay on the grid (read-only, cached)."""
    _, _, z = _plant_on_grid(model, loop)
    d = z ** (-loop.computation_delay_samples)
    d.setflags(write=False)
    return d


def _refine_roots(
    ol: OpenLoop,
    lo: FloatArray,
    hi: FloatArray,
    g_lo: FloatArray,
    g_hi: FloatArray,
    phase: NDArray[np.bool_],
) -> FloatArray:
    """Roots of ``Im L`` (where ``phase``) or ``log |L|`` (elsewhere) in brackets, Hz.

    All brackets at once: each step evaluates L at one point per open bracket
    in a single vectorised call (Illinois regula falsi; bisection when a
    bracket has not halved in three steps), to the tolerance of the scalar
    brentq it replaces (``1e-12 + 4 eps |f|`` Hz). ``g_lo`` and ``g_hi`` are
    the function at the bracket ends, of opposite signs (or zero).
    """
    a, b = lo.astype(float), hi.astype(float)
    fa, fb = g_lo.astype(float), g_hi.astype(float)
    root = np.where(fa == 0.0, a, b)
    active = (fa != 0.0) & (fb != 0.0)
    history = [np.abs(b - a)] * _REFINE_SLOW_STEPS
    eps4 = 4.0 * np.finfo(float).eps
    for _ in range(_REFINE_MAX_STEPS):
        width = np.abs(b - a)
        tol = _REFINE_XTOL + eps4 * np.abs(b)
        active &= width > tol
        if not active.any():
            break
        i = np.nonzero(active)[0]
        ai, bi, fai, fbi, tol_i = a[i], b[i], fa[i], fb[i], tol[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = bi - fbi * (bi - ai) / (fbi - fai)
        # As brentq: a step of at least half the tolerance, so that a secant creeping
        # up on the root from one side (rounding noise in L) closes the bracket.
        inward = np.sign(ai - bi)
        c = np.where(np.abs(c - bi) < 0.5 * tol_i, bi + inward * 0.5 * tol_i, c)
        bisect = ~((c > np.minimum(ai, bi)) & (c < np.maximum(ai, bi)))
        bisect |= width[i] > 0.5 * history[0][i]
        c = np.where(bisect, 0.5 * (ai + bi), c)
        lc = ol(c)
        with np.errstate(divide="ignore"):
            fc = np.where(phase[i], lc.imag, np.log(np.abs(lc)))
        root[i] = c
        active[i[fc == 0.0]] = False
        # The root lies between c and b when their signs differ: b becomes the kept end.
        flip = np.signbit(fc) != np.signbit(fbi)
        a[i] = np.where(flip, bi, ai)
        # Illinois: the same end kept again has its value halved (not after a bisection).
        fa[i] = np.where(flip, fbi, np.where(bisect, fai, 0.5 * fai))
        b[i], fb[i] = c, fc
        history = [*history[1:], np.abs(b - a)]
    return root


def _scalar(loop_fn: OpenLoop, f: float) -> complex:
    return complex(loop_fn(np.array([f]))[0])


def _wrap_deg(x: float) -> float:
    """Wrap degrees to (-180, 180]."""
    y = (x + 180.0) % 360.0 - 180.0
    return 180.0 if y == -180.0 else y


def _summarise(phase: list[Crossing], gain: list[Crossing], stable: bool | None = None) -> Margins:
    phase.sort(key=lambda c: c.freq_hz)
    gain.sort(key=lambda c: c.freq_hz)
    positive = [c for c in phase if c.margin > 0.0]
    gm = min(positive, key=lambda c: c.margin) if positive else None
    pm = min(gain, key=lambda c: abs(c.margin)) if gain else None
    return Margins(
        gain_margin_db=gm.margin if gm else math.inf,
        gm_freq_hz=gm.freq_hz if gm else math.nan,
        phase_margin_deg=pm.margin if pm else math.inf,
        pm_freq_hz=pm.freq_hz if pm else math.nan,
        phase_crossings=tuple(phase),
        gain_crossings=tuple(gain),
        closed_loop_stable=stable,
    )


def _model_crossings(
    ol: OpenLoop, with_gain_crossings: bool = True
) -> tuple[list[Crossing], list[Crossing]]:
    """All phase and gain crossings of a model loop, refined by root finding.

    Bracketed on the analysis grid (sign changes of Im L, where L is left of
    the origin, and of log |L|), then refined all together
    (:func:`_refine_roots`).
    """
    f, L = _loop_on_grid(ol)
    im = L.imag
    ip = np.nonzero(np.signbit(im[:-1]) != np.signbit(im[1:]))[0]
    ip = ip[(L[ip].real < 0.0) | (L[ip + 1].real < 0.0)]
    if with_gain_crossings:
        logmag = np.log(np.abs(L))
        ig = np.nonzero(np.signbit(logmag[:-1]) != np.signbit(logmag[1:]))[0]
    else:
        logmag = np.empty(0)
        ig = np.empty(0, dtype=np.intp)
    idx = np.concatenate([ip, ig])
    is_phase = np.arange(idx.size) < ip.size
    g_lo = np.concatenate([im[ip], logmag[ig]])
    g_hi = np.concatenate([im[ip + 1], logmag[ig + 1]])
    roots = _refine_roots(ol, f[idx], f[idx + 1], g_lo, g_hi, is_phase)
    discrete = not ol.loop.is_continuous
    # L at the roots and, discrete, at Nyquist (where L is real) in one call.
    values = ol(np.append(roots, ol.loop.nyquist_hz) if discrete else roots)
    lc = values[: roots.size]
    phase: list[Crossing] = []
    gain: list[Crossing] = []
    for fc, value, is_p in zip(roots.tolist(), lc.tolist(), is_phase.tolist(), strict=True):
        if is_p:
            if value.real < 0.0 and abs(value) > _ORIGIN:
                phase.append(Crossing(fc, -20.0 * math.log10(abs(value))))
        else:
            gain.append(Crossing(fc, _wrap_deg(180.0 + math.degrees(cmath.phase(value)))))
    if discrete:
        ln = complex(values[-1])
        if ln.real < 0.0:
            phase.append(Crossing(ol.loop.nyquist_hz, -20.0 * math.log10(abs(ln))))
    phase.sort(key=lambda c: c.freq_hz)
    return phase, gain


def margins(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> Margins:
    """Gain and phase margins of the model loop (all crossings, see module docstring).

    For a closed loop that is unstable the gain margin is the (negative) gain
    change to the stability limit and the phase margin ``nan``.
    """
    # Cached: design, gain step and verify ask for the same loops (tune: 41 of 369 calls).
    try:
        return _margins_cached(model, loop, gains, cast(Hashable, compensator))
    except TypeError:  # an unhashable compensator (a frozen dataclass with a list field)
        return _margins(model, loop, gains, compensator)


@functools.lru_cache(maxsize=512)
def _margins_cached(
    model: TwoMassParams, loop: LoopStructure, gains: SpeedGains, compensator: Hashable
) -> Margins:
    return _margins(model, loop, gains, cast("Compensator | None", compensator))


def _margins(
    model: TwoMassParams, loop: LoopStructure, gains: SpeedGains, compensator: Compensator | None
) -> Margins:
    ol = open_loop(model, loop, gains, compensator)
    phase, gain = _model_crossings(ol)
    A0, A1 = ol.closed_loop_matrices()
    stable = _stability_measure(A0 + A1, loop.is_continuous, model.omega_p_rad_s) < 0.0
    summary = _summarise(phase, gain, stable)
    if stable:
        return summary
    k_star = _max_multiplier(ol)
    return replace(
        summary,
        gain_margin_db=20.0 * math.log10(k_star) if k_star > 0.0 else -math.inf,
        gm_freq_hz=math.nan,
        phase_margin_deg=math.nan,
        pm_freq_hz=math.nan,
    )


def margins_from_frf(
    freq_hz: ArrayLike,
    open_loop_frf: ArrayLike,
    coherence: ArrayLike | None = None,
    coherence_min: float = 0.8,
) -> Margins:
    """Margins of a measured open loop, with the definitions of :func:`margins`.

    Parameters
    ----------
    freq_hz : array_like, shape (n,)
        Ascending frequencies, Hz.
    open_loop_frf : array_like of complex, shape (n,)
        Measured open loop L at ``freq_hz``.
    coherence : array_like, shape (n,), optional
        Coherence of each bin (0..1); ``None``: every bin is used.
    coherence_min : float
        Bins below this coherence are ignored; a crossing is only located
        between two neighbouring bins that both pass.

    Notes
    -----
    Crossings are located by linear interpolation between neighbouring bins:
    of the imaginary part (phase crossings) and of log |L| and the unwrapped
    phase (gain crossings).
    """
    f = np.asarray(freq_hz, dtype=float)
    L = np.asarray(open_loop_frf, dtype=complex)
    if f.ndim != 1 or f.shape != L.shape:
        raise DesignError("open-loop FRF: frequency and response arrays must have the same shape")
    if f.size < 2 or np.any(np.diff(f) <= 0.0):
        raise DesignError("open-loop FRF: need at least two bins at ascending frequencies")
    if coherence is None:
        ok = np.ones(f.shape, dtype=bool)
    else:
        coh = np.asarray(coherence, dtype=float)
        if coh.shape != f.shape:
            raise DesignError("open-loop FRF: coherence must have one value per bin")
        ok = coh >= coherence_min
    ok &= np.isfinite(L) & (np.abs(L) > 0.0)
    if not np.any(ok[:-1] & ok[1:]):
        raise DesignError(
            f"open-loop FRF: no two neighbouring bins reach coherence {coherence_min}; "
            "measure longer or with more excitation"
        )
    phase: list[Crossing] = []
    gain: list[Crossing] = []
    for i in np.nonzero(ok[:-1] & ok[1:])[0]:
        a, b = L[i], L[i + 1]
        if (a.imag < 0.0) != (b.imag < 0.0) and a.imag != b.imag:
            t = a.imag / (a.imag - b.imag)
            lc = a + t * (b - a)
            if lc.real < 0.0:
                fc = f[i] + t * (f[i + 1] - f[i])
                phase.append(Crossing(float(fc), -20.0 * math.log10(abs(lc.real))))
        ma, mb = math.log(abs(a)), math.log(abs(b))
        if (ma < 0.0) != (mb < 0.0):
            t = ma / (ma - mb)
            ph = np.angle(a) + t * np.angle(b / a)
            fc = f[i] + t * (f[i + 1] - f[i])
            gain.append(Crossing(float(fc), _wrap_deg(180.0 + math.degrees(ph))))
    return _summarise(phase, gain)


def _stability_measure(A: FloatArray, continuous: bool, omega_scale: float) -> float:
    """Negative when stable: spectral radius - 1 (discrete) or abscissa / scale (continuous)."""
    eig = np.linalg.eigvals(A)
    if continuous:
        return float(np.max(eig.real)) / omega_scale + _STABILITY_TOLERANCE
    return float(np.max(np.abs(eig))) - 1.0 + _STABILITY_TOLERANCE


def is_stable(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> bool:
    """Whether the closed loop with these gains is stable (from its poles)."""
    A0, A1 = open_loop(model, loop, gains, compensator).closed_loop_matrices()
    return _stability_measure(A0 + A1, loop.is_continuous, model.omega_p_rad_s) < 0.0


def closed_loop_poles(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> ComplexArray:
    """Closed-loop poles: z (discrete) or s in rad/s (continuous), shape (n,)."""
    A0, A1 = open_loop(model, loop, gains, compensator).closed_loop_matrices()
    return np.asarray(np.linalg.eigvals(A0 + A1), dtype=np.complex128)


def _max_multiplier(ol: OpenLoop) -> float:
    model, loop = ol.model, ol.loop
    A0, A1 = ol.closed_loop_matrices()

    def unstable(k: float) -> bool:
        return _stability_measure(A0 + k * A1, loop.is_continuous, model.omega_p_rad_s) >= 0.0

    g_now = ol.gains.relative_gain(model)
    decades = math.log10(_G_SCAN_MAX / _G_SCAN_MIN)
    grid = list(
        np.logspace(
            math.log10(_G_SCAN_MIN), math.log10(_G_SCAN_MAX), int(decades * _SCAN_PER_DECADE) + 1
        )
        / g_now
    )
    # Poles can only cross the boundary where k L = -1: seed the scan just past those gains.
    phase, _ = _model_crossings(ol, with_gain_crossings=False)
    for c in phase:
        k = 10.0 ** (c.margin / 20.0)
        grid.extend([k * (1.0 - 1e-6), k * (1.0 + 1e-6)])
    previous: float | None = None
    for k in sorted(set(grid)):
        if unstable(k):
            if previous is None:
                return 0.0
            k_lo, k_hi = previous, k
            break
        previous = k
    else:
        return math.inf
    for _ in range(_BISECTION_STEPS):
        if k_hi / k_lo < 1.0 + _BISECTION_RTOL:
            break
        mid = math.sqrt(k_lo * k_hi)
        if unstable(mid):
            k_hi = mid
        else:
            k_lo = mid
    return math.sqrt(k_lo * k_hi)


def max_stable_gain_multiplier(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> float:
    """Largest factor k on (Kp, Ki) with a stable closed loop for every multiplier in (0, k).

    Returns 0 if the loop is unstable even at the smallest scanned gain
    (G = 1e-4) and ``inf`` if it is still stable at G = 1e3.
    """
    # Cached as margins(): detuning tables of apply and verify share loops.
    try:
        return _max_stable_cached(model, loop, gains, cast(Hashable, compensator))
    except TypeError:  # an unhashable compensator
        return _max_multiplier(open_loop(model, loop, gains, compensator))


@functools.lru_cache(maxsize=512)
def _max_stable_cached(
    model: TwoMassParams, loop: LoopStructure, gains: SpeedGains, compensator: Hashable
) -> float:
    comp = cast("Compensator | None", compensator)
    return _max_multiplier(open_loop(model, loop, gains, comp))


def max_relative_gain_p(
    model: TwoMassParams,
    loop: LoopStructure,
    compensator: Compensator | None = None,
) -> float:
    """Largest stable relative gain G = Kp / ((Jm + Jl) omega_p) with a P controller (Ki = 0)."""
    return max_stable_gain_multiplier(
        model, loop, SpeedGains.from_relative_gain(model, 1.0), compensator
    )


def detuning_table(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains | None,
    compensator: Compensator | None = None,
    shifts: Sequence[float] | ArrayLike = DEFAULT_SHIFTS,
) -> DetuningTable:
    """Largest stable gain when the real resonance is ``(1 + shift)`` times the identified one.

    The compensator and gains stay as designed for ``model``; the real plant
    is :func:`tuner.design.loop.detuned` (stiffness scaled). ``gains=None`` means a
    P controller at G = 1, so the multipliers read as relative gains.
    """
    g = gains if gains is not None else SpeedGains.from_relative_gain(model, 1.0)
    g_rel = g.relative_gain(model)
    rows = []
    for shift in np.atleast_1d(np.asarray(shifts, dtype=float)):
        real = detuned(model, float(shift))
        k = max_stable_gain_multiplier(real, loop, g, compensator)
        rows.append(
            DetuningRow(
                shift=float(shift),
                resonance_hz=real.resonance_hz,
                max_gain_multiplier=k,
                max_relative_gain=k * g_rel,
                stable_at_gains=k > 1.0,
            )
        )
    rows.sort(key=lambda r: r.shift)
    return DetuningTable(tuple(rows))


def ci_shifts(
    model: TwoMassParams, resonance_ci_hz: tuple[float, float] | None, points: int = 7
) -> FloatArray:
    """Resonance shifts covering an identified interval (``None``: +-10 %), shape (points,)."""
    if resonance_ci_hz is None:
        lo, hi = 0.9 * model.resonance_hz, 1.1 * model.resonance_hz
    else:
        lo, hi = sorted(float(x) for x in resonance_ci_hz)
        if not (0.0 < lo <= model.resonance_hz <= hi):
            raise DesignError(
                f"resonance interval {lo:.1f}..{hi:.1f} Hz does not contain the "
                f"identified {model.resonance_hz:.1f} Hz"
            )
    shifts = np.linspace(lo, hi, points) / model.resonance_hz - 1.0
    return np.asarray(np.union1d(shifts, [0.0]), dtype=float)


def worst_case_gain_multiplier(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains | None,
    compensator: Compensator | None,
    resonance_ci_hz: tuple[float, float] | None = None,
    points: int = 7,
) -> DetuningRow:
    """The detuning row with the smallest stable gain over the resonance interval."""
    table = detuning_table(
        model, loop, gains, compensator, ci_shifts(model, resonance_ci_hz, points)
    )
    return table.worst()


def bandwidth(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> Bandwidth:
    """Crossover and -3 dB closed-loop bandwidth of the speed loop (lowest such frequency)."""
    ol = open_loop(model, loop, gains, compensator)
    f, L = _loop_on_grid(ol)
    _, gain = _model_crossings(ol)
    crossover = gain[0].freq_hz if gain else math.nan
    closed = np.abs(L / (1.0 + L))
    below = np.nonzero(closed < 1.0 / math.sqrt(2.0))[0]
    f3 = math.nan
    if below.size and below[0] > 0:
        i = int(below[0])
        target = 1.0 / math.sqrt(2.0)

        def excess(x: float) -> float:
            lv = _scalar(ol, x)
            return abs(lv / (1.0 + lv)) - target

        f3 = scipy.optimize.brentq(excess, f[i - 1], f[i], xtol=1e-9)
    return Bandwidth(crossover_hz=crossover, closed_loop_3db_hz=f3)


@dataclass(frozen=True)
class DriftRange:
    """How far the real resonance may drift with the loop at fixed gains and compensator.

    Shifts are relative to the identified resonance (-0.1 = the real one 10 %
    lower); each range is the interval around 0 over which the property holds
    throughout (checked on a grid of ``step`` and refined at the edges).

    Attributes
    ----------
    stable : (float, float)
        Shifts between which the closed loop stays stable.
    margins : (float, float)
        Shifts between which it also keeps ``min_gm_db`` and ``min_pm_deg``;
        ``(nan, nan)`` when the identified plant itself misses them.
    min_gm_db, min_pm_deg : float
        The margins asked for, dB and deg.
    limit : float
        Largest shift searched either way: a range edge at ``+-limit`` means
        "at least this far".
    """

    stable: tuple[float, float]
    margins: tuple[float, float]
    min_gm_db: float
    min_pm_deg: float
    limit: float

    def covers(self, allowance: float) -> bool:
        """True when the margins hold for every drift within +-``allowance``."""
        lo, hi = self.margins
        return bool(lo <= -allowance + 1e-9 and hi >= allowance - 1e-9)


def _edge(ok: Callable[[float], bool], inside: float, outside: float, steps: int) -> float:
    """Bisect between a shift where ``ok`` holds and one where it does not."""
    for _ in range(steps):
        mid = 0.5 * (inside + outside)
        if ok(mid):
            inside = mid
        else:
            outside = mid
    return inside


def drift_range(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None,
    min_gm_db: float,
    min_pm_deg: float,
    limit: float = 0.3,
    step: float = 0.01,
    refine_steps: int = 6,
) -> DriftRange:
    """The drift of the real resonance that the loop at ``gains`` tolerates.

    The compensator and the gains stay as they are; the real plant is
    :func:`tuner.design.loop.detuned` by each shift (stiffness scaled, inertias
    kept). Stability comes from the closed-loop poles, the margins from
    :func:`margins` (all crossings).

    Parameters
    ----------
    limit : float
        Largest relative shift searched each way.
    step : float
        Grid of the search, relative shift; edges are refined by bisection to
        ``step / 2**refine_steps``.
    """
    # Cached: the gain step and verify check the same loop.
    key = cast(Hashable, compensator)
    try:
        return _drift_range_cached(
            model, loop, gains, key, min_gm_db, min_pm_deg, limit, step, refine_steps
        )
    except TypeError:  # an unhashable compensator
        return _drift_range(
            model, loop, gains, compensator, min_gm_db, min_pm_deg, limit, step, refine_steps
        )


@functools.lru_cache(maxsize=64)
def _drift_range_cached(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Hashable,
    min_gm_db: float,
    min_pm_deg: float,
    limit: float,
    step: float,
    refine_steps: int,
) -> DriftRange:
    comp = cast("Compensator | None", compensator)
    return _drift_range(model, loop, gains, comp, min_gm_db, min_pm_deg, limit, step, refine_steps)


def _drift_range(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None,
    min_gm_db: float,
    min_pm_deg: float,
    limit: float,
    step: float,
    refine_steps: int,
) -> DriftRange:
    def plant(shift: float) -> TwoMassParams:
        return detuned(model, shift) if shift else model

    def stable(shift: float) -> bool:
        return is_stable(plant(shift), loop, gains, compensator)

    def keeps(shift: float) -> bool:
        return margins(plant(shift), loop, gains, compensator).meets(min_gm_db, min_pm_deg)

    def extent(ok: Callable[[float], bool], sign: float) -> float:
        n = round(limit / step)
        last = 0.0
        for i in range(1, n + 1):
            shift = sign * i * step
            if not ok(shift):
                return _edge(ok, last, shift, refine_steps)
            last = shift
        return sign * limit

    nan_pair = (math.nan, math.nan)
    stable_range = (extent(stable, -1.0), extent(stable, 1.0)) if stable(0.0) else nan_pair
    margin_range = (extent(keeps, -1.0), extent(keeps, 1.0)) if keeps(0.0) else nan_pair
    return DriftRange(
        stable=stable_range,
        margins=margin_range,
        min_gm_db=min_gm_db,
        min_pm_deg=min_pm_deg,
        limit=limit,
    )
