"""The speed loop of the drive as the tuner models it: types and the loop algebra.

Public types (stable, used by :mod:`tuner.commissioning`):

* :class:`LoopStructure` - what the drive's profile says about its speed loop:
  control period, current-loop lag, computation delay, feedback side, how the
  FIR delay is realised.
* :class:`SpeedGains` - the speed PI gains ``kp`` (N m s/rad), ``ki`` (N m/rad).
* :class:`Compensator` - the protocol every series compensator satisfies
  (:mod:`tuner.design.compensators` has the concrete ones).
* :class:`OpenLoop` - the open loop L of one model, structure, gains and
  compensator: call it on frequencies in Hz for its frequency response, ask it
  for the closed-loop state matrices for pole-based stability.

The loop (the virtual drive, :mod:`drivers.virtual.firmware`, implements exactly this)::

    L(z) = PI(z) * C(z) * z^-d * ZOH{lag(s) * plant(s)}

* PI in incremental form ``dM[k] = Kp (e[k] - e[k-1]) + Ki T e[k]``, accumulated:
  ``M(z) (1 - z^-1) = (Kp (1 - z^-1) + Ki T) E(z)``, so
  ``PI(z) = Kp + Ki T / (1 - z^-1) = Kp + Ki T z / (z - 1)``.
* ``C(z)`` the series compensator on the PI output, ``z^-d`` the computation
  delay (whole control periods; 0: the torque command takes effect at the
  sampling instant).
* ``lag(s) = a^2 / (s + a)^2`` the current loop (double real pole ``a``),
  discretised together with the plant under a zero-order hold; ``plant(s)``
  is the motor speed ``Wm(s)`` or the load speed ``Wl(s)`` per torque.

``control_period_s = 0`` selects the continuous-time loop ``Kp + Ki/s`` times
``lag(s) * plant(s)`` (the paper's root locus), for no compensator only.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from identification.twomass import TwoMassParams
from tuner.errors import DesignError

Feedback = Literal["motor", "load"]
FirRealisation = Literal["interpolated", "round", "truncate"]
# The spellings of drivers/profile.py ([fir] realisation) for the same three.
_REALISATION_ALIASES = {"whole-rounded": "round", "whole-truncated": "truncate"}

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
StateSpace = tuple[FloatArray, FloatArray, FloatArray, FloatArray]
"""``(A, B, C, D)`` of a SISO system, shapes (n, n), (n, 1), (1, n), (1, 1)."""


@dataclass(frozen=True)
class LoopStructure:
    """The drive's speed-loop structure, from its profile.

    Attributes
    ----------
    control_period_s : float
        Speed-loop sample period T, s (0: continuous-time analysis).
    current_loop_pole_rad_s : float
        Double real pole of the current loop lag, rad/s.
    computation_delay_samples : int
        Whole control periods between sampling and the torque taking effect.
    feedback : {"motor", "load"}
        Which speed the speed sensor measures.
    fir_realisation : {"interpolated", "round", "truncate"}
        How the drive turns an FIR delay in seconds into samples: linear
        interpolation between samples, or a whole number of samples. The
        profile spellings ``"whole-rounded"``/``"whole-truncated"`` are accepted.
    """

    control_period_s: float = 125e-6
    current_loop_pole_rad_s: float = 2000.0
    computation_delay_samples: int = 0
    feedback: Feedback = "motor"
    fir_realisation: FirRealisation = "interpolated"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.control_period_s) and self.control_period_s >= 0.0):
            raise DesignError(f"control period must be >= 0 s, got {self.control_period_s!r}")
        if not (math.isfinite(self.current_loop_pole_rad_s) and self.current_loop_pole_rad_s > 0):
            raise DesignError(
                f"current-loop pole must be positive rad/s, got {self.current_loop_pole_rad_s!r}"
            )
        if self.computation_delay_samples < 0:
            raise DesignError(
                f"computation delay must be >= 0 samples, got {self.computation_delay_samples!r}"
            )
        if self.feedback not in ("motor", "load"):
            raise DesignError(f"feedback must be 'motor' or 'load', got {self.feedback!r}")
        alias = _REALISATION_ALIASES.get(self.fir_realisation)
        if alias is not None:
            object.__setattr__(self, "fir_realisation", alias)
        if self.fir_realisation not in ("interpolated", "round", "truncate"):
            raise DesignError(
                "fir_realisation must be 'interpolated', 'round' or 'truncate', "
                f"got {self.fir_realisation!r}"
            )

    @classmethod
    def from_drive(cls, drive_loop: Any, feedback: Feedback = "motor") -> LoopStructure:
        """Build from any object with the drive's loop attributes (``drivers.profile.DriveLoop``).

        Reads ``control_period_s``, ``current_loop_pole_rad_s``,
        ``computation_delay_samples`` and ``fir_realisation``.
        """
        try:
            return cls(
                control_period_s=float(drive_loop.control_period_s),
                current_loop_pole_rad_s=float(drive_loop.current_loop_pole_rad_s),
                computation_delay_samples=int(drive_loop.computation_delay_samples),
                feedback=feedback,
                fir_realisation=drive_loop.fir_realisation,
            )
        except AttributeError as exc:
            raise DesignError(f"drive loop description lacks {exc.name!r}") from None

    @property
    def is_continuous(self) -> bool:
        """True for the continuous-time analysis (``control_period_s == 0``)."""
        return self.control_period_s == 0.0

    @property
    def nyquist_hz(self) -> float:
        """Half the sample rate, Hz (infinite for continuous time)."""
        return math.inf if self.is_continuous else 0.5 / self.control_period_s


@dataclass(frozen=True)
class SpeedGains:
    """Speed PI gains of the drive (incremental form, see module docstring).

    Attributes
    ----------
    kp : float
        Proportional gain, N m s/rad.
    ki : float
        Integral gain, N m/rad (``dM = Kp de + Ki T e``); 0 for a P controller.
    """

    kp: float
    ki: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.kp) and self.kp > 0.0):
            raise DesignError(f"speed-loop Kp must be positive, got {self.kp!r} N m s/rad")
        if not (math.isfinite(self.ki) and self.ki >= 0.0):
            raise DesignError(f"speed-loop Ki must be >= 0, got {self.ki!r} N m/rad")

    def scaled(self, factor: float) -> SpeedGains:
        """Both gains times ``factor`` (the gain multiplier of the margin analysis)."""
        return SpeedGains(kp=self.kp * factor, ki=self.ki * factor)

    def relative_gain(self, model: TwoMassParams) -> float:
        """The paper's relative gain G = Kp / ((Jm + Jl) omega_p), dimensionless."""
        return self.kp / (model.j_total * model.omega_p_rad_s)

    @classmethod
    def from_relative_gain(
        cls, model: TwoMassParams, relative_gain: float, ki: float = 0.0
    ) -> SpeedGains:
        """P (or PI) gains with Kp = G (Jm + Jl) omega_p."""
        return cls(kp=relative_gain * model.j_total * model.omega_p_rad_s, ki=ki)


class Compensator(Protocol):
    """What the loop needs of a series compensator on the PI output."""

    @property
    def kind(self) -> str:
        """Short name: ``"none"``, ``"fir"`` or ``"notch"``."""
        ...

    def frequency_response(self, freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
        """Complex response at ``freq_hz`` (shape (n,)) at the sample period ``sample_period_s``."""
        ...

    def state_space(self, sample_period_s: float) -> StateSpace:
        """Discrete-time realisation ``(A, B, C, D)`` at the sample period ``sample_period_s``."""
        ...


def plant_state_space(model: TwoMassParams, loop: LoopStructure) -> StateSpace:
    """Continuous-time state space of lag(s) * plant(s), torque command in, speed out.

    States: current-loop lag ``i1, i2`` (N m), motor speed, load speed (rad/s),
    shaft twist (rad).
    """
    a = loop.current_loop_pole_rad_s
    jm, jl, ks, kv = model.jm, model.jl, model.ks, model.kv
    A = np.array(
        [
            [-a, 0.0, 0.0, 0.0, 0.0],
            [a, -a, 0.0, 0.0, 0.0],
            [0.0, 1.0 / jm, -kv / jm, kv / jm, -ks / jm],
            [0.0, 0.0, kv / jl, -kv / jl, ks / jl],
            [0.0, 0.0, 1.0, -1.0, 0.0],
        ]
    )
    B = np.array([[a], [0.0], [0.0], [0.0], [0.0]])
    C = np.zeros((1, 5))
    C[0, 2 if loop.feedback == "motor" else 3] = 1.0
    return A, B, C, np.zeros((1, 1))


@functools.lru_cache(maxsize=256)
def discrete_plant(model: TwoMassParams, loop: LoopStructure) -> StateSpace:
    """ZOH{lag(s) * plant(s)} at the control period (exact, by the matrix exponential).

    Cached: gain scans and compensator comparisons reuse one model many times.
    The arrays are read-only.
    """
    if loop.is_continuous:
        raise DesignError("discrete_plant needs a control period > 0")
    A, B, C, D = plant_state_space(model, loop)
    n = A.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = A
    aug[:n, n:] = B
    phi = scipy.linalg.expm(aug * loop.control_period_s)
    out = (phi[:n, :n].copy(), phi[:n, n:].copy(), C, D)
    for array in out:
        array.setflags(write=False)
    return out


@functools.lru_cache(maxsize=256)
def _plant_schur(
    model: TwoMassParams, loop: LoopStructure
) -> tuple[ComplexArray, ComplexArray, ComplexArray]:
    """``(T, c, b)``: the discrete plant's ``C (zI - A)^-1 B = c (zI - T)^-1 b``, T triangular.

    The complex Schur form ``A = Z T Z^H`` (unitary Z, so as well conditioned as
    A itself; the current loop's double pole makes A defective, which rules out
    an eigen-decomposition) turns each frequency's 5x5 solve into a
    back-substitution vectorised over all frequencies at once.
    """
    A, B, C, _ = discrete_plant(model, loop)
    # Balanced first (a diagonal scaling, exact in binary): the states' units differ by
    # orders of magnitude, and an unbalanced Schur form loses digits on the small entries.
    A_bal, scale = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    d = scale[0]
    T, Z = scipy.linalg.schur(A_bal, output="complex")
    out = (
        np.asarray(T, dtype=np.complex128),
        np.asarray((C * d) @ Z, dtype=np.complex128)[0],
        np.asarray(Z.conj().T @ (B / d[:, None]), dtype=np.complex128)[:, 0],
    )
    for array in out:
        array.setflags(write=False)
    return out


def series(first: StateSpace, second: StateSpace) -> StateSpace:
    """State space of ``second`` after ``first`` (``y = second(first(u))``)."""
    A1, B1, C1, D1 = first
    A2, B2, C2, D2 = second
    n1, n2 = A1.shape[0], A2.shape[0]
    A = np.zeros((n1 + n2, n1 + n2))
    A[:n1, :n1] = A1
    A[n1:, :n1] = B2 @ C1
    A[n1:, n1:] = A2
    B = np.vstack([B1, B2 @ D1])
    C = np.hstack([D2 @ C1, C2])
    return A, B, C, D2 @ D1


def gain_state_space(gain: float) -> StateSpace:
    """A static gain with no states."""
    return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[gain]])


def delay_state_space(samples: int) -> StateSpace:
    """``z^-samples`` as a shift register."""
    return fir_state_space(np.concatenate([np.zeros(samples), [1.0]]))


def fir_state_space(taps: ArrayLike) -> StateSpace:
    """``sum_i taps[i] z^-i`` as a shift register, taps of shape (n+1,)."""
    h = np.asarray(taps, dtype=float)
    n = h.size - 1
    A = np.eye(n, k=-1)
    B = np.zeros((n, 1))
    if n:
        B[0, 0] = 1.0
    return A, B, h[1:].reshape(1, n), np.array([[h[0]]])


def pi_state_space(gains: SpeedGains, sample_period_s: float) -> StateSpace:
    """PI(z) = Kp + Ki T z / (z - 1), the incremental PI accumulated.

    With ``ki == 0`` there is no state: an unobservable integrator would put a
    spurious closed-loop eigenvalue at z = 1.
    """
    if gains.ki == 0.0:
        return gain_state_space(gains.kp)
    kit = gains.ki * sample_period_s
    return (
        np.array([[1.0]]),
        np.array([[1.0]]),
        np.array([[kit]]),
        np.array([[gains.kp + kit]]),
    )


def _as_freq(freq_hz: ArrayLike) -> FloatArray:
    f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
    if f.ndim != 1:
        raise DesignError("frequencies must be a one-dimensional array in Hz")
    return f


class OpenLoop:
    """The open speed loop of a model, loop structure, gains and compensator.

    Parameters
    ----------
    model : TwoMassParams
        The (identified) two-mass model.
    loop : LoopStructure
        The drive's loop structure.
    gains : SpeedGains
        Speed PI gains.
    compensator : Compensator or None
        Series compensator on the PI output; ``None`` for none.

    Notes
    -----
    Calling the object returns L at frequencies in Hz (complex, shape (n,)).
    The frequency response is evaluated factor by factor from the
    compensator's own response and the ZOH plant; :meth:`closed_loop_matrices`
    builds the full state space, so the two paths check each other.
    """

    def __init__(
        self,
        model: TwoMassParams,
        loop: LoopStructure,
        gains: SpeedGains,
        compensator: Compensator | None = None,
    ) -> None:
        self.model = model
        self.loop = loop
        self.gains = gains
        self.compensator = compensator
        if loop.is_continuous and compensator is not None and compensator.kind != "none":
            raise DesignError("the continuous-time loop is defined for no compensator only")
        self._plant_c = plant_state_space(model, loop)
        self._plant_d = None if loop.is_continuous else discrete_plant(model, loop)

    def plant_response(self, freq_hz: ArrayLike) -> ComplexArray:
        """ZOH{lag * plant} (or lag * plant in continuous time) at ``freq_hz``, (rad/s)/(N m)."""
        f = _as_freq(freq_hz)
        if self._plant_d is None:
            s = 2j * np.pi * f
            a = self.loop.current_loop_pole_rad_s
            lag = a**2 / (s + a) ** 2
            tf = (
                self.model.motor_speed_tf
                if self.loop.feedback == "motor"
                else self.model.load_speed_tf
            )
            return np.asarray(lag * tf(s), dtype=np.complex128)
        T, c, b = _plant_schur(self.model, self.loop)
        z = np.exp(2j * np.pi * f * self.loop.control_period_s)
        # Back-substitution of (zI - T) y = b, all frequencies at once.
        n = T.shape[0]
        y: list[ComplexArray] = [np.empty(0, dtype=np.complex128)] * n
        out = np.zeros(f.shape, dtype=np.complex128)
        for i in range(n - 1, -1, -1):
            acc = np.full(f.shape, b[i], dtype=np.complex128)
            for j in range(i + 1, n):
                acc += T[i, j] * y[j]
            y[i] = acc / (z - T[i, i])
            out += c[i] * y[i]
        return out

    def controller_response(self, freq_hz: ArrayLike) -> ComplexArray:
        """PI * compensator * delay at ``freq_hz`` (N m)/(rad/s)."""
        f = _as_freq(freq_hz)
        kp, ki = self.gains.kp, self.gains.ki
        if self.loop.is_continuous:
            s = 2j * np.pi * f
            with np.errstate(divide="ignore"):
                return np.asarray(kp + ki / s, dtype=np.complex128)
        T = self.loop.control_period_s
        z = np.exp(2j * np.pi * f * T)
        with np.errstate(divide="ignore", invalid="ignore"):
            pi = kp + ki * T * z / (z - 1.0) if ki else np.full(f.shape, kp, dtype=complex)
        resp = pi * z ** (-self.loop.computation_delay_samples)
        if self.compensator is not None:
            resp = resp * self.compensator.frequency_response(f, T)
        return np.asarray(resp, dtype=np.complex128)

    def __call__(self, freq_hz: ArrayLike) -> ComplexArray:
        """Open-loop response L at ``freq_hz`` (Hz, shape (n,)), dimensionless."""
        return self.controller_response(freq_hz) * self.plant_response(freq_hz)

    def controller_state_space(self) -> StateSpace:
        """PI, then compensator, then computation delay, as one discrete state space."""
        T = self.loop.control_period_s
        ss = pi_state_space(self.gains, T)
        if self.compensator is not None:
            ss = series(ss, self.compensator.state_space(T))
        if self.loop.computation_delay_samples:
            ss = series(ss, delay_state_space(self.loop.computation_delay_samples))
        return ss

    def closed_loop_matrices(self) -> tuple[FloatArray, FloatArray]:
        """``(A0, A1)`` with the closed-loop state matrix ``A0 + k A1`` for gain multiplier k.

        The multiplier scales Kp and Ki together (the controller's output).
        Discrete time: stable when every eigenvalue is inside the unit circle;
        continuous time: in the left half plane.
        """
        if self.loop.is_continuous:
            Ap, Bp, Cp, _ = self._plant_c
            n = Ap.shape[0]
            # Kp + Ki/s: integrator state xi' = e = -y.
            if self.gains.ki == 0.0:
                return Ap, -self.gains.kp * Bp @ Cp
            A0 = np.zeros((n + 1, n + 1))
            A1 = np.zeros((n + 1, n + 1))
            A0[:n, :n] = Ap
            A0[n, :n] = -Cp[0]
            A1[:n, :n] = -self.gains.kp * Bp @ Cp
            A1[:n, n] = self.gains.ki * Bp[:, 0]
            return A0, A1
        assert self._plant_d is not None
        Ap, Bp, Cp, _ = self._plant_d
        Ac, Bc, Cc, Dc = self.controller_state_space()
        n, m = Ap.shape[0], Ac.shape[0]
        A0 = np.zeros((n + m, n + m))
        A1 = np.zeros((n + m, n + m))
        A0[:n, :n] = Ap
        A0[n:, :n] = -Bc @ Cp
        A0[n:, n:] = Ac
        A1[:n, :n] = -Bp @ Dc @ Cp
        A1[:n, n:] = Bp @ Cc
        return A0, A1

    def with_model(self, model: TwoMassParams) -> OpenLoop:
        """The same loop on another plant (for detuning)."""
        return OpenLoop(model, self.loop, self.gains, self.compensator)

    def with_gains(self, gains: SpeedGains) -> OpenLoop:
        """The same loop with other gains."""
        return OpenLoop(self.model, self.loop, gains, self.compensator)


def open_loop(
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains,
    compensator: Compensator | None = None,
) -> OpenLoop:
    """The open loop L of the module docstring; call the result on frequencies in Hz."""
    return OpenLoop(model, loop, gains, compensator)


def detuned(model: TwoMassParams, shift: float) -> TwoMassParams:
    """The model with the stiffness scaled so that omega_p moves by ``(1 + shift)``.

    Inertias and viscous damping stay; the damping ratio scales by 1/(1 + shift).
    """
    if not shift > -1.0:
        raise DesignError(f"a resonance shift must be above -100 %, got {shift:+.0%}")
    return replace(model, ks=model.ks * (1.0 + shift) ** 2)
