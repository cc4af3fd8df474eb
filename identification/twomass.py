"""The two-mass model: motor inertia, load inertia, a compliant shaft.

Formulas from Vukosavic & Stojic 1998 (see shared seed notes). This module
holds the model type every other part agrees on; fitting it to a measured
frequency response lives here too.

API
---
``TwoMassParams(jm, jl, ks, kv)``: the shared model type (unchanged).
``SpeedLoop(kp_nm_s_rad, ki_nm_rad, control_period_s=125e-6)``: the drive's PI.
``ModalGuess(j_total, resonance_hz, zeta_p, resonance_ratio=sqrt 2)``: a start.
``fit_two_mass_records(torque_nm, speed_rad_s, sample_period_s, *, initial,
feedback="motor", injected_nm=None, speed_loop=None, band_hz=None,
lag_pole_rad_s=None, resonance_ratio=sqrt 2) -> TwoMassFit``
    Fit on the whole-record DFT with the transient term (leakage-free for
    modes that ring longer than the record). With ``injected_nm`` and
    ``speed_loop`` the closed loop is modelled at the control period and the
    fit goes through the injected offset (no feedback bias).
``fit_two_mass(frf, *, initial, feedback="motor", ...) -> TwoMassFit``
    Weighted fit to a nonparametric :class:`~identification.frf.Frf`.
``TwoMassFit``: ``params``, ``delay_s``, ``resonance_hz`` / ``resonance_ci_hz``,
``antiresonance_hz`` / ``_ci_hz``, ``zeta_p`` / ``zeta_p_ci``, ``t_osc_s`` /
``t_osc_ci_s``, ``resonance_ratio`` / ``_ci``, ``j_total`` / ``_ci``,
``warnings``, ``response(freq_hz)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from identification._models import (
    SpeedLoop,
    direct_response,
    lifted_response,
    lifted_speed_responses,
    plant_tf,
)
from identification._signals import as_signal, check_period, same_length
from identification.errors import FitFailedError, InsufficientDataError, InvalidSignalError
from identification.frf import Frf

__all__ = [
    "ModalGuess",
    "SpeedLoop",
    "TwoMassFit",
    "TwoMassParams",
    "fit_two_mass",
    "fit_two_mass_records",
]


@dataclass(frozen=True)
class TwoMassParams:
    """Physical parameters of a two-mass system, SI units.

    Attributes
    ----------
    jm : float
        Motor-side inertia, kg m^2.
    jl : float
        Load-side inertia, kg m^2.
    ks : float
        Shaft stiffness, N m/rad.
    kv : float
        Shaft viscous damping, N m s/rad.
    """

    jm: float
    jl: float
    ks: float
    kv: float

    def __post_init__(self) -> None:
        for name in ("jm", "jl", "ks"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.kv) and self.kv >= 0.0):
            raise ValueError(f"kv must be non-negative and finite, got {self.kv!r}")

    @property
    def j_total(self) -> float:
        """Total inertia Jm + Jl, kg m^2."""
        return self.jm + self.jl

    @property
    def omega_p_rad_s(self) -> float:
        """Resonance (pole) frequency sqrt(Ks (Jm+Jl)/(Jm Jl)), rad/s."""
        return math.sqrt(self.ks * self.j_total / (self.jm * self.jl))

    @property
    def zeta_p(self) -> float:
        """Damping ratio of the resonant poles."""
        return self.kv / 2.0 * math.sqrt(self.j_total / (self.ks * self.jm * self.jl))

    @property
    def omega_z_rad_s(self) -> float:
        """Antiresonance (zero of the motor-side response) frequency sqrt(Ks/Jl), rad/s."""
        return math.sqrt(self.ks / self.jl)

    @property
    def zeta_z(self) -> float:
        """Damping ratio of the antiresonant zeros."""
        return self.kv / 2.0 * math.sqrt(1.0 / (self.ks * self.jl))

    @property
    def resonance_hz(self) -> float:
        """Resonance frequency, Hz."""
        return self.omega_p_rad_s / (2.0 * math.pi)

    @property
    def antiresonance_hz(self) -> float:
        """Antiresonance frequency, Hz."""
        return self.omega_z_rad_s / (2.0 * math.pi)

    @property
    def t_osc_s(self) -> float:
        """Period of the torsional oscillation 2 pi / omega_p, s."""
        return 2.0 * math.pi / self.omega_p_rad_s

    @property
    def resonance_ratio(self) -> float:
        """Rr = omega_p / omega_z = sqrt(1 + Jl/Jm)."""
        return math.sqrt(1.0 + self.jl / self.jm)

    def motor_speed_tf(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Motor speed per electromagnetic torque Wm(s), (rad/s)/(N m).

        Parameters
        ----------
        s : array_like of complex, shape (n,)
            Laplace variable, rad/s (``1j * omega`` for a frequency response).
        """
        s = np.asarray(s, dtype=complex)
        num = self.jl * s**2 + self.kv * s + self.ks
        den = s * (self.jm * self.jl * s**2 + self.kv * self.j_total * s + self.ks * self.j_total)
        return np.asarray(num / den, dtype=np.complex128)

    def load_speed_tf(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Load speed per electromagnetic torque Wl(s), (rad/s)/(N m).

        Parameters
        ----------
        s : array_like of complex, shape (n,)
            Laplace variable, rad/s.
        """
        s = np.asarray(s, dtype=complex)
        num = self.kv * s + self.ks
        den = s * (self.jm * self.jl * s**2 + self.kv * self.j_total * s + self.ks * self.j_total)
        return np.asarray(num / den, dtype=np.complex128)

    @classmethod
    def from_modal(
        cls, j_total: float, resonance_hz: float, resonance_ratio: float, zeta_p: float
    ) -> TwoMassParams:
        """Build the parameters from total inertia, resonance, Rr and pole damping."""
        if resonance_ratio <= 1.0:
            raise ValueError(f"resonance_ratio must exceed 1, got {resonance_ratio!r}")
        jl_over_jm = resonance_ratio**2 - 1.0
        jm = j_total / (1.0 + jl_over_jm)
        jl = j_total - jm
        omega_p = 2.0 * math.pi * resonance_hz
        ks = omega_p**2 * jm * jl / j_total
        kv = 2.0 * zeta_p * math.sqrt(ks * jm * jl / j_total)
        return cls(jm=jm, jl=jl, ks=ks, kv=kv)


# --- fitting ---------------------------------------------------------------

_Z95 = 1.959963984540054
#: Largest fitted delay, capture periods (the drive's lags are a few samples).
_MAX_DELAY_SAMPLES = 6.0
#: Record fits split longer data into blocks of this many samples (memory, speed).
_BLOCK_SAMPLES = 16384
#: At most this many blocks enter a record fit (evenly spread over a longer record).
_MAX_BLOCKS = 24
#: Bins x blocks above which the record fit merges bins (see ``_Groups``).
_REDUCE_ABOVE = 20_000
#: A merged group spans at most this fraction of its distance to the mode, Hz/Hz.
_GROUP_RHO = 0.1
#: Relative resolution of the merged scan inside the search range (its grid is 1 %).
_SCAN_RESOLUTION = 0.004
#: Fewest bins a merged group holds (two fitted moments and a 2x2 Gram per group).
_MIN_GROUP = 4
#: Parameter vectors scored in one stacked evaluation by the start search.
_COST_BATCH = 16

#: Standard deviation floors of the log parameters (model error, not noise).
_MODEL_FLOOR = {
    "ln_resonance_hz": 5e-5,
    "ln_zeta_p": 0.01,
    "ln_j_total": 0.005,
    "ln_jl_over_jm": 0.005,
}

Residual = Callable[[NDArray[np.float64]], NDArray[np.float64]]


@dataclass(frozen=True)
class ModalGuess:
    """Starting point of a model fit.

    Attributes
    ----------
    j_total : float
        Total inertia, kg m^2.
    resonance_hz : float
        Resonance, Hz.
    zeta_p : float
        Pole damping ratio.
    resonance_ratio : float
        Rr = omega_p / omega_z (> 1).
    search_hz : tuple of float, optional
        Search the resonance over this range first (a coarse guess, e.g. a
        peak of a closed-loop FRF that the loop has shifted), Hz.
    antiresonance_hz : float, optional
        Measured antiresonance; ties Rr to resonance / antiresonance during the
        search (motor-side sensor).
    """

    j_total: float
    resonance_hz: float
    zeta_p: float
    resonance_ratio: float = math.sqrt(2.0)
    search_hz: tuple[float, float] | None = None
    antiresonance_hz: float | None = None


@dataclass(frozen=True, eq=False)
class TwoMassFit:
    """A two-mass model fitted to measured data, with 95% intervals.

    Attributes
    ----------
    params : TwoMassParams
        Fitted physical parameters (with a load-side sensor Jm/Jl follow from
        the assumed ``resonance_ratio``; see ``warnings``).
    feedback : str
        ``"motor"`` or ``"load"``: which speed the model describes.
    delay_s : float
        Effective delay on top of the model and the sample-and-hold, s.
    delay_ci_s : tuple of float
        95% interval of ``delay_s``, s.
    lag_pole_rad_s : float or None
        Known current-loop double pole included in the model, rad/s.
    sample_period_s : float
        Capture period the model was discretised at, s.
    speed_loop : SpeedLoop or None
        The controller modelled in a closed-loop fit.
    resonance_hz, antiresonance_hz : float
        omega_p / 2 pi and omega_z / 2 pi, Hz (antiresonance NaN for a load-side
        sensor).
    resonance_ci_hz, antiresonance_ci_hz : tuple of float
        95% intervals, Hz.
    zeta_p : float
        Pole damping ratio.
    zeta_p_ci : tuple of float
        95% interval of ``zeta_p``.
    t_osc_s : float
        Oscillation period 2 pi / omega_p, s.
    t_osc_ci_s : tuple of float
        95% interval of ``t_osc_s``, s.
    resonance_ratio : float
        Rr = omega_p / omega_z.
    resonance_ratio_ci : tuple of float
        95% interval of Rr (NaN for a load-side sensor: not identifiable).
    j_total : float
        Jm + Jl, kg m^2.
    j_total_ci : tuple of float
        95% interval, kg m^2.
    rms_residual : float
        RMS of the fit residual relative to the RMS of the fitted data.
    parameter_names : tuple of str
        Names of the fitted (log-scaled) parameters, in ``covariance`` order.
    covariance : ndarray, shape (p, p)
        Covariance of the fitted parameters (from the Jacobian).
    warnings : tuple of str
        Where the data do not support a figure well.
    """

    params: TwoMassParams
    feedback: str
    delay_s: float
    delay_ci_s: tuple[float, float]
    lag_pole_rad_s: float | None
    sample_period_s: float
    speed_loop: SpeedLoop | None
    resonance_hz: float
    resonance_ci_hz: tuple[float, float]
    antiresonance_hz: float
    antiresonance_ci_hz: tuple[float, float]
    zeta_p: float
    zeta_p_ci: tuple[float, float]
    t_osc_s: float
    t_osc_ci_s: tuple[float, float]
    resonance_ratio: float
    resonance_ratio_ci: tuple[float, float]
    j_total: float
    j_total_ci: tuple[float, float]
    rms_residual: float
    parameter_names: tuple[str, ...]
    covariance: NDArray[np.float64]
    warnings: tuple[str, ...] = field(default=())

    @property
    def omega_p_rad_s(self) -> float:
        """Resonance, rad/s."""
        return 2.0 * math.pi * self.resonance_hz

    @property
    def omega_z_rad_s(self) -> float:
        """Antiresonance, rad/s."""
        return 2.0 * math.pi * self.antiresonance_hz

    def response(self, freq_hz: ArrayLike) -> NDArray[np.complex128]:
        """Plant response as the capture sees it (open loop), (rad/s)/(N m).

        The zero-order-hold plant at ``sample_period_s`` with the lag and the
        effective delay.

        Parameters
        ----------
        freq_hz : array_like, shape (n,)
            Frequencies, Hz.
        """
        p = self.params
        num, den = plant_tf(p.jm, p.jl, p.ks, p.kv, self.feedback, self.lag_pole_rad_s)
        freq = np.asarray(freq_hz, dtype=np.float64)
        return direct_response(num, den, freq, self.sample_period_s, self.delay_s)[0]


class _Model:
    """Parameter vector <-> two-mass model response, for one sensor position."""

    def __init__(
        self,
        feedback: str,
        sample_period_s: float,
        lag: float | None,
        ratio: float,
        loop: SpeedLoop | None = None,
    ) -> None:
        if feedback not in ("motor", "load"):
            raise InvalidSignalError(f"feedback must be 'motor' or 'load', got {feedback!r}")
        if not ratio > 1.0:
            raise InvalidSignalError(f"resonance_ratio must exceed 1, got {ratio!r}")
        self.feedback = feedback
        self.dt = sample_period_s
        self.lag = lag
        self.ratio = ratio
        self.loop = loop
        motor = ("ln_j_total", "ln_resonance_hz", "ln_jl_over_jm", "ln_zeta_p", "delay_samples")
        self.names: tuple[str, ...] = motor if feedback == "motor" else motor[:2] + motor[3:]

    def start(self, guess: ModalGuess, delay_samples: float) -> NDArray[np.float64]:
        q = max(guess.resonance_ratio**2 - 1.0, 0.02)
        if self.feedback == "motor":
            values = [guess.j_total, guess.resonance_hz, q, guess.zeta_p]
        else:
            values = [guess.j_total, guess.resonance_hz, guess.zeta_p]
        return np.array([*np.log(values), delay_samples])

    def params(self, theta: NDArray[np.float64]) -> TwoMassParams:
        j, f = math.exp(theta[0]), math.exp(theta[1])
        if self.feedback == "motor":
            q, zeta = math.exp(theta[2]), math.exp(theta[3])
        else:
            q, zeta = self.ratio**2 - 1.0, math.exp(theta[2])
        return TwoMassParams.from_modal(j, f, math.sqrt(1.0 + q), zeta)

    def delay_s(self, theta: NDArray[np.float64]) -> float:
        delay = float(theta[-1]) * self.dt
        return delay if self.loop is None else abs(delay)

    def response(
        self, theta: NDArray[np.float64], freq_hz: NDArray[np.float64]
    ) -> tuple[NDArray[np.complex128], NDArray[np.float64]]:
        """Response at ``freq_hz`` (per torque, or per injected offset in closed loop)."""
        p = self.params(theta)
        delay = self.delay_s(theta)
        if self.loop is None:
            num, den = plant_tf(p.jm, p.jl, p.ks, p.kv, self.feedback, self.lag)
            return direct_response(num, den, freq_hz, self.dt, delay)
        # Inside the loop the delay is a first-order Pade section (a state, not a factor).
        # The Pade section needs a non-negative delay: the sign is immaterial there.
        num, den = plant_tf(p.jm, p.jl, p.ks, p.kv, self.feedback, self.lag, abs(delay))
        t_dy, den_cl = lifted_response(num, den, self.loop, freq_hz, self.dt)
        return t_dy, den_cl

    def bounds(self, initial: ModalGuess) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Keep the search near the guess and below Nyquist: a lost search fails loudly."""
        nyquist = 0.5 / self.dt
        lo, hi = initial.search_hz or (initial.resonance_hz, initial.resonance_hz)
        f_low, f_high = 0.5 * lo, min(2.0 * hi, nyquist)
        low = [math.log(initial.j_total / 20.0), math.log(f_low)]
        high = [math.log(initial.j_total * 20.0), math.log(f_high)]
        if self.feedback == "motor":
            low.append(math.log(1e-3))
            high.append(math.log(100.0))
        low += [math.log(1e-4), -1.0 if self.loop is None else -_MAX_DELAY_SAMPLES]
        high += [math.log(0.7), _MAX_DELAY_SAMPLES]
        return np.array(low), np.array(high)


def _ci_log(value_log: float, var: float) -> tuple[float, float]:
    half = _Z95 * math.sqrt(max(var, 0.0)) if math.isfinite(var) else math.inf
    if half > 300.0:  # no information at all
        return (0.0, math.inf)
    return (math.exp(value_log - half), math.exp(value_log + half))


def _summarise(
    model: _Model, theta: NDArray[np.float64], cov: NDArray[np.float64], rms_rel: float
) -> TwoMassFit:
    params = model.params(theta)
    idx = {name: i for i, name in enumerate(model.names)}
    warnings: list[str] = []
    # What the data cannot show: the model itself (quantisation acting inside the loop,
    # lags and clock only nominally known) is not better than these relative errors.
    cov = cov.copy()
    for name, floor in _MODEL_FLOOR.items():
        if name in idx:
            cov[idx[name], idx[name]] += floor**2

    def var(**grad: float) -> float:
        g = np.zeros(len(model.names))
        for name, value in grad.items():
            g[idx[name]] = value
        return float(g @ cov @ g)

    ln_f = float(theta[idx["ln_resonance_hz"]])
    f_ci = _ci_log(ln_f, var(ln_resonance_hz=1.0))
    zeta_var = var(ln_zeta_p=1.0)
    nan2 = (math.nan, math.nan)
    if model.feedback == "motor":
        q = params.jl / params.jm
        d_ln_rr = 0.5 * q / (1.0 + q)
        rr_ci = _ci_log(math.log(params.resonance_ratio), var(ln_jl_over_jm=d_ln_rr))
        fz_ci = _ci_log(
            math.log(params.antiresonance_hz), var(ln_resonance_hz=1.0, ln_jl_over_jm=-d_ln_rr)
        )
        fz = params.antiresonance_hz
    else:
        rr_ci, fz_ci, fz = nan2, nan2, math.nan
        warnings.append(
            f"Rr cannot be identified from a load-side sensor; Jm and Jl assume "
            f"Rr = {model.ratio:.3g}"
        )
    zeta_ci = _ci_log(math.log(params.zeta_p), zeta_var)
    if zeta_ci[1] > 1.5 * zeta_ci[0]:
        warnings.append(
            f"damping poorly determined: zeta_p = {params.zeta_p:.3g}, 95% interval "
            f"{zeta_ci[0]:.3g} to {zeta_ci[1]:.3g}; excite longer or more strongly"
        )
    delay = model.delay_s(theta)
    delay_half = _Z95 * math.sqrt(max(var(delay_samples=1.0), 0.0)) * model.dt
    return TwoMassFit(
        params=params,
        feedback=model.feedback,
        delay_s=delay,
        delay_ci_s=(delay - delay_half, delay + delay_half),
        lag_pole_rad_s=model.lag,
        sample_period_s=model.dt,
        speed_loop=model.loop,
        resonance_hz=params.resonance_hz,
        resonance_ci_hz=f_ci,
        antiresonance_hz=fz,
        antiresonance_ci_hz=fz_ci,
        zeta_p=params.zeta_p,
        zeta_p_ci=zeta_ci,
        t_osc_s=params.t_osc_s,
        t_osc_ci_s=(1.0 / f_ci[1], 1.0 / f_ci[0]),
        resonance_ratio=params.resonance_ratio,
        resonance_ratio_ci=rr_ci,
        j_total=params.j_total,
        j_total_ci=_ci_log(float(theta[0]), var(ln_j_total=1.0)),
        rms_residual=rms_rel,
        parameter_names=model.names,
        covariance=cov,
        warnings=tuple(warnings),
    )


def _covariance(result: optimize.OptimizeResult, dof: int) -> NDArray[np.float64]:
    """s^2 (J^T J)^-1 over the free parameters; one held at a bound gets zero variance."""
    jac = np.asarray(result.jac, dtype=np.float64)
    free = np.asarray(result.active_mask) == 0
    s2 = 2.0 * float(result.cost) / max(dof, 1)
    cov = np.zeros((jac.shape[1], jac.shape[1]))
    jf = jac[:, free]
    cov[np.ix_(free, free)] = np.linalg.pinv(jf.T @ jf) * s2
    return cov


def _fit_band(band_hz: tuple[float, float] | None, sample_period_s: float) -> tuple[float, float]:
    nyquist = 0.5 / sample_period_s
    if band_hz is None:
        return (0.0, 0.9 * nyquist)
    low, high = float(band_hz[0]), float(band_hz[1])
    if not 0.0 <= low < high:
        raise InvalidSignalError(f"band must satisfy 0 <= f1 < f2, got ({low}, {high}) Hz")
    return (low, min(high, nyquist))


def _cost(fun: Residual, theta: NDArray[np.float64]) -> float:
    try:
        r = fun(theta)
    except (ValueError, np.linalg.LinAlgError):
        return math.inf
    value = float(r @ r)
    return value if math.isfinite(value) else math.inf


#: Damping ratio of the coarse scan for a heavily damped mode (its valley shows from 0.25 to 0.3).
HEAVY_SCAN_ZETA = 0.25
#: Damping ratios and factors on the rigid-body J of the starts around that scan's best point.
HEAVY_START_ZETAS = (0.12, 0.18, 0.25, 0.35)
HEAVY_START_J_FACTORS = (1.0, 1.25)


def _starts(
    fun: Residual, model: _Model, initial: ModalGuess
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """Starting points from a coarse-to-fine grid over resonance and damping.

    A weakly damped mode makes the cost narrow in frequency: local search
    alone can lock onto a neighbouring bin. Returns the best points of the
    light-damping grid and, apart, the best of the heavily damped one (with a
    search range; else none): an extra start, never one instead of a light one.
    Motor side without a measured antiresonance, each resonance ratio Rr is scored
    at ``initial.j_total`` and at ``initial.j_total * Rr**2`` (that J read as Jm).
    """

    def ratios(f: float) -> list[float]:
        if model.feedback == "load":
            return [model.ratio]
        if initial.antiresonance_hz is not None:
            return [max(f / initial.antiresonance_hz, 1.02)]
        return [initial.resonance_ratio, 1.15, 1.6, 2.5]

    def j_reads(ratio: float) -> tuple[float, ...]:
        # Motor side, no notch: the J read below the first feature may be the motor's
        # alone (a mode inside that band, or its antiresonance below it; a heavy load's
        # then lies 2-3x below the mode). Also the total that makes it Jm, J Rr^2: from
        # J alone the scan never reached the mode (bench plants 79, 87, 102, 116).
        if model.feedback == "load" or initial.antiresonance_hz is not None:
            return (initial.j_total,)
        return (initial.j_total, initial.j_total * ratio**2)

    # Closed loop: the delay sits inside the loop, and half a capture period there can
    # make a loop near its stability limit unstable at every grid point (measured: the
    # scan then picks a wrong valley and the fit ends outside the physical range).
    delay0 = 0.0 if model.loop is not None else 0.5

    def score(
        freqs: NDArray[np.float64], zetas: tuple[float, ...], j_factors: tuple[float, ...] = (1.0,)
    ) -> list[tuple[float, NDArray[np.float64]]]:
        thetas = []
        for f in freqs:
            for zeta in zetas:
                for ratio in ratios(float(f)):
                    for j_factor in j_factors:
                        for j_read in j_reads(ratio):
                            guess = ModalGuess(j_factor * j_read, float(f), zeta, ratio)
                            thetas.append(model.start(guess, delay0))
        if isinstance(fun, _Grouped):
            costs = fun.costs(thetas).tolist()
        else:
            costs = [_cost(fun, theta) for theta in thetas]
        return sorted(zip(costs, thetas, strict=True), key=lambda item: item[0])

    if initial.search_hz is not None:
        low, high = initial.search_hz
        freqs = np.exp(np.arange(math.log(low), math.log(high), 0.01))
        coarse = score(freqs, (0.02,))
        centres = _distinct([theta for _, theta in coarse], 3, 0.015)
        fine: list[tuple[float, NDArray[np.float64]]] = []
        for theta in centres:
            grid = math.exp(theta[1]) * np.exp(np.arange(-0.012, 0.0121, 0.003))
            # 0.15: started at 0.05 at most, the fit lost heavily damped load-side modes.
            fine += score(grid, (0.004, 0.015, 0.05, 0.15))
        # A heavily damped mode (zeta 0.15-0.3) leaves no valley in the light-damping scan,
        # and the J read below it comes out 15-25 % low (the mode already lifts the response
        # there): from such a start the local search sinks into a wrong valley (bench plants
        # 20, 56, 113, 129). Its own coarse pass, then starts over damping and J around it.
        # An extra start: the light grid's best stay (motor-side low modes lost them).
        heavy = score(freqs, (HEAVY_SCAN_ZETA,))
        heavy_fine: list[tuple[float, NDArray[np.float64]]] = []
        for theta in _distinct([theta for _, theta in heavy], 1, 0.015):
            grid = math.exp(theta[1]) * np.exp(np.arange(-0.06, 0.061, 0.02))
            heavy_fine += score(grid, HEAVY_START_ZETAS, HEAVY_START_J_FACTORS)
        extra = [min(heavy_fine, key=lambda item: item[0])] if heavy_fine else []
        if extra:
            # Also from half a capture period of delay: at exactly 0 the closed loop's
            # |delay| gives the local search no slope (it stayed there, 1 % off).
            cost, theta = extra[0]
            extra.append((cost, np.append(theta[:-1], 0.5)))
        scored = sorted(fine, key=lambda item: item[0])
    else:
        span = max(0.01, 3.0 * initial.zeta_p)
        grid = initial.resonance_hz * (1.0 + np.linspace(-span, span, 13))
        scored = score(grid, (0.004, 0.015, 0.05))
        extra = []
    finite = [theta for cost, theta in scored if math.isfinite(cost)]
    # The best point, and the best one in a different valley.
    return _distinct(finite, 2, 0.02), [theta for cost, theta in extra if math.isfinite(cost)]


def _distinct(
    thetas: list[NDArray[np.float64]], count: int, min_log_gap: float
) -> list[NDArray[np.float64]]:
    chosen: list[NDArray[np.float64]] = []
    for theta in thetas:
        if all(abs(theta[1] - other[1]) > min_log_gap for other in chosen):
            chosen.append(theta)
        if len(chosen) == count:
            break
    return chosen


def _solve(
    fun: Residual,
    model: _Model,
    initial: ModalGuess,
    scan: Residual | None = None,
    max_starts: int = 2,
    jacobian: bool = True,
) -> optimize.OptimizeResult:
    """The best local fit from the scan's starts (``jacobian``: with the covariance
    Jacobian, for a caller that takes the result's intervals as they are)."""
    low, high = model.bounds(initial)

    def guarded(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        # Levenberg-Marquardt takes no bounds: a step out of the physical range
        # (or one that breaks the model) gets a huge residual and is refused.
        if np.any(theta < low - 1.0) or np.any(theta > high + 1.0):
            return np.full(size, 1e6)
        try:
            r = fun(theta)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return np.full(size, 1e6)
        return r if np.all(np.isfinite(r)) else np.full(size, 1e6)

    best: optimize.OptimizeResult | None = None
    light, heavy = _starts(scan or fun, model, initial)
    starts = light[:max_starts]
    if starts and max_starts > 1:
        # The damping valley is shallow where a speed loop masks the mode: also start
        # the best point well below and above its damping.
        i_zeta = model.names.index("ln_zeta_p")
        for factor in (0.25, 4.0):
            variant = starts[0].copy()
            variant[i_zeta] += math.log(factor)
            starts.append(variant)
        starts += heavy  # one local fit only on a long record (its scan saw a few blocks)
    for theta in starts:
        size = fun(theta).size
        result = optimize.least_squares(guarded, theta, method="lm", x_scale=1.0, max_nfev=300)
        if np.any(result.x < low) or np.any(result.x > high) or result.cost >= 1e11:
            continue
        if best is None or result.cost < best.cost:
            best = result
    if best is None:
        raise FitFailedError(
            "the two-mass model fit did not converge inside the physical range; check the "
            "data (excitation level, sensor side) and the band"
        )
    best.active_mask = np.zeros(low.size, dtype=int)
    if jacobian:
        best.jac = _central_jacobian(fun, best.x)
    return best


def _noise_weight(fun: NDArray[np.float64], n_bins: int, n_blocks: int) -> NDArray[np.float64]:
    """1 / (smoothed RMS residual) per bin, normalised to mean 1."""
    r = fun.reshape(2 * n_bins, n_blocks)
    power = 0.5 * np.mean(r[:n_bins] ** 2 + r[n_bins:] ** 2, axis=1)
    width = max(9, n_bins // 50) | 1
    kernel = np.ones(width) / width
    padded = np.pad(power, width // 2, mode="edge")
    smooth = np.convolve(padded, kernel, mode="valid")
    weight = 1.0 / np.sqrt(np.maximum(smooth, 1e-12 * float(np.max(smooth))))
    return np.asarray(weight / weight.mean(), dtype=np.float64)


def _refine(
    fun: Residual, model: _Model, initial: ModalGuess, theta: NDArray[np.float64]
) -> optimize.OptimizeResult:
    """A local fit from ``theta`` (no search), with the covariance Jacobian."""
    size = fun(theta).size

    def guarded(t: NDArray[np.float64]) -> NDArray[np.float64]:
        # A step that breaks the model (an overflowing loop) is refused, not raised.
        try:
            r = fun(t)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return np.full(size, 1e6)
        return r if np.all(np.isfinite(r)) else np.full(size, 1e6)

    result = optimize.least_squares(guarded, theta, method="lm", x_scale=1.0, max_nfev=200)
    low, high = model.bounds(initial)
    if np.any(result.x < low) or np.any(result.x > high):
        result = optimize.least_squares(guarded, theta, method="lm", max_nfev=1)
    result.active_mask = np.zeros(theta.size, dtype=int)
    result.jac = _central_jacobian(guarded, result.x)
    return result


def _central_jacobian(fun: Residual, theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Central differences: the covariance deserves a cleaner slope than the search used."""
    columns = []
    for i in range(theta.size):
        step = np.zeros(theta.size)
        step[i] = 1e-5
        columns.append((fun(theta + step) - fun(theta - step)) / 2e-5)
    return np.stack(columns, axis=1)


def fit_two_mass(
    frf: Frf,
    *,
    initial: ModalGuess,
    feedback: str = "motor",
    band_hz: tuple[float, float] | None = None,
    lag_pole_rad_s: float | None = None,
    resonance_ratio: float = math.sqrt(2.0),
    coherence_min: float = 0.5,
) -> TwoMassFit:
    """Weighted nonlinear least squares of the two-mass model on a measured FRF.

    Bins are weighted by their standard deviation (``frf.relative_std``); bins
    below ``coherence_min`` are left out. The model is the plant discretised
    with a zero-order hold at ``frf.sample_period_s``, times the optional known
    current-loop lag, times an effective delay. A Welch FRF smears a mode
    narrower than its bins (its damping comes out high): prefer
    :func:`fit_two_mass_records` on the raw records then.

    Parameters
    ----------
    frf : Frf
        Speed per torque, (rad/s)/(N m).
    initial : ModalGuess
        Starting point (e.g. from :func:`identification.resonance.find_resonances`).
    feedback : {"motor", "load"}
        Which speed was measured.
    band_hz : tuple of float, optional
        Fitted band, Hz (default: DC to 0.9 Nyquist).
    lag_pole_rad_s : float, optional
        Known double real pole of the current loop, rad/s.
    resonance_ratio : float
        Rr assumed with a load-side sensor (not identifiable there).
    coherence_min : float
        Bins below this coherence are not fitted.

    Returns
    -------
    TwoMassFit

    Raises
    ------
    InsufficientDataError
        Too few coherent bins in the band.
    """
    low, high = _fit_band(band_hz, frf.sample_period_s)
    keep = (frf.freq_hz >= low) & (frf.freq_hz <= high) & (frf.coherence >= coherence_min)
    keep &= np.isfinite(frf.response)
    model = _Model(feedback, frf.sample_period_s, lag_pole_rad_s, resonance_ratio)
    if keep.sum() < 2 * len(model.names):
        raise InsufficientDataError(
            f"only {int(keep.sum())} bins with coherence >= {coherence_min} in "
            f"{low:g}-{high:g} Hz; excite more strongly or longer"
        )
    freq, meas = frf.freq_hz[keep], frf.response[keep]
    sigma = np.maximum(frf.relative_std[keep], 1e-3) * np.abs(meas)

    def residual(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        err = (model.response(theta, freq)[0] - meas) / sigma
        return np.concatenate([err.real, err.imag])

    result = _solve(residual, model, initial)
    dof = 2 * freq.size - len(model.names)
    rms = math.sqrt(float(np.mean(np.abs(result.fun) ** 2)) * 2.0) / math.sqrt(
        2.0 * float(np.mean(np.abs(meas / sigma) ** 2))
    )
    return _summarise(model, result.x, _covariance(result, dof), rms)


def _blocks(signal: NDArray[np.float64], block: int) -> NDArray[np.float64]:
    n_blocks = max(1, signal.size // block)
    length = signal.size // n_blocks
    return signal[: n_blocks * length].reshape(n_blocks, length)


def fit_two_mass_records(
    torque_nm: ArrayLike,
    speed_rad_s: ArrayLike,
    sample_period_s: float,
    *,
    initial: ModalGuess,
    feedback: str = "motor",
    injected_nm: ArrayLike | None = None,
    speed_loop: SpeedLoop | None = None,
    band_hz: tuple[float, float] | None = None,
    lag_pole_rad_s: float | None = None,
    resonance_ratio: float = math.sqrt(2.0),
    block_samples: int = _BLOCK_SAMPLES,
    max_blocks: int = _MAX_BLOCKS,
    reduce: bool | None = None,
) -> TwoMassFit:
    """Fit the two-mass model to a torque/speed record, transient included.

    The DFT of a finite record obeys Y(k) = G(z_k) X(k) + I(z_k) / A(z_k)
    exactly for a discrete system G = B / A: the second term is the transient
    (initial minus final state) that no window removes from a mode ringing
    longer than the record. It is fitted with the model (by linear
    projection), so weakly damped modes are not smeared and any excitation
    works. Long records are cut into blocks of ``block_samples``, fitted jointly;
    beyond ``max_blocks`` blocks an evenly spread selection is fitted (an hour
    at 1 kHz holds some 220 blocks; two dozen already pin the figures down).

    Closed loop: with ``injected_nm`` and ``speed_loop`` the model is the whole
    speed loop (PI at its control period acting inside each capture period,
    which no sampled torque demand shows) from the injected offset to the
    speed; the injected offset is independent of the sensor noise, so the
    estimate is unbiased. Without them, closed-loop data are fitted directly
    from the torque demand; the loop's action between samples then adds
    apparent damping (a warning says so when ``injected_nm`` differs from the
    torque).

    Parameters
    ----------
    torque_nm : array_like, shape (n,)
        Total torque demand u, N m.
    speed_rad_s : array_like, shape (n,)
        Measured speed y, rad/s (setpoint and drift need no removal).
    sample_period_s : float
        Capture period, s.
    initial : ModalGuess
        Starting point.
    feedback : {"motor", "load"}
        Which speed was measured (and, in closed loop, fed back).
    injected_nm : array_like, shape (n,), optional
        Injected torque offset d, N m.
    speed_loop : SpeedLoop, optional
        The drive's speed controller during the experiment.
    band_hz : tuple of float, optional
        Fitted band, Hz (default: DC to 0.9 Nyquist).
    lag_pole_rad_s : float, optional
        Known double real pole of the current loop, rad/s (else the effective
        delay absorbs it, less well).
    resonance_ratio : float
        Rr assumed with a load-side sensor.
    block_samples : int
        Block length for long records, samples.
    max_blocks : int
        Most blocks fitted.
    reduce : bool, optional
        Fit on merged bins (single bins at the mode, wider groups away from it; the
        cost then grows with groups x blocks, not bins x blocks). Default: when the
        record holds more than a few tens of thousands of bins x blocks.

    Returns
    -------
    TwoMassFit
    """
    dt = check_period(sample_period_s)
    # Views, not copies: an hour-long record is only read here, a few blocks of it used.
    u = as_signal(torque_nm, "torque demand", copy=False)
    y = as_signal(speed_rad_s, "speed", copy=False)
    same_length(torque=u, speed=y)
    notes: list[str] = []
    x = u
    loop = None
    if injected_nm is not None:
        d = as_signal(injected_nm, "injected torque", copy=False)
        same_length(torque=u, injected=d)
        closed = not np.allclose(d, u, atol=1e-9 * float(np.max(np.abs(u))))
        if closed and speed_loop is not None:
            x, loop = d, speed_loop
        elif closed:
            notes.append(
                "closed-loop data fitted without the speed-loop gains: the loop's action "
                "between samples makes the damping look higher than it is"
            )
    low, high = _fit_band(band_hz, dt)
    xb, yb = _blocks(x, block_samples), _blocks(y, block_samples)  # views
    if xb.shape[0] > max_blocks:
        pick = np.linspace(0, xb.shape[0] - 1, max_blocks).round().astype(int)
        xb, yb = xb[pick], yb[pick]
        notes.append(
            f"fitted {max_blocks} of the record's blocks of {block_samples} samples "
            "(evenly spread); the intervals reflect those"
        )
    n = xb.shape[1]
    freq_all = np.asarray(np.fft.rfftfreq(n, dt), dtype=np.float64)
    keep = (freq_all > low) & (freq_all <= high)
    model = _Model(feedback, dt, lag_pole_rad_s, resonance_ratio, loop)
    if keep.sum() < 4 * len(model.names):
        raise InsufficientDataError(
            f"{n} samples give only {int(keep.sum())} bins in {low:g}-{high:g} Hz; record longer"
        )
    freq = freq_all[keep]
    # The record's means (not the blocks'): copies of the fitted blocks only.
    xf = np.fft.rfft(xb - x.mean(), axis=1)[:, keep].T  # (bins, blocks)
    yf = np.fft.rfft(yb - y.mean(), axis=1)[:, keep].T
    scale = float(np.sqrt(np.mean(np.abs(yf) ** 2)))
    xf, yf = xf / scale, yf / scale
    n_blocks = xf.shape[1]
    # Long records: search the start on a few blocks, one local fit on all of them.
    long = n_blocks > 4
    if reduce is None:
        reduce = freq.size * n_blocks > _REDUCE_ABOVE
    if reduce:
        result, n_eff, floor = _fit_reduced(model, initial, freq, xf, yf, dt, long)
    else:
        result, n_eff, floor = _fit_full(model, initial, freq, xf, yf, dt, long)
    n_transient = model.response(result.x, freq[:1])[1].size * n_blocks
    dof = n_eff - len(model.names) - n_transient
    result.cost = float(result.cost) + 0.5 * floor
    # The data RMS is 1 after scaling.
    rms = math.sqrt((float(np.sum(result.fun**2)) + floor) / (0.5 * n_eff))
    fit = _summarise(model, result.x, _covariance(result, dof), rms)
    if notes:
        fit = _with_warnings(fit, notes)
    return fit


class _Powers:
    """``z_inv[:, None] ** arange(k)``, computed once per ``k``: the transient basis of every
    evaluation of a fit (complex powers of every bin cost more than the rest of it)."""

    def __init__(self, z_inv: NDArray[np.complex128]) -> None:
        self.z_inv = z_inv
        self.cache: dict[int, NDArray[np.complex128]] = {}

    def __call__(self, k: int) -> NDArray[np.complex128]:
        found = self.cache.get(k)
        if found is None:
            found = self.cache[k] = self.z_inv[:, None] ** np.arange(k)
        return found


def _projected(
    model: _Model,
    freq: NDArray[np.float64],
    dt: float,
    xs: NDArray[np.complex128],
    ys: NDArray[np.complex128],
    weight: NDArray[np.float64] | None = None,
) -> Residual:
    """Residual on every bin and block, the transient projected out (weights per bin)."""
    z_inv = np.exp(-2j * np.pi * freq * dt)
    # Unweighted (the first pass): no product with ones, which would give the same bits.
    w = None if weight is None else np.concatenate([weight, weight])[:, None]
    powers = _Powers(z_inv)

    def residual(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        g, den = model.response(theta, freq)
        err = ys - g[:, None] * xs
        # Transient I(z^-1)/A(z^-1) with real coefficients: project it out.
        a = np.polyval(den[::-1], z_inv)
        basis = powers(den.size) / a[:, None]
        rows = np.concatenate([basis.real, basis.imag])
        e = np.concatenate([err.real, err.imag])
        if w is not None:
            rows, e = rows * w, e * w
        q, _ = np.linalg.qr(rows)
        return np.asarray((e - q @ (q.T @ e)).ravel(), dtype=np.float64)

    return residual


def _fit_full(
    model: _Model,
    initial: ModalGuess,
    freq: NDArray[np.float64],
    xf: NDArray[np.complex128],
    yf: NDArray[np.complex128],
    dt: float,
    long: bool,
) -> tuple[optimize.OptimizeResult, int, float]:
    """The fit on every bin of every block (the reference the reduced fit is tested against).

    Returns the result, the number of real data points and the constant part of the
    cost (zero here).
    """
    residual = _projected(model, freq, dt, xf, yf)
    # A search range's scan ranks hundreds of grid points (the local fits then run on
    # every bin): merged bins rank them as the bins do, at a fraction of the cost.
    scan = None
    if initial.search_hz is not None:
        scan = _scan_residual(model, initial, freq, xf, yf, dt)
    elif long:
        scan = _projected(model, freq, dt, xf[:, :4], yf[:, :4])
    # The intervals come from the weighted pass below (its own Jacobian).
    result = _solve(residual, model, initial, scan, max_starts=1 if long else 2, jacobian=False)
    # Second pass weighted by the local residual level: the loop and the lags colour
    # the noise, and equal weights would misstate the intervals.
    weight = _noise_weight(result.fun, freq.size, xf.shape[1])
    result = _refine(_projected(model, freq, dt, xf, yf, weight), model, initial, result.x)
    return result, 2 * xf.size, 0.0


class _Groups:
    """Adjacent DFT bins merged into groups, with the statistics the fit needs.

    Within a group both the model and the transient are taken as linear in frequency
    (g_k = g_c + s d_k with d_k = f_k - f_c; g_c, s from the model at the centre and
    the edges; likewise the transient basis). Then the sum over the group's bins and
    blocks of |y - g x - t|^2 splits exactly into (a) a quadratic form in (g_c, s) from
    2x2 Gram statistics summed over the blocks, of the part of the data orthogonal to
    {1, d} in the group, and (b) per block, the error's projections on 1 and d, from
    which the transient is projected out. The cost grows with groups x blocks, not bins
    x blocks. A group of one bin is that bin.
    """

    def __init__(
        self,
        starts: NDArray[np.intp],
        freq: NDArray[np.float64],
        xf: NDArray[np.complex128],
        yf: NDArray[np.complex128],
    ) -> None:
        self.starts = starts
        self.counts = np.diff(np.append(starts, freq.size))
        m = self.counts.astype(np.float64)
        self.n_bins = freq.size
        self.f_c = np.add.reduceat(freq, starts) / m
        ends = np.append(starts[1:], freq.size) - 1
        self.f_lo, self.f_hi = freq[starts], freq[ends]
        self.multi = self.counts >= _MIN_GROUP
        delta = freq - np.repeat(self.f_c, self.counts)
        d2 = np.add.reduceat(delta**2, starts)
        self.d2 = d2
        inv_d2 = np.where(d2 > 0.0, 1.0 / np.where(d2 > 0.0, d2, 1.0), 0.0)
        dx = delta[:, None] * xf

        def sums(a: NDArray[np.complex128]) -> NDArray[np.complex128]:
            return np.asarray(np.add.reduceat(a, starts, axis=0), dtype=np.complex128)

        def moments(
            a: NDArray[np.complex128],
        ) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.complex128]]:
            """Sums of a and d a per group and block, and a less its fit on {1, d}."""
            s0, s1 = sums(a), sums(delta[:, None] * a)
            fit = np.repeat(s0 / m[:, None], self.counts, axis=0)
            fit += delta[:, None] * np.repeat(s1 * inv_d2[:, None], self.counts, axis=0)
            return s0, s1, a - fit

        self.x0, self.x1, u1 = moments(xf)
        _, self.dx1, u2 = moments(dx)  # the sum of d x is x1
        self.y0, self.y1, yc = moments(yf)

        def gram(a: NDArray[np.complex128], b: NDArray[np.complex128]) -> NDArray[np.complex128]:
            return np.asarray(sums(np.conj(a) * b).sum(axis=1), dtype=np.complex128)

        a11, a12, a22 = gram(u1, u1).real, gram(u1, u2), gram(u2, u2).real
        r1, r2, syy = gram(u1, yc), gram(u2, yc), gram(yc, yc).real
        mu = self.multi
        # Cholesky of [[a11, a12], [conj a12, a22]] = L L^H, and the best (g, s) per group.
        a11, a22 = np.where(mu, a11, 1.0), np.where(mu, a22, 1.0)
        l11 = np.sqrt(a11)
        l21 = np.conj(a12) / l11
        l22 = np.sqrt(np.maximum(a22 - np.abs(l21) ** 2, 1e-300))
        det = np.where(mu, a11 * a22 - np.abs(a12) ** 2, 1.0)
        g_hat = (a22 * r1 - a12 * r2) / det
        s_hat = (a11 * r2 - np.conj(a12) * r1) / det
        self.l11, self.l21, self.l22 = l11, l21, l22
        self.g_hat, self.s_hat = g_hat, s_hat
        # What no (g, s) explains: the within-group noise, a constant of the cost.
        explained = np.real(np.conj(g_hat) * r1 + np.conj(s_hat) * r2)
        self.scatter = np.where(mu, np.maximum(syy - explained, 0.0), syy)
        self.inv_d2 = inv_d2

    @property
    def size(self) -> int:
        """Number of groups."""
        return int(self.starts.size)


def _group_starts(
    freq: NDArray[np.float64],
    dt: float,
    features: list[tuple[float, float, float]],
    rho: float = _GROUP_RHO,
) -> NDArray[np.intp]:
    """First bin of each group: wide far from the features, single bins at them.

    A group spans at most ``rho`` times the distance to the nearest feature (an
    interval ``(low_hz, high_hz, rel)`` seen ``rel * f / rho`` farther away, so ``rel``
    sets the relative resolution inside it), to the frequency itself (1/f terms) and
    to the frequency over which the largest delay turns the phase by a radian.
    """
    df = float(freq[1] - freq[0]) if freq.size > 1 else 1.0
    distance = np.minimum(freq, 1.0 / (2.0 * math.pi * (_MAX_DELAY_SAMPLES + 2.0) * dt))
    for low_hz, high_hz, rel in features:
        gap = np.maximum(np.maximum(low_hz - freq, freq - high_hz), 0.0) + rel * freq / rho
        distance = np.minimum(distance, gap)
    width_bins = np.floor(rho * distance / df).astype(np.intp)
    starts = []
    i = 0
    while i < freq.size:
        w = int(min(width_bins[i], freq.size - i))
        starts.append(i)
        i += w if w >= _MIN_GROUP else 1
    return np.asarray(starts, dtype=np.intp)


class _Grouped:
    """Residual of the grouped data: the (g, s) form per group, then the projected moments.

    Called with a parameter vector it gives the residual; :meth:`costs` gives the
    costs (sums of squares) of many parameter vectors at once, for the start search.
    """

    def __init__(
        self, model: _Model, groups: _Groups, dt: float, weight: NDArray[np.float64]
    ) -> None:
        gp = groups
        self.model, self.gp = model, gp
        mu = self.mu = gp.multi
        m = gp.counts.astype(np.float64)
        self.span = np.where(mu, gp.f_hi - gp.f_lo, 1.0)
        edge_f = np.concatenate([gp.f_lo[mu], gp.f_hi[mu]])
        self.freqs = np.concatenate([gp.f_c, edge_f])
        self.z_inv = np.exp(-2j * np.pi * self.freqs * dt)
        self.powers = _Powers(self.z_inv)
        self.n_g, self.n_multi = gp.size, int(mu.sum())
        self.w_form = weight[mu]
        # Rows: sqrt(M) (mean error - transient), sqrt(D2) (slope of error - of transient).
        w_rows = np.concatenate([weight * np.sqrt(m), (weight * np.sqrt(gp.d2))[mu]])
        self.w_rows = np.concatenate([w_rows, w_rows])
        self.x0, self.dx0 = gp.x0, gp.x1
        self.y1, self.x1, self.dx1 = gp.y1[mu], gp.x1[mu], gp.dx1[mu]
        self.inv_m, self.inv_d2 = 1.0 / m[:, None], gp.inv_d2[mu][:, None]

    def __call__(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        gp, mu, span = self.gp, self.mu, self.span
        n_g, n_multi = self.n_g, self.n_multi
        h, den = self.model.response(theta, self.freqs)
        g = h[:n_g]
        s = np.zeros(n_g, dtype=np.complex128)
        s[mu] = (h[n_g + n_multi :] - h[n_g : n_g + n_multi]) / span[mu]
        dg, ds = g[mu] - gp.g_hat[mu], s[mu] - gp.s_hat[mu]
        w_form = self.w_form
        form = np.concatenate(
            [(gp.l11[mu] * dg + np.conj(gp.l21[mu]) * ds) * w_form, gp.l22[mu] * ds * w_form]
        )
        mean = (gp.y0 - g[:, None] * self.x0 - s[:, None] * self.dx0) * self.inv_m
        slope = (self.y1 - g[mu, None] * self.x1 - s[mu, None] * self.dx1) * self.inv_d2
        basis_all = self.powers(den.size) / np.polyval(den[::-1], self.z_inv)[:, None]
        basis_slope = (basis_all[n_g + n_multi :] - basis_all[n_g : n_g + n_multi]) / span[mu, None]
        basis = np.concatenate([basis_all[:n_g], basis_slope])
        w_rows = self.w_rows
        q, _ = np.linalg.qr(np.concatenate([basis.real, basis.imag]) * w_rows[:, None])
        err = np.concatenate([mean, slope])
        e = np.concatenate([err.real, err.imag]) * w_rows[:, None]
        out = (e - q @ (q.T @ e)).ravel()
        return np.asarray(np.concatenate([form.real, form.imag, out]), dtype=np.float64)

    def costs(self, thetas: list[NDArray[np.float64]]) -> NDArray[np.float64]:
        """``r @ r`` of the residual of each of ``thetas`` (inf where the model fails).

        The same sums as :meth:`__call__`, batched (closed loop without a compensator,
        all plants of one order: the start search's grid; else one by one). Equal to
        the one-by-one costs to rounding, which is all a ranking of the grid needs.
        """
        model = self.model
        loop = model.loop
        out = np.full(len(thetas), math.inf)
        rows: list[int] = []
        nums: list[NDArray[np.float64]] = []
        dens: list[NDArray[np.float64]] = []
        for i, theta in enumerate(thetas):
            try:
                p = model.params(theta)
            except (ValueError, ArithmeticError):
                continue
            num, den = plant_tf(p.jm, p.jl, p.ks, p.kv, model.feedback, model.lag, 0.0)
            rows.append(i)
            nums.append(np.concatenate([np.zeros(den.size - num.size), num]))
            dens.append(den)
        batchable = (
            loop is not None
            and not loop.has_compensator
            and all(model.delay_s(theta) == 0.0 for theta in thetas)
            and len({d.size for d in dens}) <= 1
        )
        if not batchable or loop is None:
            return np.array([_cost(self, theta) for theta in thetas])
        for lo in range(0, len(rows), _COST_BATCH):
            idx = rows[lo : lo + _COST_BATCH]
            num_b = np.array(nums[lo : lo + _COST_BATCH])
            den_b = np.array(dens[lo : lo + _COST_BATCH])
            try:
                with np.errstate(all="ignore"):
                    h, den_cl = lifted_speed_responses(num_b, den_b, loop, self.freqs, model.dt)
                    values = self._batch_costs(h, den_cl)
            except (ValueError, np.linalg.LinAlgError):
                values = np.array([_cost(self, thetas[i]) for i in idx])
            out[idx] = np.where(np.isfinite(values), values, math.inf)
        return out

    def _batch_costs(
        self, h: NDArray[np.complex128], den: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        gp, mu, span = self.gp, self.mu, self.span
        n_g, n_multi = self.n_g, self.n_multi
        g = h[:, :n_g]
        s = np.zeros(g.shape, dtype=np.complex128)
        s[:, mu] = (h[:, n_g + n_multi :] - h[:, n_g : n_g + n_multi]) / span[mu]
        dg, ds = g[:, mu] - gp.g_hat[mu], s[:, mu] - gp.s_hat[mu]
        form_a = (gp.l11[mu] * dg + np.conj(gp.l21[mu]) * ds) * self.w_form
        form_b = gp.l22[mu] * ds * self.w_form
        form = np.sum(np.abs(form_a) ** 2 + np.abs(form_b) ** 2, axis=1)
        mean = (gp.y0 - g[:, :, None] * self.x0 - s[:, :, None] * self.dx0) * self.inv_m
        slope = (self.y1 - g[:, mu, None] * self.x1 - s[:, mu, None] * self.dx1) * self.inv_d2
        k = den.shape[1]
        a = np.zeros((den.shape[0], self.z_inv.size), dtype=np.complex128)
        for j in range(k - 1, -1, -1):  # Horner in z^-1, den[0] the constant term
            a = a * self.z_inv + den[:, j : j + 1]
        basis_all = self.powers(k)[None] / a[:, :, None]
        basis_slope = (basis_all[:, n_g + n_multi :] - basis_all[:, n_g : n_g + n_multi]) / span[
            mu, None
        ]
        basis = np.concatenate([basis_all[:, :n_g], basis_slope], axis=1)
        w = self.w_rows[None, :, None]
        q, _ = np.linalg.qr(np.concatenate([basis.real, basis.imag], axis=1) * w)
        err = np.concatenate([mean, slope], axis=1)
        e = np.concatenate([err.real, err.imag], axis=1) * w
        projected = e - q @ (np.swapaxes(q, 1, 2) @ e)
        return np.asarray(form + np.sum(projected**2, axis=(1, 2)), dtype=np.float64)


def _grouped(model: _Model, groups: _Groups, dt: float, weight: NDArray[np.float64]) -> _Grouped:
    """Residual of the grouped data (:class:`_Grouped`)."""
    return _Grouped(model, groups, dt, weight)


def _scan_residual(
    model: _Model,
    initial: ModalGuess,
    freq: NDArray[np.float64],
    xf: NDArray[np.complex128],
    yf: NDArray[np.complex128],
    dt: float,
) -> Residual:
    """The start search's residual: the first 4 blocks, bins merged outside the search range.

    Inside the search range (and around the antiresonance) the groups keep a relative
    resolution of ``_SCAN_RESOLUTION``, finer than the scan's grid steps.
    """
    lo, hi = initial.search_hz or (initial.resonance_hz, initial.resonance_hz)
    features = [(lo, hi, _SCAN_RESOLUTION)]
    if model.feedback == "motor":
        if initial.antiresonance_hz is not None:
            features.append((initial.antiresonance_hz, initial.antiresonance_hz, _SCAN_RESOLUTION))
        else:
            features.append((lo / 2.6, hi, _SCAN_RESOLUTION))
    scan_blocks = min(4, xf.shape[1])
    scan_groups = _Groups(
        _group_starts(freq, dt, features), freq, xf[:, :scan_blocks], yf[:, :scan_blocks]
    )
    return _grouped(model, scan_groups, dt, np.ones(scan_groups.size))


def _fit_reduced(
    model: _Model,
    initial: ModalGuess,
    freq: NDArray[np.float64],
    xf: NDArray[np.complex128],
    yf: NDArray[np.complex128],
    dt: float,
    long: bool,
) -> tuple[optimize.OptimizeResult, int, float]:
    """The fit on merged bins: full resolution at the resonance, coarse far from it.

    The scan groups at a relative resolution inside the search range; each local fit
    groups around the present resonance (and antiresonance), so the final pass has
    single bins where the mode is. Returns as :func:`_fit_full`.
    """
    n_blocks = xf.shape[1]
    scan = _scan_residual(model, initial, freq, xf, yf, dt)

    def groups_at(theta: NDArray[np.float64]) -> _Groups:
        p = model.params(theta)
        points = [(p.resonance_hz, p.resonance_hz, 0.0)]
        if model.feedback == "motor":
            points.append((p.antiresonance_hz, p.antiresonance_hz, 0.0))
        return _Groups(_group_starts(freq, dt, points), freq, xf, yf)

    # The local fits from the starts on the scan's grouping and blocks (fine over the
    # whole search range); the final pass below takes every block.
    residual = scan
    # Evaluations are cheap here: every start (and its damping variants) gets a local fit.
    result = _solve(residual, model, initial, scan, max_starts=2, jacobian=False)
    # Regroup at the fitted mode, then the pass weighted by the local residual level.
    groups = groups_at(result.x)
    # The weights of the full fit, from one full-resolution residual, averaged per group.
    plain = _projected(model, freq, dt, xf, yf)(result.x)
    bin_weight = _noise_weight(plain, freq.size, n_blocks)
    weight = np.asarray(np.add.reduceat(bin_weight, groups.starts) / groups.counts)
    result = _refine(_grouped(model, groups, dt, weight), model, initial, result.x)
    floor = float(np.sum(weight**2 * groups.scatter))
    return result, 2 * xf.size, floor


def _with_warnings(fit: TwoMassFit, notes: list[str]) -> TwoMassFit:
    return replace(fit, warnings=(*notes, *fit.warnings))
