"""A small simulator of the paper's drive for synthetic identification data.

Two-mass plant (exact ZOH discretisation at the control period), current-loop
lag (double real pole), incremental PI speed loop at the control period, speed
sensor with quantisation and white noise, and a capture at the SYNC period:
per SYNC sample k the injected offset d[k] (held for the whole SYNC period),
the torque demand u[k] and the measured speed y[k] at t_k. Several seeds are
simulated at once (one column each) to keep Python loops few.

Test-only: the identification package must not see the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from identification.twomass import TwoMassParams

FloatArray = NDArray[np.float64]

PAPER = TwoMassParams(jm=0.00073, jl=0.00073, ks=350.0, kv=0.004)


@dataclass(frozen=True)
class Capture:
    """SYNC-rate samples, shape (n, seeds) each."""

    injected_nm: FloatArray
    torque_nm: FloatArray
    speed_rad_s: FloatArray
    load_speed_rad_s: FloatArray
    motor_speed_rad_s: FloatArray
    sample_period_s: float


def plant(
    resonance_hz: float, zeta: float, resonance_ratio: float, j_total: float = 0.00146
) -> TwoMassParams:
    """A two-mass plant with the given modal figures."""
    return TwoMassParams.from_modal(j_total, resonance_hz, resonance_ratio, zeta)


def simulate(
    params: TwoMassParams,
    injected_nm: FloatArray,
    *,
    seeds: int = 1,
    seed: int = 0,
    feedback: str = "motor",
    closed_loop: bool = True,
    speed_loop_hz: float = 15.0,
    integral_ratio: float = 0.1,
    speed_setpoint_rad_s: float = 10.0,
    lag_pole_rad_s: float | None = 2000.0,
    quantum_rad_s: float = 0.15,
    noise_rad_s: float = 0.05,
    control_period_s: float = 125e-6,
    sync_period_s: float = 1e-3,
    gains: tuple[float, float] | None = None,
) -> Capture:
    """Run the drive on an injected torque offset sampled at the SYNC period.

    Parameters
    ----------
    params : TwoMassParams
        The plant.
    injected_nm : ndarray, shape (n,) or (n, seeds)
        Torque offset per SYNC sample, N m.
    seeds : int
        Independent noise realisations simulated side by side.
    speed_loop_hz : float
        Rigid-body crossover of the PI speed loop, Hz (Kp = J * 2 pi f).
    integral_ratio : float
        Integral corner as a fraction of the crossover.
    gains : tuple of float, optional
        (Kp N m s/rad, Ki N m/rad) instead of the two above.
    """
    sub = round(sync_period_s / control_period_s)
    d = np.asarray(injected_nm, dtype=np.float64)
    if d.ndim == 1:
        d = np.repeat(d[:, None], seeds, axis=1)
    n, batch = d.shape
    jm, jl, ks, kv = params.jm, params.jl, params.ks, params.kv
    # States: twist, omega_m, omega_l, lag1, lag2 (torque), input: torque command.
    a = np.zeros((5, 5))
    a[0, 1], a[0, 2] = 1.0, -1.0
    a[1, :3] = [-ks / jm, -kv / jm, kv / jm]
    a[2, :3] = [ks / jl, kv / jl, -kv / jl]
    b = np.zeros(5)
    if lag_pole_rad_s is None:
        a = a[:3, :3]
        b = np.array([0.0, 1.0 / jm, 0.0])
    else:
        wc = lag_pole_rad_s
        a[1, 4] = 1.0 / jm
        a[3, 3], a[4, 3], a[4, 4] = -wc, wc, -wc
        b[3] = wc
    m = a.shape[0]
    aug = np.zeros((m + 1, m + 1))
    aug[:m, :m], aug[:m, m] = a * control_period_s, b * control_period_s
    e = expm(aug)
    ad, bd = e[:m, :m], e[:m, m]
    rng = np.random.default_rng(seed)
    x = np.zeros((m, batch))
    x[1, :] = x[2, :] = speed_setpoint_rad_s
    fb = 1 if feedback == "motor" else 2
    if gains is None:
        kp = params.j_total * 2.0 * np.pi * speed_loop_hz
        ki = kp * 2.0 * np.pi * speed_loop_hz * integral_ratio * control_period_s
    else:
        kp, ki = gains[0], gains[1] * control_period_s
    m_pi = np.zeros(batch)
    err_prev = np.zeros(batch)
    u = np.empty((n, batch))
    y = np.empty((n, batch))
    ym = np.empty((n, batch))
    yl = np.empty((n, batch))
    noise = rng.standard_normal((n, sub, batch)) * noise_rad_s
    for k in range(n):
        dk = d[k]
        for j in range(sub):
            meas = x[fb] + noise[k, j]
            if quantum_rad_s > 0.0:
                meas = np.round(meas / quantum_rad_s) * quantum_rad_s
            if closed_loop:
                err = speed_setpoint_rad_s - meas
                m_pi = m_pi + kp * (err - err_prev) + ki * err
                err_prev = err
                cmd = m_pi + dk
            else:
                cmd = dk
            if j == 0:
                u[k], y[k], ym[k], yl[k] = cmd, meas, x[1], x[2]
            x = ad @ x + np.outer(bd, cmd)
    return Capture(d, u, y, yl, ym, sync_period_s)


def speed_loop_gains(
    params: TwoMassParams,
    *,
    feedback: str = "motor",
    speed_loop_hz: float = 15.0,
    integral_ratio: float = 0.1,
    lag_pole_rad_s: float | None = 2000.0,
    control_period_s: float = 125e-6,
) -> tuple[float, float, float]:
    """(Kp N m s/rad, Ki N m/rad, crossover Hz) of a stable PI loop, lowering the crossover
    until the loop (plant, lag and PI at the control period) is stable with margin."""
    jm, jl, ks, kv = params.jm, params.jl, params.ks, params.kv
    a = np.zeros((5, 5))
    a[0, 1], a[0, 2] = 1.0, -1.0
    a[1, :3] = [-ks / jm, -kv / jm, kv / jm]
    a[2, :3] = [ks / jl, kv / jl, -kv / jl]
    b = np.zeros(5)
    if lag_pole_rad_s is None:
        a, b = a[:3, :3], np.array([0.0, 1.0 / jm, 0.0])
    else:
        wc = lag_pole_rad_s
        a[1, 4] = 1.0 / jm
        a[3, 3], a[4, 3], a[4, 4] = -wc, wc, -wc
        b[3] = wc
    m = a.shape[0]
    aug = np.zeros((m + 1, m + 1))
    aug[:m, :m], aug[:m, m] = a * control_period_s, b * control_period_s
    e = expm(aug)
    ad, bd = e[:m, :m], e[:m, m]
    c = np.zeros(m)
    c[1 if feedback == "motor" else 2] = 1.0
    hz = speed_loop_hz
    while hz > 0.05:
        kp = params.j_total * 2.0 * np.pi * hz
        ki = kp * 2.0 * np.pi * hz * integral_ratio
        ki_t = ki * control_period_s
        closed = np.zeros((m + 1, m + 1))
        closed[:m, :m] = ad - np.outer(bd, (kp + ki_t) * c)
        closed[:m, m] = bd
        closed[m, :m] = -ki_t * c
        closed[m, m] = 1.0
        # Decay within about 0.3 s per mode at 8 kHz: a loop that rings on its own is no test.
        if np.max(np.abs(np.linalg.eigvals(closed))) < 1.0 - 1e-6:
            return kp, ki, hz
        hz /= 2.0
    raise ValueError("no stable speed-loop gain found")
