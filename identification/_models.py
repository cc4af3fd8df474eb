"""Sampled-data responses of the two-mass model as a capture sees them (private).

Two views of the same plant:

* direct: speed per torque demand, the plant (with the optional current-loop
  lag) discretised with a zero-order hold at the capture period, times an
  effective delay. Right for open-loop data.
* lifted: speed per injected torque offset of the closed speed loop, with the
  incremental PI running at the drive's control period inside each capture
  period (the loop acts between samples, which no sampled torque demand shows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from identification._dsp import companion, zoh_tf

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]


@dataclass(frozen=True)
class SpeedLoop:
    """The drive's PI speed controller during a closed-loop experiment.

    Incremental form at the control period T: dM = Kp d(error) + Ki T error.

    Attributes
    ----------
    kp_nm_s_rad : float
        Proportional gain Kp, N m s/rad.
    ki_nm_rad : float
        Integral gain Ki, N m/rad.
    control_period_s : float
        Period the controller runs at inside the drive, s.
    compensator_num, compensator_den : tuple of float
        The drive's series compensator on the PI output, b0 + b1 z^-1 + ... over
        1 + a1 z^-1 + ... at the control period (FIR taps, or a notch's
        (K3, -K4, K5) over (1, -K1, K2)); ``(1.0,)``/``(1.0,)`` for none. A
        compensator active during the experiment is part of the loop the fit
        models, like the PI.
    """

    kp_nm_s_rad: float
    ki_nm_rad: float
    control_period_s: float = 125e-6
    compensator_num: tuple[float, ...] = (1.0,)
    compensator_den: tuple[float, ...] = (1.0,)

    @property
    def has_compensator(self) -> bool:
        """True unless the series stage is the identity."""
        return tuple(self.compensator_num) != (1.0,) or tuple(self.compensator_den) != (1.0,)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.kp_nm_s_rad) and self.kp_nm_s_rad >= 0.0):
            raise ValueError(f"kp must be non-negative, got {self.kp_nm_s_rad!r}")
        if not (math.isfinite(self.ki_nm_rad) and self.ki_nm_rad >= 0.0):
            raise ValueError(f"ki must be non-negative, got {self.ki_nm_rad!r}")
        if not (math.isfinite(self.control_period_s) and self.control_period_s > 0.0):
            raise ValueError(f"control period must be positive, got {self.control_period_s!r}")
        if not self.compensator_num or not self.compensator_den or self.compensator_den[0] == 0:
            raise ValueError("the compensator needs a numerator and a monic-able denominator")


def plant_tf(
    jm: float,
    jl: float,
    ks: float,
    kv: float,
    feedback: str,
    lag_pole_rad_s: float | None,
    pade_delay_s: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Continuous speed-per-torque transfer function, monic denominator."""
    j = jm + jl
    num = np.array([jl, kv, ks]) if feedback == "motor" else np.array([kv, ks])
    den = np.array([jm * jl, kv * j, ks * j, 0.0])
    num, den = _lag_and_delay(num, den, lag_pole_rad_s, pade_delay_s)
    return num / den[0], den / den[0]


def rigid_tf(
    j_total: float, lag_pole_rad_s: float | None, pade_delay_s: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Continuous speed per torque of a rigid body 1/(J s) (lag, Pade delay as in
    :func:`plant_tf`), monic denominator."""
    num, den = np.array([1.0 / j_total]), np.array([1.0, 0.0])
    return _lag_and_delay(num, den, lag_pole_rad_s, pade_delay_s)


def _lag_and_delay(
    num: FloatArray, den: FloatArray, lag_pole_rad_s: float | None, pade_delay_s: float
) -> tuple[FloatArray, FloatArray]:
    """``num/den`` in series with the current loop's double lag pole and a first-order
    Pade delay (either left out when ``None`` / 0)."""
    n: NDArray[Any] = np.asarray(num)
    d: NDArray[Any] = np.asarray(den)
    # np.convolve is np.polymul without its poly1d round trip (most of its cost, paid on
    # every evaluation of a fit); the leading coefficients here are never zero, which is
    # all that round trip would trim.
    if lag_pole_rad_s is not None:
        wc = lag_pole_rad_s
        n = n * wc**2
        d = np.convolve(d, [1.0, 2.0 * wc, wc**2])
    if pade_delay_s > 0.0:
        n = np.convolve(n, [-pade_delay_s / 2.0, 1.0])
        d = np.convolve(d, [pade_delay_s / 2.0, 1.0])
    return np.asarray(n, dtype=np.float64), np.asarray(d, dtype=np.float64)


def direct_response(
    num: FloatArray, den: FloatArray, freq_hz: FloatArray, sample_period_s: float, delay_s: float
) -> tuple[ComplexArray, FloatArray]:
    """ZOH-discretised response at ``freq_hz`` and its discrete denominator (in z)."""
    numd, dend = zoh_tf(num, den, sample_period_s)
    omega = 2.0 * math.pi * freq_hz
    z = np.exp(1j * omega * sample_period_s)
    h = np.polyval(numd, z) / np.polyval(dend, z) * np.exp(-1j * omega * delay_s)
    return np.asarray(h, dtype=np.complex128), np.asarray(dend, dtype=np.float64)


def _compensator_ss(loop: SpeedLoop) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """State space (A, B, C, D) of the series compensator at the control period."""
    if not loop.has_compensator:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0
    b = np.asarray(loop.compensator_num, dtype=float)
    a = np.asarray(loop.compensator_den, dtype=float)
    b, a = b / a[0], a / a[0]
    order = max(b.size, a.size) - 1
    if order == 0:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(b[0])
    # Coefficients in z^-1, padded to one length, are the same polynomials in z.
    num = np.pad(b, (0, order + 1 - b.size))
    den = np.pad(a, (0, order + 1 - a.size))
    ac, bc, cc = companion(num, den)
    return ac, bc, cc, float(num[0])


def lifted_response(
    num: FloatArray,
    den: FloatArray,
    loop: SpeedLoop,
    freq_hz: FloatArray,
    sample_period_s: float,
) -> tuple[ComplexArray, FloatArray]:
    """Closed-loop speed per injected offset T_dy.

    Returns
    -------
    t_dy : ndarray of complex, shape (n,)
        (rad/s)/(N m) at ``freq_hz``.
    den : ndarray of float
        Discrete closed-loop denominator (in z), for the transient term.
    """
    a, b_in, c = companion(num, den)
    n = a.shape[0]
    h = loop.control_period_s
    sub = max(1, round(sample_period_s / h))
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n] = a * h, b_in * h
    e = expm(aug)
    ad, bd = e[:n, :n], e[:n, n]
    kp, ki_t = loop.kp_nm_s_rad, loop.ki_nm_rad * h
    ac, bc, cc, dc = _compensator_ss(loop)
    q = ac.shape[0]
    # State [x, q, s]: plant, compensator, integral sum of the incremental PI.
    # PI output v = -(kp + ki T) c x + s; torque u = cc q + dc v + d; err = -c x.
    kc = (kp + ki_t) * c
    m = np.zeros((n + q + 1, n + q + 1))
    m[:n, :n] = ad - dc * np.outer(bd, kc)
    m[:n, n : n + q] = np.outer(bd, cc)
    m[:n, -1] = dc * bd
    m[n : n + q, :n] = -np.outer(bc, kc)
    m[n : n + q, n : n + q] = ac
    m[n : n + q, -1] = bc
    m[-1, :n] = -ki_t * c
    m[-1, -1] = 1.0
    nd = np.concatenate([bd, np.zeros(q + 1)])
    phi = np.eye(n + q + 1)
    gamma = np.zeros(n + q + 1)
    for _ in range(sub):
        gamma = m @ gamma + nd
        phi = m @ phi
    c_y = np.concatenate([c, np.zeros(q + 1)])
    z = np.exp(2j * math.pi * freq_hz * sample_period_s)
    if q:
        # A delay line makes phi defective (nilpotent blocks): solve instead of diagonalising.
        size = n + q + 1
        mats = z[:, None, None] * np.eye(size)[None] - phi[None]
        x = np.linalg.solve(mats, np.broadcast_to(gamma.astype(complex), (z.size, size))[..., None])
        x = x[..., 0]
        return (
            np.asarray(x @ c_y, dtype=np.complex128),
            np.asarray(np.real(np.poly(phi)), dtype=np.float64),
        )
    lam, vec = np.linalg.eig(phi)
    w = np.linalg.solve(vec, gamma.astype(complex))
    inv = 1.0 / (z[:, None] - lam[None, :])
    t_dy = inv @ ((c_y @ vec) * w)
    # np.real(np.poly(lam)): its product of (z - lam_i), without its input checks.
    poly = np.ones(1, dtype=complex)
    for root in lam:
        poly = np.convolve(poly, np.array([1.0, -root]))
    return np.asarray(t_dy, dtype=np.complex128), np.asarray(poly.real, dtype=np.float64)


def lifted_speed_responses(
    nums: FloatArray,
    dens: FloatArray,
    loop: SpeedLoop,
    freq_hz: FloatArray,
    sample_period_s: float,
) -> tuple[ComplexArray, FloatArray]:
    """:func:`lifted_response` for a batch of plants at once.

    For a search that scores hundreds of parameter sets: the small matrix work
    (exponential, lifting, eigenvalues) of every plant in one stacked call each,
    where one plant at a time pays numpy's per-call cost hundreds of times. The
    same formulas; the values agree with :func:`lifted_response` to rounding (not
    bit for bit: the sums run in another order). No series compensator.

    Parameters
    ----------
    nums, dens : ndarray, shape (b, k)
        Continuous numerators (padded to the denominators' length with leading
        zeros) and monic denominators, one plant a row.
    loop : SpeedLoop
        The speed controller (``loop.has_compensator`` false).
    freq_hz : ndarray, shape (n,)
        Frequencies, Hz.
    sample_period_s : float
        Capture period, s.

    Returns
    -------
    t_dy : ndarray of complex, shape (b, n)
        Speed per injected offset, (rad/s)/(N m).
    den : ndarray of float, shape (b, k)
        Discrete closed-loop denominators (in z).
    """
    if loop.has_compensator:
        raise ValueError("the batched loop response models no series compensator")
    batch, k = dens.shape
    n = k - 1
    h = loop.control_period_s
    sub = max(1, round(sample_period_s / h))
    aug = np.zeros((batch, n + 1, n + 1))
    aug[:, 0, :n] = -dens[:, 1:] * h
    aug[:, 1:n, : n - 1] = np.eye(n - 1) * h
    aug[:, 0, n] = h
    e = expm(aug)
    ad, bd = e[:, :n, :n], e[:, :n, n]
    c = nums[:, 1:] - nums[:, :1] * dens[:, 1:]
    kp, ki_t = loop.kp_nm_s_rad, loop.ki_nm_rad * h
    kc = (kp + ki_t) * c
    # State [x, s] as in lifted_response (no compensator: dc = 1).
    m = np.zeros((batch, n + 1, n + 1))
    m[:, :n, :n] = ad - bd[:, :, None] * kc[:, None, :]
    m[:, :n, n] = bd
    m[:, n, :n] = -ki_t * c
    m[:, n, n] = 1.0
    nd = np.concatenate([bd, np.zeros((batch, 1))], axis=1)
    phi = np.broadcast_to(np.eye(n + 1), m.shape).copy()
    gamma = np.zeros((batch, n + 1))
    for _ in range(sub):
        gamma = np.einsum("bij,bj->bi", m, gamma) + nd
        phi = m @ phi
    lam, vec = np.linalg.eig(phi)
    w = np.linalg.solve(vec, gamma.astype(complex)[:, :, None])[:, :, 0]
    c_y = np.concatenate([c, np.zeros((batch, 1))], axis=1)
    residue = np.einsum("bi,bij->bj", c_y.astype(complex), vec) * w
    z = np.exp(2j * math.pi * freq_hz * sample_period_s)
    t_dy = np.einsum("bnj,bj->bn", 1.0 / (z[None, :, None] - lam[:, None, :]), residue)
    # The characteristic polynomial from the eigenvalues, all rows at once.
    poly = np.zeros((batch, n + 2), dtype=complex)
    poly[:, 0] = 1.0
    for j in range(n + 1):
        poly[:, 1 : j + 2] = poly[:, 1 : j + 2] - lam[:, j : j + 1] * poly[:, : j + 1]
    return np.asarray(t_dy, dtype=np.complex128), np.asarray(poly.real, dtype=np.float64)
