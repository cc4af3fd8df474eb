"""An independent time-domain simulation of the drive's speed loop, for the tests.

Deliberately shares nothing with :mod:`tuner.design.loop`: the mechanics are
integrated with classic RK4 in sub-steps of the control period (no matrix
exponential, no state-space algebra), and the firmware is written as the
difference equations the drive runs (incremental PI, FIR with a delay line
and linear interpolation, the notch recursion, a computation-delay queue).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SimPlant:
    """Two-mass plant and current-loop lag, SI units."""

    jm: float
    jl: float
    ks: float
    kv: float
    lag_pole_rad_s: float = 2000.0


def _derivative(p: SimPlant, x: list[float], u: float) -> list[float]:
    i1, i2, wm, wl, twist = x
    a = p.lag_pole_rad_s
    shaft = p.ks * twist + p.kv * (wm - wl)
    return [a * (u - i1), a * (i1 - i2), (i2 - shaft) / p.jm, shaft / p.jl, wm - wl]


def _rk4(p: SimPlant, x: list[float], u: float, h: float) -> list[float]:
    k1 = _derivative(p, x, u)
    k2 = _derivative(p, [xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=True)], u)
    k3 = _derivative(p, [xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=True)], u)
    k4 = _derivative(p, [xi + h * ki for xi, ki in zip(x, k3, strict=True)], u)
    return [
        xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    ]


def simulate(
    plant: SimPlant,
    kp: float,
    ki: float,
    *,
    sample_period_s: float = 125e-6,
    feedback: str = "motor",
    fir_delay_samples: float | None = None,
    notch: tuple[float, float, float, float, float] | None = None,
    computation_delay_samples: int = 0,
    biquads: list[tuple[tuple[float, ...], tuple[float, ...]]] | None = None,
    filter_steps_per_period: int = 1,
    samples: int = 3000,
    substeps: int = 8,
    initial_twist_rad: float = 1e-4,
) -> np.ndarray:
    """Regulate the speed to zero from an initial shaft twist; return the measured speed.

    ``biquads`` are ``(b, a)`` stages (``a[0] = 1``) on the torque command, run
    ``filter_steps_per_period`` times a control period on the held command (a
    current-loop-rate filter): the plant gets each filter output for its share of
    the RK4 sub-steps.

    Returns
    -------
    numpy.ndarray, shape (samples,)
        The fed-back speed at each sampling instant, rad/s.
    """
    if substeps % filter_steps_per_period:
        raise ValueError("substeps must be a multiple of filter_steps_per_period")
    bq_state = [[0.0, 0.0, 0.0, 0.0] for _ in biquads or []]  # x1, x2, y1, y2
    T = sample_period_s
    h = T / substeps
    x = [0.0, 0.0, 0.0, 0.0, initial_twist_rad]
    u_pi = 0.0
    e_prev = 0.0
    fir_line: deque[float] = deque([0.0] * (math.ceil(fir_delay_samples or 0) + 2))
    nx = [0.0, 0.0]  # notch x[k-1], x[k-2]
    ny = [0.0, 0.0]  # notch y[k-1], y[k-2]
    delay_line: deque[float] = deque([0.0] * computation_delay_samples)
    out = np.empty(samples)
    for k in range(samples):
        y = x[2] if feedback == "motor" else x[3]
        out[k] = y
        e = -y
        u_pi += kp * (e - e_prev) + ki * T * e
        e_prev = e
        v = u_pi
        if fir_delay_samples is not None:
            fir_line.appendleft(v)
            fir_line.pop()
            m = math.floor(fir_delay_samples)
            frac = fir_delay_samples - m
            delayed = (1.0 - frac) * fir_line[m] + frac * fir_line[m + 1]
            v = 0.5 * v + 0.5 * delayed
        if notch is not None:
            k1, k2, k3, k4, k5 = notch
            yn = k1 * ny[0] - k2 * ny[1] + k3 * v - k4 * nx[0] + k5 * nx[1]
            nx = [v, nx[0]]
            ny = [yn, ny[0]]
            v = yn
        if computation_delay_samples:
            delay_line.append(v)
            v = delay_line.popleft()
        commands = [v]
        if biquads:
            commands = []
            for _ in range(filter_steps_per_period):
                w = v
                for (b, a), st in zip(biquads, bq_state, strict=True):
                    yb = b[0] * w + b[1] * st[0] + b[2] * st[1] - a[1] * st[2] - a[2] * st[3]
                    st[:] = [w, st[0], yb, st[2]]
                    w = yb
                commands.append(w)
        for u in commands:
            for _ in range(substeps // len(commands)):
                x = _rk4(plant, x, u, h)
    return out


def growth_ratio(speed: np.ndarray) -> float:
    """Peak |speed| over the last quarter divided by the peak over the second quarter."""
    n = speed.size
    early = float(np.max(np.abs(speed[n // 4 : n // 2])))
    late = float(np.max(np.abs(speed[3 * n // 4 :])))
    return late / early
