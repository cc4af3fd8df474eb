"""Speed-loop gain tuning: the largest Kp that keeps the required margins.

Public API (stable, used by :mod:`tuner.commissioning`):

* ``tune_gains(model, loop, compensator, min_gm_db=8, min_pm_deg=45,
  ki_rule="pi_zero", pi_zero_factor=5) -> SpeedGains``
* ``ki_for(model, kp, ki_rule, pi_zero_factor) -> float``
* ``gain_report(model, loop, gains, compensator) -> GainReport`` - margins,
  largest stable multiplier and bandwidth of one setting, for before/after.
* ``design_gains_only(model, loop, present, min_gm_db=8, min_pm_deg=45,
  resonance_ci_hz=None) -> GainsOnlyDesign`` - a drive without a torque filter:
  the largest multiple of the present gains keeping the margins uncompensated.

The integral-gain rule ``"pi_zero"``: the PI zero Ki/Kp (rad/s) sits
``pi_zero_factor`` below the rigid-body crossover Kp/(Jm + Jl), i.e.
``Ki = Kp^2 / (pi_zero_factor (Jm + Jl))``. Its phase cost at crossover is
``atan(1/pi_zero_factor)`` (11 deg at 5) whatever Kp is, so the search over
Kp stays well behaved. ``"none"`` gives a P controller (Ki = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from identification.twomass import TwoMassParams
from tuner.design.loop import Compensator, LoopStructure, SpeedGains, detuned
from tuner.design.margins import (
    Bandwidth,
    Margins,
    bandwidth,
    ci_shifts,
    margins,
    max_stable_gain_multiplier,
)
from tuner.errors import DesignError

KiRule = Literal["pi_zero", "none"]

_G_MIN = 1e-3
_G_MAX = 50.0
_SCAN_PER_DECADE = 8
_BISECTION_STEPS = 14


def ki_for(
    model: TwoMassParams, kp: float, ki_rule: KiRule = "pi_zero", pi_zero_factor: float = 5.0
) -> float:
    """Integral gain Ki (N m/rad) for ``kp`` (N m s/rad) by the rule of the module docstring."""
    if ki_rule == "none":
        return 0.0
    if ki_rule != "pi_zero":
        raise DesignError(f"ki_rule must be 'pi_zero' or 'none', got {ki_rule!r}")
    if not pi_zero_factor > 0.0:
        raise DesignError(f"pi_zero_factor must be positive, got {pi_zero_factor!r}")
    return kp * kp / (pi_zero_factor * model.j_total)


def tune_gains(
    model: TwoMassParams,
    loop: LoopStructure,
    compensator: Compensator | None = None,
    min_gm_db: float = 8.0,
    min_pm_deg: float = 45.0,
    ki_rule: KiRule = "pi_zero",
    pi_zero_factor: float = 5.0,
    resonance_ci_hz: tuple[float, float] | None = None,
    ci_points: int = 5,
) -> SpeedGains:
    """The largest Kp (Ki by ``ki_rule``): stable, GM >= ``min_gm_db``, PM >= ``min_pm_deg``.

    Kp is scanned upwards in relative gain G = Kp/((Jm+Jl) omega_p) from
    1e-3; the first gain that fails (unstable or a margin short) ends the
    scan and the boundary is refined by bisection, so the result lies in the
    acceptable range connected to low gains.

    With ``resonance_ci_hz`` the margins must hold on every plant of the
    interval (``ci_points`` resonances spread over it, plus the identified
    one; :func:`tuner.design.loop.detuned`), the compensator staying as designed.

    Raises
    ------
    DesignError
        Even G = 1e-3 does not meet the margins.
    """

    def gains_at(g: float) -> SpeedGains:
        kp = g * model.j_total * model.omega_p_rad_s
        return SpeedGains(kp=kp, ki=ki_for(model, kp, ki_rule, pi_zero_factor))

    plants = [model]
    if resonance_ci_hz is not None:
        shifts = ci_shifts(model, resonance_ci_hz, ci_points)
        # Extremes first: they fail first, and all() stops at the first failure.
        order = sorted(shifts, key=lambda x: -abs(x))
        plants = [detuned(model, float(x)) for x in order]

    def acceptable(g: float) -> bool:
        gains = gains_at(g)
        return all(
            margins(p, loop, gains, compensator).meets(min_gm_db, min_pm_deg) for p in plants
        )

    grid = np.logspace(
        math.log10(_G_MIN),
        math.log10(_G_MAX),
        int(math.log10(_G_MAX / _G_MIN) * _SCAN_PER_DECADE) + 1,
    )
    if not acceptable(float(grid[0])):
        raise DesignError(
            f"no speed-loop gain meets GM >= {min_gm_db:g} dB and PM >= {min_pm_deg:g} deg "
            "for this model and compensator; relax the margins or change the compensator"
        )
    g_lo = float(grid[0])
    g_hi: float | None = None
    for g in grid[1:]:
        if not acceptable(float(g)):
            g_hi = float(g)
            break
        g_lo = float(g)
    if g_hi is not None:
        for _ in range(_BISECTION_STEPS):
            mid = math.sqrt(g_lo * g_hi)
            if acceptable(mid):
                g_lo = mid
            else:
                g_hi = mid
    return gains_at(g_lo)


@dataclass(frozen=True)
class GainReport:
    """One speed-loop setting seen through the model.

    Attributes
    ----------
    gains : SpeedGains
        The gains.
    relative_gain : float
        G = Kp / ((Jm + Jl) omega_p).
    margins : Margins
        Gain and phase margins, closed-loop stability.
    max_gain_multiplier : float
        Largest stable factor on the gains.
    bandwidth : Bandwidth
        Crossover and -3 dB closed-loop frequency, Hz.
    """

    gains: SpeedGains
    relative_gain: float
    margins: Margins
    max_gain_multiplier: float
    bandwidth: Bandwidth


def gain_report(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> GainReport:
    """Margins, stability limit and bandwidth of ``gains`` with ``compensator``."""
    return GainReport(
        gains=gains,
        relative_gain=gains.relative_gain(model),
        margins=margins(model, loop, gains, compensator),
        max_gain_multiplier=max_stable_gain_multiplier(model, loop, gains, compensator),
        bandwidth=bandwidth(model, loop, gains, compensator),
    )


def largest_gain_multiplier(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
    min_gm_db: float = 8.0,
    min_pm_deg: float = 45.0,
    resonance_ci_hz: tuple[float, float] | None = None,
    ci_points: int = 5,
    k_max: float = 50.0,
) -> float:
    """The largest k such that ``gains.scaled(k)`` keeps the margins over the interval.

    Kp and Ki scale together, so the PI zero the drive was set up with stays
    where it is (the paper's "relative gain"). The gains that pass need not
    form one interval (with a slow PI zero, very low gains lose phase margin
    too), so the answer is taken in the range that matters: when the present
    gains (k = 1) pass, the top of the passing range that holds them (k >= 1);
    otherwise the top of the nearest passing range below them (k < 1). 0 when no
    k in 1e-3 .. 1 passes.

    Parameters
    ----------
    resonance_ci_hz : (float, float), optional
        The margins must hold for a real resonance anywhere in this interval, Hz
        (checked at ``ci_points`` evenly spaced points).
    k_max : float
        Largest multiplier considered.
    """
    if resonance_ci_hz is None:
        shifts = [0.0]
    else:
        f0 = model.resonance_hz
        shifts = [
            f / f0 - 1.0
            for f in np.linspace(resonance_ci_hz[0], resonance_ci_hz[1], max(2, ci_points))
        ]
        shifts.append(0.0)
    # Extremes first: they fail first.
    plants = [detuned(model, sh) if sh else model for sh in sorted(shifts, key=lambda x: -abs(x))]

    def acceptable(k: float) -> bool:
        g = gains.scaled(k)
        for plant in plants:
            m = margins(plant, loop, g, compensator)
            if m.closed_loop_stable is False or not m.meets(min_gm_db, min_pm_deg):
                return False
        return True

    def refine(lo: float, hi: float) -> float:
        for _ in range(_BISECTION_STEPS):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if acceptable(mid) else (lo, mid)
        return lo

    step = 10.0 ** (1.0 / 8.0)  # eight log steps a decade
    if acceptable(1.0):
        k = 1.0
        while k * step <= k_max:
            if not acceptable(k * step):
                return refine(k, k * step)
            k *= step
        return k
    # Downwards from the present gains to the first k that passes.
    k = 1.0
    while k / step >= 1e-3:
        if acceptable(k / step):
            return refine(k / step, k)
        k /= step
    return 0.0


@dataclass(frozen=True)
class GainsOnlyDesign:
    """Speed-loop gains for a drive without a torque-reference filter.

    Attributes
    ----------
    gains : SpeedGains
        The gains to write: the present ones times :attr:`multiplier`.
    multiplier : float
        Factor on the present Kp and Ki (together: the drive's PI zero stays).
    relative_gain : float
        G = Kp / ((Jm + Jl) omega_p) of :attr:`gains`.
    limit_relative_gain : float
        The G at which the loop with these gains (scaled) turns unstable,
        the resonance uncompensated, at the identified resonance.
    reason : str
        One sentence for the summary.
    """

    gains: SpeedGains
    multiplier: float
    relative_gain: float
    limit_relative_gain: float
    reason: str


def design_gains_only(
    model: TwoMassParams,
    loop: LoopStructure,
    present: SpeedGains,
    min_gm_db: float = 8.0,
    min_pm_deg: float = 45.0,
    resonance_ci_hz: tuple[float, float] | None = None,
) -> GainsOnlyDesign:
    """The largest gains that keep the margins with the resonance uncompensated.

    :func:`largest_gain_multiplier` with no compensator: Kp and Ki of the
    present setting scale together, and the margins must hold for a real
    resonance anywhere in ``resonance_ci_hz``.

    Raises
    ------
    DesignError
        No multiplier in 1e-3 .. 50 keeps the margins.
    """
    k = largest_gain_multiplier(
        model,
        loop,
        present,
        None,
        min_gm_db=min_gm_db,
        min_pm_deg=min_pm_deg,
        resonance_ci_hz=resonance_ci_hz,
    )
    where = (
        f" over {resonance_ci_hz[0]:.1f}..{resonance_ci_hz[1]:.1f} Hz"
        if resonance_ci_hz is not None
        else ""
    )
    if k <= 0.0:
        raise DesignError(
            f"this drive has no torque-reference filter and no speed-loop gain keeps "
            f"{min_gm_db:g} dB / {min_pm_deg:g} deg with the resonance uncompensated{where}"
        )
    gains = present.scaled(k)
    g = gains.relative_gain(model)
    g_limit = g * max_stable_gain_multiplier(model, loop, gains, None)
    reason = (
        f"this drive has no torque-reference filter: gains tuned with the resonance "
        f"uncompensated, G {g:.2f} of the {g_limit:.2f} where the loop turns unstable "
        f"(x{k:.2f} on the present gains, {min_gm_db:g} dB / {min_pm_deg:g} deg{where})"
    )
    return GainsOnlyDesign(
        gains=gains, multiplier=k, relative_gain=g, limit_relative_gain=g_limit, reason=reason
    )
