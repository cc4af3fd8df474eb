"""Series compensators on the speed controller's output: types and design.

Public API (stable, used by :mod:`tuner.commissioning`):

* :class:`NoCompensator`
* :class:`FirCompensator` ``(delay_s, delay_samples, sample_period_s, w0=0.5, w1=0.5,
  realisation)`` - ``y = w0 x[k] + w1 x[k - d]``; the drive writes ``delay_s``,
  realises ``delay_samples`` (fractional: linear interpolation between samples).
* :class:`NotchCompensator` ``(k1..k5, frequency_hz, zeta_z, zeta_p, sample_period_s)`` -
  ``y[k] = K1 y[k-1] - K2 y[k-2] + K3 x[k] - K4 x[k-1] + K5 x[k-2]``.
* ``design_fir(model_or_t_osc_s, loop, resonance_ci_hz=None, gains=None, robust=False)
  -> FirDesign``
* ``design_notch(model, loop, zeta_p=0.5, fixed_point=None) -> NotchCompensator``
* ``choose_compensator(mode, model, loop, gains=None, resonance_ci_hz=None,
  notch_zeta_p=0.5, fixed_point=None, robust_fir=False, criterion="stable_gain",
  filters=None) -> Choice``
* :class:`FixedPointFormat` ``(word_bits=16, frac_bits=14)`` for the notch check.
* ``rbj_biquad(type_name, frequency_hz, q, gain_db, rate_hz) -> (b, a)`` - RBJ
  cookbook biquad (bilinear, pre-warped at ``frequency_hz``), ``a[0] = 1``.
* :class:`BiquadFilterSpec` ``(rate_hz, frequency_resolution_hz=1, q_resolution=None,
  n_stages=2, gain_resolution_db=None)``, :class:`FirNotchFilter`,
  :class:`NoTorqueFilter`: what a drive can run (``TorqueFilter``);
  ``runnable_modes(filters)``, ``check_runnable(mode, filters)``.
* :class:`BiquadStage` ``(type_name, frequency_hz, q, gain_db)``,
  :class:`BiquadCompensator` ``(stages, rate_hz)`` - the stages the drive runs, at
  its rate, seen from the speed loop; ``parameter_values()`` /
  ``from_parameter_values(values, spec)`` with logical names ``filter{i}_{type,
  frequency_hz, q, gain_db}``.
* ``design_biquad_notch(model, loop, spec, gains=None, resonance_ci_hz=None,
  zeta_p=0.5, second_mode=None) -> BiquadDesign`` - the notch in the biquad family,
  quantised to the drive's objects, the quantised setting with the best margins.

Every compensator has ``frequency_response(freq_hz, sample_period_s)`` and
``state_space(sample_period_s)`` (:class:`tuner.design.loop.Compensator`).

Notch coefficients (matched pole-zero mapping, T the control period, w the
identified resonance omega_p, zeta_z its damping, zeta_p the new pole damping)::

    K1 = 2 exp(-zeta_p w T) cos(w T sqrt(1 - zeta_p^2)),   K2 = exp(-2 zeta_p w T)
    a1 = 2 exp(-zeta_z w T) cos(w T sqrt(1 - zeta_z^2)),   a2 = exp(-2 zeta_z w T)
    K3 = (1 - K1 + K2) / (1 - a1 + a2),   K4 = K3 a1,   K5 = K3 a2

so that ``W(1) = K3 (1 - a1 + a2) / (1 - K1 + K2) = 1`` exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from drivers.filters import BIQUAD_TYPES, biquad_coefficients
from identification.twomass import TwoMassParams
from tuner.design.gains import tune_gains
from tuner.design.loop import (
    Compensator,
    ComplexArray,
    FirRealisation,
    LoopStructure,
    SpeedGains,
    StateSpace,
    fir_state_space,
    gain_state_space,
    series,
)
from tuner.design.margins import (
    Margins,
    ci_shifts,
    detuning_table,
    margins,
)
from tuner.errors import DesignError

Mode = Literal["auto", "fir", "notch", "none"]
Criterion = Literal["stable_gain", "tuned_gain"]


def _z(freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
    f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
    return np.asarray(np.exp(2j * np.pi * f * sample_period_s), dtype=np.complex128)


@dataclass(frozen=True)
class NoCompensator:
    """No series compensator: W = 1."""

    @property
    def kind(self) -> str:
        """``"none"``."""
        return "none"

    def frequency_response(self, freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
        """Ones, shape of ``freq_hz``."""
        return np.ones(np.atleast_1d(np.asarray(freq_hz)).shape, dtype=np.complex128)

    def state_space(self, sample_period_s: float) -> StateSpace:
        """A unit gain without states."""
        return gain_state_space(1.0)


@dataclass(frozen=True, kw_only=True)
class FirCompensator:
    """The FIR ``y = w0 x[k] + w1 x[k - d]`` of Vukosavic & Stojic.

    Attributes
    ----------
    delay_s : float
        The delay to write into the drive, s.
    delay_samples : float
        The delay the drive realises, control periods (fractional: linear
        interpolation between the neighbouring samples).
    sample_period_s : float
        Control period the design is for, s.
    w0, w1 : float
        Weights of the present and the delayed input (0.5 each: DC gain 1).
    realisation : {"interpolated", "round", "truncate"}
        How the drive realises ``delay_s``.
    """

    delay_s: float
    delay_samples: float
    sample_period_s: float
    w0: float = 0.5
    w1: float = 0.5
    realisation: FirRealisation = "interpolated"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_samples) and self.delay_samples >= 0.0):
            raise DesignError(f"FIR delay must be >= 0 samples, got {self.delay_samples!r}")

    @property
    def kind(self) -> str:
        """``"fir"``."""
        return "fir"

    def taps(self) -> np.ndarray:
        """Impulse response as the drive runs it, shape (ceil(delay_samples) + 1,)."""
        m = math.floor(self.delay_samples)
        frac = self.delay_samples - m
        h = np.zeros(m + 2)
        h[0] += self.w0
        h[m] += self.w1 * (1.0 - frac)
        h[m + 1] += self.w1 * frac
        return h if frac > 0.0 else h[:-1]

    def frequency_response(self, freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
        """``w0 + w1 ((1 - f) z^-m + f z^-(m+1))`` with ``delay_samples = m + f``."""
        z_inv = 1.0 / _z(freq_hz, sample_period_s)
        h = self.taps()
        # The (at most three) nonzero taps only, z^-i by integer powers: a Horner
        # sweep costs one array pass per sample of delay.
        out = np.zeros(z_inv.shape, dtype=np.complex128)
        for lag in np.nonzero(h)[0].tolist():
            out += h[lag] * z_inv**lag
        return out

    def state_space(self, sample_period_s: float) -> StateSpace:
        """Shift register of the taps."""
        return fir_state_space(self.taps())

    def attenuation_db_at(self, freq_hz: float) -> float:
        """Attenuation ``-20 log10 |W|`` at ``freq_hz``, dB (positive = attenuated)."""
        w = abs(self.frequency_response([freq_hz], self.sample_period_s)[0])
        return math.inf if w == 0.0 else -20.0 * math.log10(w)

    def phase_lag_deg_at(self, freq_hz: float) -> float:
        """Phase lag ``-angle(W)`` at ``freq_hz``, deg."""
        return -math.degrees(np.angle(self.frequency_response([freq_hz], self.sample_period_s)[0]))


@dataclass(frozen=True)
class FixedPointFormat:
    """A signed fixed-point coefficient format (e.g. Q2.14 in 16 bits).

    Attributes
    ----------
    word_bits : int
        Total bits including the sign.
    frac_bits : int
        Fractional bits.
    """

    word_bits: int = 16
    frac_bits: int = 14

    def quantise(self, value: float) -> float:
        """Round ``value`` to the format; raise DesignError if it does not fit."""
        scale = 2.0**self.frac_bits
        q = round(value * scale)
        lim = 2 ** (self.word_bits - 1)
        if not -lim <= q <= lim - 1:
            raise DesignError(
                f"notch coefficient {value:.6f} does not fit a {self.word_bits}-bit word with "
                f"{self.frac_bits} fractional bits; use fewer fractional bits"
            )
        return q / scale


@dataclass(frozen=True)
class FixedPointCheck:
    """Result of quantising notch coefficients.

    Attributes
    ----------
    coefficients : tuple of float
        Quantised K1..K5.
    pole_radius : float
        Largest pole radius of the quantised filter (must be < 1).
    depth_db : float
        Depth of the exact filter at the notch frequency, dB (negative).
    quantised_depth_db : float
        Depth of the quantised filter at the notch frequency, dB.
    dc_gain : float
        DC gain of the quantised filter.
    """

    coefficients: tuple[float, float, float, float, float]
    pole_radius: float
    depth_db: float
    quantised_depth_db: float
    dc_gain: float

    @property
    def ok(self) -> bool:
        """Poles inside the unit circle and depth within 1 dB of the exact filter."""
        return self.pole_radius < 1.0 and abs(self.quantised_depth_db - self.depth_db) <= 1.0


@dataclass(frozen=True, kw_only=True)
class NotchCompensator:
    """Second-order notch ``W(z) = (K3 z^2 - K4 z + K5) / (z^2 - K1 z + K2)``.

    Attributes
    ----------
    k1, k2, k3, k4, k5 : float
        Coefficients of the difference equation (module docstring).
    frequency_hz : float
        Notch frequency (zeros and poles), Hz.
    zeta_z : float
        Damping of the zeros (the plant's resonance damping).
    zeta_p : float
        Damping of the poles.
    sample_period_s : float
        Control period the coefficients are for, s.
    fixed_point_check : FixedPointCheck or None
        The check of a fixed-point representation, if the drive has one.
    """

    k1: float
    k2: float
    k3: float
    k4: float
    k5: float
    frequency_hz: float
    zeta_z: float
    zeta_p: float
    sample_period_s: float
    fixed_point_check: FixedPointCheck | None = field(default=None, compare=False)

    @property
    def kind(self) -> str:
        """``"notch"``."""
        return "notch"

    @property
    def coefficients(self) -> tuple[float, float, float, float, float]:
        """(K1, K2, K3, K4, K5)."""
        return (self.k1, self.k2, self.k3, self.k4, self.k5)

    def frequency_response(self, freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
        """W at ``freq_hz`` evaluated with ``z = exp(j 2 pi f sample_period_s)``."""
        z = _z(freq_hz, sample_period_s)
        num = self.k3 * z**2 - self.k4 * z + self.k5
        den = z**2 - self.k1 * z + self.k2
        return np.asarray(num / den, dtype=np.complex128)

    def state_space(self, sample_period_s: float) -> StateSpace:
        """Controllable canonical form."""
        k1, k2, k3, k4, k5 = self.coefficients
        return (
            np.array([[k1, -k2], [1.0, 0.0]]),
            np.array([[1.0], [0.0]]),
            np.array([[k3 * k1 - k4, k5 - k3 * k2]]),
            np.array([[k3]]),
        )

    def depth_db(self) -> float:
        """|W| at the notch frequency, dB (negative)."""
        w = abs(self.frequency_response([self.frequency_hz], self.sample_period_s)[0])
        return 20.0 * math.log10(w)

    def dc_gain(self) -> float:
        """W(1)."""
        return (self.k3 - self.k4 + self.k5) / (1.0 - self.k1 + self.k2)


def matched_pair(omega_rad_s: float, zeta: float, sample_period_s: float) -> tuple[float, float]:
    """``(c1, c2)`` of ``z^2 - c1 z + c2``: roots exp(s T), s roots of s^2 + 2 zeta w s + w^2."""
    if not 0.0 <= zeta < 1.0:
        raise DesignError(f"notch damping must be in [0, 1), got {zeta!r}")
    wt = omega_rad_s * sample_period_s
    r = math.exp(-zeta * wt)
    return 2.0 * r * math.cos(wt * math.sqrt(1.0 - zeta**2)), r * r


def notch_coefficients(
    frequency_hz: float, zeta_z: float, zeta_p: float, sample_period_s: float
) -> tuple[float, float, float, float, float]:
    """K1..K5 by matched pole-zero mapping with DC gain exactly 1 (module docstring)."""
    w = 2.0 * math.pi * frequency_hz
    if not 0.0 < w * sample_period_s < math.pi:
        raise DesignError(
            f"notch at {frequency_hz:.1f} Hz is above the Nyquist frequency "
            f"{0.5 / sample_period_s:.1f} Hz of the control period"
        )
    k1, k2 = matched_pair(w, zeta_p, sample_period_s)
    a1, a2 = matched_pair(w, zeta_z, sample_period_s)
    k3 = (1.0 - k1 + k2) / (1.0 - a1 + a2)
    return k1, k2, k3, k3 * a1, k3 * a2


def check_fixed_point(notch: NotchCompensator, fmt: FixedPointFormat) -> FixedPointCheck:
    """Quantise K1..K5 to ``fmt`` and compare poles and depth with the exact filter."""
    q = tuple(fmt.quantise(k) for k in notch.coefficients)
    qn = NotchCompensator(
        k1=q[0], k2=q[1], k3=q[2], k4=q[3], k5=q[4],
        frequency_hz=notch.frequency_hz, zeta_z=notch.zeta_z, zeta_p=notch.zeta_p,
        sample_period_s=notch.sample_period_s,
    )  # fmt: skip
    radius = float(np.max(np.abs(np.roots([1.0, -q[0], q[1]]))))
    return FixedPointCheck(
        coefficients=(q[0], q[1], q[2], q[3], q[4]),
        pole_radius=radius,
        depth_db=notch.depth_db(),
        quantised_depth_db=qn.depth_db(),
        dc_gain=qn.dc_gain(),
    )


def design_notch(
    model: TwoMassParams,
    loop: LoopStructure,
    zeta_p: float = 0.5,
    fixed_point: FixedPointFormat | None = None,
) -> NotchCompensator:
    """The paper's notch matched to the identified resonance.

    Zeros at the identified omega_p with the identified damping zeta_p of the
    plant (they cancel the resonant poles); poles at the same frequency with
    damping ``zeta_p``. With ``fixed_point`` the returned coefficients are the
    quantised ones the drive will run, and the check must pass.

    Raises
    ------
    DesignError
        The notch is above Nyquist, or the fixed-point filter has poles on or
        outside the unit circle or a depth more than 1 dB off.
    """
    if loop.is_continuous:
        raise DesignError("a notch needs a control period > 0")
    T = loop.control_period_s
    k = notch_coefficients(model.resonance_hz, model.zeta_p, zeta_p, T)
    notch = NotchCompensator(
        k1=k[0], k2=k[1], k3=k[2], k4=k[3], k5=k[4], frequency_hz=model.resonance_hz,
        zeta_z=model.zeta_p, zeta_p=zeta_p, sample_period_s=T,
    )  # fmt: skip
    if fixed_point is None:
        return notch
    check = check_fixed_point(notch, fixed_point)
    if check.pole_radius >= 1.0:
        raise DesignError(
            f"notch coefficients in {fixed_point.word_bits}-bit fixed point put a pole at radius "
            f"{check.pole_radius:.6f} (unstable); use more fractional bits or a larger zeta_p"
        )
    if abs(check.quantised_depth_db - check.depth_db) > 1.0:
        raise DesignError(
            f"notch depth {check.quantised_depth_db:.1f} dB in {fixed_point.word_bits}-bit fixed "
            f"point differs from the designed {check.depth_db:.1f} dB by more than 1 dB; "
            "use more fractional bits"
        )
    q = check.coefficients
    return NotchCompensator(
        k1=q[0], k2=q[1], k3=q[2], k4=q[3], k5=q[4], frequency_hz=notch.frequency_hz,
        zeta_z=notch.zeta_z, zeta_p=zeta_p, sample_period_s=T, fixed_point_check=check,
    )  # fmt: skip


@dataclass(frozen=True)
class FirCandidate:
    """One whole-sample FIR delay considered by :func:`design_fir`.

    Attributes
    ----------
    delay_samples : float
        Delay in control periods.
    nominal_gain : float
        Largest stable multiplier (relative gain G for a P controller) at the
        identified resonance.
    worst_case_gain : float
        Its minimum over the resonance interval.
    """

    delay_samples: float
    nominal_gain: float
    worst_case_gain: float


@dataclass(frozen=True)
class FirDesign:
    """Result of :func:`design_fir`.

    Attributes
    ----------
    compensator : FirCompensator
        The FIR to write into the drive.
    exact_delay_s : float
        T_osc / 2, s.
    attenuation_db : float
        Attenuation of the realised FIR at f_osc, dB.
    crossover_hz : float or None
        Crossover of the loop with ``gains`` and the FIR (None without gains).
    phase_lag_deg_at_crossover : float or None
        The FIR's phase lag there, deg.
    candidates : tuple of FirCandidate
        Whole-sample delays compared (empty for an interpolated delay or
        without a model).
    reason : str
        Why this delay.
    """

    compensator: FirCompensator
    exact_delay_s: float
    attenuation_db: float
    crossover_hz: float | None
    phase_lag_deg_at_crossover: float | None
    candidates: tuple[FirCandidate, ...]
    reason: str


def _fir(delay_samples: float, loop: LoopStructure) -> FirCompensator:
    T = loop.control_period_s
    # Half a sample of headroom for a truncating drive: it truncates the REAL32 delay.
    headroom = 0.5 if loop.fir_realisation == "truncate" else 0.0
    delay_s = (delay_samples + headroom) * T
    return FirCompensator(
        delay_s=delay_s,
        delay_samples=delay_samples,
        sample_period_s=T,
        realisation=loop.fir_realisation,
    )


def design_fir(
    model_or_t_osc_s: TwoMassParams | float,
    loop: LoopStructure,
    resonance_ci_hz: tuple[float, float] | None = None,
    gains: SpeedGains | None = None,
    robust: bool = False,
) -> FirDesign:
    """FIR ``0.5 + 0.5 z^-n`` with ``n T`` as close to T_osc/2 as the drive realises.

    Parameters
    ----------
    model_or_t_osc_s : TwoMassParams or float
        The identified model, or just the oscillation period T_osc in s.
    loop : LoopStructure
        The drive's loop; ``fir_realisation`` decides interpolated or whole samples.
    resonance_ci_hz : (float, float), optional
        Interval of the identified resonance, Hz (default +-10 %).
    gains : SpeedGains, optional
        Present speed-loop gains: the comparison uses them (else a P
        controller) and the phase lag is reported at their crossover.
    robust : bool
        Interpolating drives only (needs a model): instead of exactly T_osc/2,
        take the delay among T_osc/2 * (1, 1.05, 1.10, 1.15) (motor feedback) or
        (1, 0.95, 0.90, 0.85) (load feedback) with the largest worst-case stable
        gain over the interval. Off by default: the paper's design is T_osc/2.

    Notes
    -----
    Whole samples: the stable-gain limit falls off a cliff on one side of the
    exact delay (too short with motor feedback, too long with load feedback),
    so with a model the candidates floor-1 .. ceil+1 of the exact delay are
    compared by their worst-case largest stable gain over the interval and the
    best is taken. Without a model: the longer of floor/ceil for motor
    feedback, the shorter for load feedback.
    """
    if loop.is_continuous:
        raise DesignError("an FIR needs a control period > 0")
    model = model_or_t_osc_s if isinstance(model_or_t_osc_s, TwoMassParams) else None
    if model is not None:
        t_osc = model.t_osc_s
    else:
        assert not isinstance(model_or_t_osc_s, TwoMassParams)
        t_osc = float(model_or_t_osc_s)
    if not (math.isfinite(t_osc) and t_osc > 0.0):
        raise DesignError(f"oscillation period must be positive, got {t_osc!r} s")
    T = loop.control_period_s
    exact = 0.5 * t_osc / T
    if exact < 1.0:
        raise DesignError(
            f"T_osc/2 = {0.5 * t_osc * 1e6:.0f} us is shorter than one control period "
            f"({T * 1e6:.0f} us): the FIR cannot be realised"
        )
    candidates: list[FirCandidate] = []
    if loop.fir_realisation == "interpolated" and not (robust and model is not None):
        fir = _fir(exact, loop)
        reason = f"delay T_osc/2 = {exact:.2f} samples, interpolated by the drive"
    elif model is None:
        n = math.ceil(exact) if loop.feedback == "motor" else math.floor(exact)
        fir = _fir(float(n), loop)
        reason = (
            f"whole-sample delay {n} ({exact:.2f} exact): rounded "
            f"{'up' if loop.feedback == 'motor' else 'down'} for {loop.feedback}-side feedback "
            "(no model to compare candidates)"
        )
    else:
        shifts = ci_shifts(model, resonance_ci_hz)
        if loop.fir_realisation == "interpolated":
            # The safe side of the cliff: longer for motor, shorter for load feedback.
            sign = 1.0 if loop.feedback == "motor" else -1.0
            delays = [exact * (1.0 + sign * d) for d in (0.0, 0.05, 0.10, 0.15)]
        else:
            delays = [float(k) for k in range(max(1, math.floor(exact) - 1), math.ceil(exact) + 2)]
        for delay in delays:
            table = detuning_table(model, loop, gains, _fir(delay, loop), shifts)
            nominal = next(r for r in table.rows if abs(r.shift) < 1e-12)
            candidates.append(
                FirCandidate(delay, nominal.max_gain_multiplier, table.worst().max_gain_multiplier)
            )
        best = max(candidates, key=lambda c: (c.worst_case_gain, c.nominal_gain))
        fir = _fir(best.delay_samples, loop)
        what = "whole-sample" if loop.fir_realisation != "interpolated" else "robust interpolated"
        reason = (
            f"{what} delay {best.delay_samples:.2f} samples ({exact:.2f} exact): largest "
            f"worst-case stable gain {best.worst_case_gain:.3g} over the resonance interval"
        )
    f_osc = 1.0 / t_osc
    crossover = lag = None
    if model is not None and gains is not None:
        m: Margins = margins(model, loop, gains, fir)
        if m.gain_crossings:
            crossover = m.gain_crossings[0].freq_hz
            lag = fir.phase_lag_deg_at(crossover)
    return FirDesign(
        compensator=fir,
        exact_delay_s=0.5 * t_osc,
        attenuation_db=fir.attenuation_db_at(f_osc),
        crossover_hz=crossover,
        phase_lag_deg_at_crossover=lag,
        candidates=tuple(candidates),
        reason=reason,
    )


@dataclass(frozen=True)
class ChoiceRow:
    """One compensator compared by :func:`choose_compensator`.

    Attributes
    ----------
    kind : str
        ``"none"``, ``"fir"`` or ``"notch"``.
    nominal_gain : float
        Largest stable multiplier on the gains at the identified resonance
        (relative gain G for a P controller); ``nan`` if not designable.
    worst_case_gain : float
        Its minimum over the resonance interval.
    worst_case_shift : float
        The resonance shift of that worst case.
    note : str
        Design remark or the reason it could not be designed.
    tuned_relative_gain : float
        With ``criterion="tuned_gain"``: the relative gain G of
        :func:`tuner.design.gains.tune_gains` with the margins held over the whole
        resonance interval (``nan`` otherwise).
    """

    kind: str
    nominal_gain: float
    worst_case_gain: float
    worst_case_shift: float
    note: str
    tuned_relative_gain: float = math.nan


@dataclass(frozen=True)
class Choice:
    """The compensator chosen, why, and the comparison table."""

    compensator: Compensator
    reason: str
    table: tuple[ChoiceRow, ...]


def choose_compensator(
    mode: Mode,
    model: TwoMassParams,
    loop: LoopStructure,
    gains: SpeedGains | None = None,
    resonance_ci_hz: tuple[float, float] | None = None,
    notch_zeta_p: float = 0.5,
    fixed_point: FixedPointFormat | None = None,
    robust_fir: bool = False,
    criterion: Criterion = "stable_gain",
    filters: TorqueFilter | None = None,
    second_mode: tuple[float, float] | None = None,
) -> Choice:
    """Pick a compensator; ``"auto"`` takes the largest worst-case stable gain.

    The worst case is over the resonance interval ``resonance_ci_hz``
    (default +-10 % of the identified resonance). With ``gains`` the numbers
    are multipliers on them; without, relative gains G of a P controller.
    ``robust_fir`` is passed to :func:`design_fir` as ``robust``.

    ``criterion="tuned_gain"`` ranks instead by the largest gain
    :func:`tuner.design.gains.tune_gains` finds with its default margins (8 dB,
    45 deg) held at the interval's ends, middle and the identified resonance.
    The stability limit alone
    ignores how well damped the resonance is below it: on the paper plant
    with motor feedback no compensator has the best worst-case limit but,
    at 45 deg phase margin, the lowest usable gain. Slower (seconds).

    ``filters`` is what the drive can run (``None``: the FIR and K1..K5 notch
    of the virtual drive). On a :class:`BiquadFilterSpec` drive ``notch`` is
    :func:`design_biquad_notch` and no FIR is designed; on a
    :class:`NoTorqueFilter` drive only ``none`` is. A mode the drive cannot
    run raises DesignError (:func:`check_runnable`): ``auto`` never picks one.
    ``second_mode`` (Hz, damping) goes to :func:`design_biquad_notch`.
    """
    check_runnable(mode, filters)
    runnable = runnable_modes(filters)
    shifts = ci_shifts(model, resonance_ci_hz)
    designed: dict[str, tuple[Compensator, str]] = {}
    errors: dict[str, str] = {}
    if mode in ("auto", "none"):
        designed["none"] = (NoCompensator(), "")
    if mode in ("auto", "fir") and "fir" in runnable:
        try:
            d = design_fir(model, loop, resonance_ci_hz, gains, robust=robust_fir)
            designed["fir"] = (d.compensator, f"{d.reason}; {d.attenuation_db:.0f} dB at f_osc")
        except DesignError as exc:
            errors["fir"] = str(exc)
    if mode in ("auto", "notch") and isinstance(filters, BiquadFilterSpec):
        try:
            bq = design_biquad_notch(
                model,
                loop,
                filters,
                gains,
                resonance_ci_hz,
                zeta_p=notch_zeta_p,
                second_mode=second_mode,
            )
            designed["biquad"] = (bq.compensator, bq.reason)
        except DesignError as exc:
            errors["biquad"] = str(exc)
    elif mode in ("auto", "notch") and "notch" in runnable:
        try:
            n = design_notch(model, loop, notch_zeta_p, fixed_point)
            designed["notch"] = (n, f"depth {n.depth_db():.1f} dB, pole damping {notch_zeta_p}")
        except DesignError as exc:
            errors["notch"] = str(exc)
    key = "biquad" if mode == "notch" and isinstance(filters, BiquadFilterSpec) else mode
    if mode != "auto" and key in errors:
        raise DesignError(f"cannot design the {key} compensator: {errors[key]}")
    rows = []
    for kind, (comp, note) in designed.items():
        table = detuning_table(model, loop, gains, comp, shifts)
        nominal = next(r for r in table.rows if abs(r.shift) < 1e-12)
        worst = table.worst()
        rows.append(
            ChoiceRow(
                kind, nominal.max_gain_multiplier, worst.max_gain_multiplier, worst.shift, note
            )
        )
    if criterion == "tuned_gain":
        ci = resonance_ci_hz or (0.9 * model.resonance_hz, 1.1 * model.resonance_hz)
        for i, row in enumerate(rows):
            try:
                tuned = tune_gains(
                    model, loop, designed[row.kind][0], resonance_ci_hz=ci, ci_points=3
                )
                rows[i] = replace(row, tuned_relative_gain=tuned.relative_gain(model))
            except DesignError:
                rows[i] = replace(row, tuned_relative_gain=0.0)
    elif criterion != "stable_gain":
        raise DesignError(f"criterion must be stable_gain or tuned_gain, got {criterion!r}")
    rows.extend(ChoiceRow(k, math.nan, math.nan, math.nan, e) for k, e in errors.items())
    valid = [r for r in rows if not math.isnan(r.worst_case_gain)]
    if criterion == "tuned_gain":
        best = max(valid, key=lambda r: (r.tuned_relative_gain, r.worst_case_gain))
    else:
        best = max(valid, key=lambda r: (r.worst_case_gain, r.nominal_gain))
    unit = "x the present gains" if gains is not None else "relative gain G (P controller)"
    interval = (
        f"{resonance_ci_hz[0]:.1f}..{resonance_ci_hz[1]:.1f} Hz"
        if resonance_ci_hz is not None
        else "+-10 % of the identified resonance"
    )
    if mode == "auto" and criterion == "tuned_gain":
        others = ", ".join(
            f"{r.kind} {r.tuned_relative_gain:.3g}" for r in valid if r.kind != best.kind
        )
        reason = (
            f"{best.kind}: largest gain G {best.tuned_relative_gain:.3g} keeping 8 dB / 45 deg "
            f"over {interval}" + (f"; {others}" if others else "")
        )
    elif mode == "auto":
        others = ", ".join(
            f"{r.kind} {r.worst_case_gain:.3g}" for r in valid if r.kind != best.kind
        )
        reason = (
            f"{best.kind}: largest worst-case stable gain {best.worst_case_gain:.3g} "
            f"({unit}) over {interval}" + (f"; {others}" if others else "")
        )
    else:
        reason = (
            f"{best.kind} as requested: worst-case stable gain {best.worst_case_gain:.3g} ({unit})"
        )
    return Choice(compensator=designed[best.kind][0], reason=reason, table=tuple(rows))


# --------------------------------------------------------------------------------------
# Parametric biquads (drives such as Ingenia Everest) and what a drive can run.
# --------------------------------------------------------------------------------------


def rbj_biquad(
    type_name: str, frequency_hz: float, q: float, gain_db: float, rate_hz: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """:func:`drivers.filters.biquad_coefficients` (the one home of the formulas, shared with
    the virtual drive's firmware), with bad parameters as a one-line :class:`DesignError`.

    Returns
    -------
    b, a : tuple of 3 float
        Numerator and denominator in powers of z^-1, ``a[0] = 1``.
    """
    try:
        b, a = biquad_coefficients(type_name, frequency_hz, q, gain_db, rate_hz)
    except ValueError as exc:
        raise DesignError(f"biquad {type_name}: {exc}") from None
    return (float(b[0]), float(b[1]), float(b[2])), (1.0, float(a[1]), float(a[2]))


@dataclass(frozen=True)
class BiquadFilterSpec:
    """A drive's parametric biquad filters on the torque (current) reference.

    The lead wires this from the profile's ``[torque_filter]`` table
    (``kind = "biquad"``).

    Attributes
    ----------
    rate_hz : float
        Rate at which the drive runs the filters, Hz: the speed-loop rate or a
        whole multiple of it (the current loop).
    frequency_resolution_hz : float or None
        Step of the frequency object, Hz (Ingenia: 1, a UINT32 in Hz); ``None``: continuous.
    q_resolution : float or None
        Step of the Q object (``None``: a float, continuous).
    n_stages : int
        Number of biquad stages in series.
    gain_resolution_db : float or None
        Step of the gain object, dB (``None``: a float, continuous).
    """

    rate_hz: float
    frequency_resolution_hz: float | None = 1.0
    q_resolution: float | None = None
    n_stages: int = 2
    gain_resolution_db: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise DesignError(f"torque filter rate must be positive, got {self.rate_hz!r} Hz")
        for name in ("frequency_resolution_hz", "q_resolution", "gain_resolution_db"):
            step = getattr(self, name)
            if step is not None and not (math.isfinite(step) and step > 0.0):
                raise DesignError(f"torque filter {name} must be positive, got {step!r}")
        if self.n_stages < 1:
            raise DesignError(f"a biquad torque filter needs >= 1 stage, got {self.n_stages!r}")

    @property
    def description(self) -> str:
        """``"2 parametric biquad filters at 20000 Hz"``."""
        plural = "s" if self.n_stages != 1 else ""
        return f"{self.n_stages} parametric biquad filter{plural} at {self.rate_hz:g} Hz"


@dataclass(frozen=True)
class FirNotchFilter:
    """The virtual drive's torque-reference stage: FIR ``0.5 + 0.5 z^-n`` or K1..K5 notch."""

    description: str = "an FIR and a K1..K5 notch stage"


@dataclass(frozen=True)
class NoTorqueFilter:
    """A drive without any torque-reference filter (Maxon EPOS4, Nanotec C5-E)."""

    description: str = "no torque-reference filter"


TorqueFilter = FirNotchFilter | BiquadFilterSpec | NoTorqueFilter
"""What a drive can run on its torque reference (``None`` where accepted: FIR + notch)."""


def runnable_modes(filters: TorqueFilter | None) -> tuple[str, ...]:
    """The ``--compensator`` values a drive with ``filters`` can run.

    ``notch`` on a biquad drive is the notch designed in its biquad family.
    """
    if filters is None or isinstance(filters, FirNotchFilter):
        return ("auto", "fir", "notch", "none")
    if isinstance(filters, BiquadFilterSpec):
        return ("auto", "notch", "none")
    return ("auto", "none")


def check_runnable(mode: str, filters: TorqueFilter | None) -> None:
    """Raise DesignError (exit 2) with a one-line reason if the drive cannot run ``mode``."""
    if mode not in ("auto", "fir", "notch", "none"):
        raise DesignError(f"compensator must be auto, fir, notch or none, got {mode!r}")
    allowed = runnable_modes(filters)
    if mode in allowed:
        return
    what = (filters or FirNotchFilter()).description
    stage = "FIR stage" if mode == "fir" else "notch stage"
    raise DesignError(
        f"--compensator {mode}: this drive has no {stage} (it offers {what}); "
        f"use --compensator {', '.join(allowed)}"
    )


@dataclass(frozen=True)
class BiquadStage:
    """One parametric biquad stage as the drive holds it.

    Attributes
    ----------
    type_name : str
        One of :data:`BIQUAD_TYPES`.
    frequency_hz : float
        Centre or corner frequency, Hz.
    q : float
        Quality factor.
    gain_db : float
        Gain (peak, shelf), dB; a peak with a negative gain is a notch of that depth.
    """

    type_name: str
    frequency_hz: float
    q: float
    gain_db: float = 0.0

    @property
    def type_code(self) -> int:
        """The drive's code of :attr:`type_name` (index in :data:`BIQUAD_TYPES`)."""
        return BIQUAD_TYPES.index(self.type_name)

    def coefficients(self, rate_hz: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(b, a)`` at ``rate_hz`` (:func:`rbj_biquad`)."""
        return rbj_biquad(self.type_name, self.frequency_hz, self.q, self.gain_db, rate_hz)

    def as_dict(self) -> dict[str, float | str]:
        """``{"type", "type_code", "frequency_hz", "q", "gain_db"}``."""
        return {
            "type": self.type_name,
            "type_code": self.type_code,
            "frequency_hz": self.frequency_hz,
            "q": self.q,
            "gain_db": self.gain_db,
        }


OFF_STAGE = BiquadStage("off", 0.0, 0.0, 0.0)

#: The fields of one stage as logical parameter names ``torque_filter{i}_{field}``.
BIQUAD_FIELDS: tuple[str, ...] = ("type", "frequency_hz", "q", "gain_db")


def biquad_parameter_name(stage: int, field_name: str) -> str:
    """Logical parameter name of a stage field (stage counted from 1): ``filter1_q``, the
    names the shipped profiles give their ``[[torque_filter.stages]]`` objects."""
    return f"filter{stage}_{field_name}"


def _stage_state_space(b: tuple[float, ...], a: tuple[float, ...]) -> StateSpace:
    b0, b1, b2 = b
    _, a1, a2 = a
    return (
        np.array([[-a1, -a2], [1.0, 0.0]]),
        np.array([[1.0], [0.0]]),
        np.array([[b1 - b0 * a1, b2 - b0 * a2]]),
        np.array([[b0]]),
    )


@dataclass(frozen=True, kw_only=True)
class BiquadCompensator:
    """Biquad stages in series on the torque reference, run by the drive at ``rate_hz``.

    Attributes
    ----------
    stages : tuple of BiquadStage
        The stages as written to the drive (quantised), ``off`` ones included.
    rate_hz : float
        Rate the drive runs them at, Hz.

    Notes
    -----
    At the speed-loop period T with ``N = rate_hz T`` (a whole number) the
    speed loop's output is held for N filter steps; the plant (discretised at
    T) is fed the filter output averaged over those N steps. That is exact for
    N = 1 (the filter itself) and, for N > 1, exact to first order in the
    filter's ripple within one speed period (the current loop smooths it).
    :meth:`frequency_response` and :meth:`state_space` are the same LTI system.
    """

    stages: tuple[BiquadStage, ...]
    rate_hz: float

    @property
    def kind(self) -> str:
        """``"biquad"``."""
        return "biquad"

    @property
    def active_stages(self) -> tuple[BiquadStage, ...]:
        """The stages that are not ``off``."""
        return tuple(s for s in self.stages if s.type_name != "off")

    def coefficients(self) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """``(b, a)`` of every active stage at :attr:`rate_hz`."""
        return [s.coefficients(self.rate_hz) for s in self.active_stages]

    def filter_response(self, freq_hz: ArrayLike) -> ComplexArray:
        """Response of the stages at their own rate (what the drive runs), shape (n,)."""
        z1 = 1.0 / _z(freq_hz, 1.0 / self.rate_hz)
        out = np.ones(z1.shape, dtype=np.complex128)
        for b, a in self.coefficients():
            out *= np.polyval(b[::-1], z1) / np.polyval(a[::-1], z1)
        return out

    def _ratio(self, sample_period_s: float) -> int:
        n = self.rate_hz * sample_period_s
        if not (round(n) >= 1 and abs(n - round(n)) < 1e-6 * max(1.0, n)):
            raise DesignError(
                f"the torque filter rate {self.rate_hz:g} Hz is not a whole multiple of the "
                f"speed-loop rate {1.0 / sample_period_s:g} Hz"
            )
        return round(n)

    def state_space(self, sample_period_s: float) -> StateSpace:
        """At the speed-loop period: the stages' cascade, lifted over N = rate T steps."""
        ss = gain_state_space(1.0)
        for b, a in self.coefficients():
            ss = series(ss, _stage_state_space(b, a))
        n = self._ratio(sample_period_s)
        if n == 1 or ss[0].shape[0] == 0:
            return ss
        A, B, C, D = ss
        # N steps with the input held; the output averaged over the N steps.
        Ak = np.eye(A.shape[0])
        sum_b = np.zeros_like(B)  # sum_{j<i} A^j B
        C_avg = np.zeros_like(C)
        D_avg = np.zeros_like(D)
        for _ in range(n):
            C_avg = C_avg + C @ Ak
            D_avg = D_avg + C @ sum_b + D
            sum_b = A @ sum_b + B
            Ak = A @ Ak
        return Ak, sum_b, C_avg / n, D_avg / n

    def frequency_response(self, freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
        """The response the speed loop sees at its period (the filter itself when N = 1)."""
        if self._ratio(sample_period_s) == 1:
            return self.filter_response(freq_hz)
        A, B, C, D = self.state_space(sample_period_s)
        z = _z(freq_hz, sample_period_s)
        k = A.shape[0]
        M = z[:, None, None] * np.eye(k)[None] - A[None]
        x = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (z.size, k, 1)))
        return np.asarray((C @ x)[:, 0, 0] + D[0, 0], dtype=np.complex128)

    def depth_db(self) -> float:
        """|W| at the first active stage's frequency, dB (0 without active stages)."""
        active = self.active_stages
        if not active:
            return 0.0
        w = abs(self.filter_response([active[0].frequency_hz])[0])
        return -math.inf if w == 0.0 else 20.0 * math.log10(w)

    def parameter_values(self) -> dict[str, float]:
        """The stages as logical parameter values ``torque_filter{i}_{field}`` (type as code)."""
        out: dict[str, float] = {}
        for i, s in enumerate(self.stages, start=1):
            out[biquad_parameter_name(i, "type")] = float(s.type_code)
            if s.type_name != "off":
                out[biquad_parameter_name(i, "frequency_hz")] = s.frequency_hz
                out[biquad_parameter_name(i, "q")] = s.q
                out[biquad_parameter_name(i, "gain_db")] = s.gain_db
        return out

    @classmethod
    def from_parameter_values(
        cls, values: dict[str, float], spec: BiquadFilterSpec
    ) -> BiquadCompensator:
        """The filter a drive runs from its logical parameter values (:meth:`parameter_values`).

        Raises
        ------
        DesignError
            A type code servotune does not know.
        """
        stages = []
        for i in range(1, spec.n_stages + 1):
            code = round(values.get(biquad_parameter_name(i, "type"), 0.0))
            if not 0 <= code < len(BIQUAD_TYPES):
                raise DesignError(f"torque filter {i} has type code {code}, which is unknown")
            name = BIQUAD_TYPES[code]
            if name == "off":
                stages.append(OFF_STAGE)
                continue
            try:
                frequency_hz = float(values[biquad_parameter_name(i, "frequency_hz")])
                q = float(values[biquad_parameter_name(i, "q")])
            except KeyError as exc:
                raise DesignError(
                    f"torque filter {i} is a {name} filter but its {exc.args[0]} is unknown"
                ) from None
            gain_db = float(values.get(biquad_parameter_name(i, "gain_db"), 0.0))
            stages.append(BiquadStage(name, frequency_hz, q, gain_db))
        return cls(stages=tuple(stages), rate_hz=spec.rate_hz)


def matched_biquad_stage(
    frequency_hz: float,
    zeta_z: float,
    zeta_p: float,
    rate_hz: float,
    type_name: str = "peak",
) -> BiquadStage:
    """The RBJ stage whose zeros and poles decay like ``zeta_z`` and ``zeta_p`` at ``frequency_hz``.

    ``"peak"``: the analogue prototype ``(s^2 + s A/Q + 1) / (s^2 + s/(A Q) + 1)``
    has zero damping ``A/(2Q)`` and pole damping ``1/(2 A Q)``, so a peak with
    ``A^2 = zeta_z/zeta_p`` (gain ``20 log10(zeta_z/zeta_p)`` dB, negative) is
    the notch of the paper. The bilinear map warps the damping; instead of the
    analogue values, ``A`` and ``Q`` are solved so that the digital zero and
    pole radii are exactly ``exp(-zeta w / rate)`` (those of the matched
    K1..K5 notch), which is the pre-warping that matters at high frequency.
    ``"notch"``: infinitely deep zeros, poles matched to ``zeta_p``.
    """
    if not 0.0 < frequency_hz < 0.5 * rate_hz:
        raise DesignError(
            f"a notch at {frequency_hz:.1f} Hz is above the Nyquist frequency "
            f"{0.5 * rate_hz:g} Hz of the {rate_hz:g} Hz torque filter"
        )
    if not (0.0 <= zeta_z < zeta_p and zeta_p > 0.0):
        raise DesignError(
            f"notch pole damping {zeta_p!r} must exceed the resonance damping {zeta_z!r}"
        )
    w = 2.0 * math.pi * frequency_hz / rate_hz
    rp2 = math.exp(-2.0 * zeta_p * w)
    alpha_over_a = (1.0 - rp2) / (1.0 + rp2)
    if type_name == "notch":
        return BiquadStage("notch", frequency_hz, math.sin(w) / (2.0 * alpha_over_a), 0.0)
    if type_name != "peak":
        raise DesignError(f"a matched notch stage is a peak or a notch, got {type_name!r}")
    rz2 = math.exp(-2.0 * zeta_z * w)
    alpha_a = (1.0 - rz2) / (1.0 + rz2)
    big_a = math.sqrt(alpha_a / alpha_over_a)
    alpha = math.sqrt(alpha_a * alpha_over_a)
    return BiquadStage("peak", frequency_hz, math.sin(w) / (2.0 * alpha), 40.0 * math.log10(big_a))


def _steps(value: float, step: float | None, around: int = 0) -> list[float]:
    """The multiples of ``step`` next to ``value`` (floor and ceil, ``around`` more each way)."""
    if step is None:
        return [value]
    lo = math.floor(value / step + 1e-9)
    hi = math.ceil(value / step - 1e-9)
    ks = range(lo - around, max(lo, hi) + around + 1)
    return [k * step for k in ks if k > 0]


def _quantised_stages(stage: BiquadStage, spec: BiquadFilterSpec) -> list[BiquadStage]:
    """``stage`` with Q and gain on the object's grid (Q: floor and ceil; gain: nearest)."""
    gain = stage.gain_db
    if spec.gain_resolution_db is not None and stage.type_name == "peak":
        gain = round(gain / spec.gain_resolution_db) * spec.gain_resolution_db
    return [replace(stage, q=q, gain_db=gain) for q in _steps(stage.q, spec.q_resolution)]


@dataclass(frozen=True)
class BiquadCandidate:
    """One quantised biquad setting compared by :func:`design_biquad_notch`.

    Attributes
    ----------
    stages : tuple of BiquadStage
        The active stages.
    nominal_gain : float
        Largest stable multiplier on the gains (relative gain G for a P
        controller) at the identified resonance.
    worst_case_gain : float
        Its minimum over the resonance interval.
    """

    stages: tuple[BiquadStage, ...]
    nominal_gain: float
    worst_case_gain: float


@dataclass(frozen=True)
class BiquadDesign:
    """Result of :func:`design_biquad_notch`.

    Attributes
    ----------
    compensator : BiquadCompensator
        The quantised stages to write (unused stages ``off``).
    ideal_frequency_hz : float
        The identified resonance the notch is for, Hz (before quantisation).
    candidates : tuple of BiquadCandidate
        Every quantised setting compared, best first.
    reason : str
        What was chosen and why.
    """

    compensator: BiquadCompensator
    ideal_frequency_hz: float
    candidates: tuple[BiquadCandidate, ...]
    reason: str


def _stage_text(s: BiquadStage) -> str:
    depth = f", {s.gain_db:.1f} dB" if s.type_name == "peak" else ""
    return f"{s.type_name} {s.frequency_hz:g} Hz Q {s.q:.3g}{depth}"


def design_biquad_notch(
    model: TwoMassParams,
    loop: LoopStructure,
    spec: BiquadFilterSpec,
    gains: SpeedGains | None = None,
    resonance_ci_hz: tuple[float, float] | None = None,
    zeta_p: float = 0.5,
    second_mode: tuple[float, float] | None = None,
) -> BiquadDesign:
    """The notch in the drive's biquad family, quantised to its objects, best margins first.

    The ideal stage is :func:`matched_biquad_stage` at the identified resonance
    (as a peak with negative gain, and as a pure notch). Each is quantised to
    the drive's grid: the frequency to the whole steps around it (floor - 1 ..
    ceil + 1: a 1 Hz step is 2.5 % at 40 Hz, so the best step need not be the
    nearest), Q to floor and ceil of its step. Every candidate is evaluated
    with the discrete filter the drive runs (:class:`BiquadCompensator` at
    ``spec.rate_hz``) by the largest stable gain over the resonance interval
    (its worst case, i.e. the worst gain margin; ties: the identified
    resonance), and the best is taken.

    With two or more stages, ``second_mode`` (frequency Hz, damping) gets its
    own matched stage; without one, a widened pair (two stages at the
    interval's quarter points) is compared too and kept only if it is better.

    Raises
    ------
    DesignError
        The resonance is above the filter's Nyquist frequency, or the filter
        rate is not a whole multiple of the speed-loop rate.
    """
    if loop.is_continuous:
        raise DesignError("a biquad notch needs a control period > 0")
    f0 = model.resonance_hz
    shifts = ci_shifts(model, resonance_ci_hz)
    lo, hi = resonance_ci_hz if resonance_ci_hz is not None else (0.9 * f0, 1.1 * f0)
    rate = spec.rate_hz
    res = spec.frequency_resolution_hz

    def stage_options(f: float, zeta_z: float, types: tuple[str, ...]) -> list[BiquadStage]:
        out: list[BiquadStage] = []
        for fq in _steps(f, res, around=1):
            if not 0.0 < fq < 0.5 * rate:
                continue
            for t in types:
                out += _quantised_stages(matched_biquad_stage(fq, zeta_z, zeta_p, rate, t), spec)
        return out

    def compensator(active: tuple[BiquadStage, ...]) -> BiquadCompensator:
        pad = (OFF_STAGE,) * (spec.n_stages - len(active))
        return BiquadCompensator(stages=active + pad, rate_hz=rate)

    def evaluate(active: tuple[BiquadStage, ...]) -> BiquadCandidate:
        table = detuning_table(model, loop, gains, compensator(active), shifts)
        nominal = next(r for r in table.rows if abs(r.shift) < 1e-12)
        return BiquadCandidate(
            active, nominal.max_gain_multiplier, table.worst().max_gain_multiplier
        )

    def rank(c: BiquadCandidate) -> tuple[float, float]:
        return (c.worst_case_gain, c.nominal_gain)

    zeta_z = min(model.zeta_p, 0.5 * zeta_p)
    firsts = stage_options(f0, zeta_z, ("peak", "notch"))
    if not firsts:
        raise DesignError(
            f"no biquad frequency on the drive's {res:g} Hz grid is below the Nyquist frequency "
            f"{0.5 * rate:g} Hz of its torque filter"
        )
    candidates = [evaluate((s,)) for s in firsts]
    best = max(candidates, key=rank)
    extra = ""
    if spec.n_stages >= 2 and second_mode is not None:
        f2, z2 = second_mode
        seconds = stage_options(f2, min(z2, 0.5 * zeta_p), ("peak",))
        pairs = [evaluate((best.stages[0], s)) for s in seconds]
        candidates += pairs
        if pairs:
            best = max(pairs, key=rank)
            extra = f"; second stage for the mode at {f2:.1f} Hz"
    elif spec.n_stages >= 2:
        # Two stages at the interval's quarter points: wider, each as deep.
        f_a, f_b = f0 - 0.25 * (hi - lo), f0 + 0.25 * (hi - lo)
        pa = min(stage_options(f_a, zeta_z, ("peak",)), key=lambda s: abs(s.frequency_hz - f_a))
        pb = min(stage_options(f_b, zeta_z, ("peak",)), key=lambda s: abs(s.frequency_hz - f_b))
        if pa.frequency_hz != pb.frequency_hz:
            wide = evaluate((pa, pb))
            candidates.append(wide)
            if rank(wide) > rank(best):
                best = wide
                extra = "; two stages to widen the notch over the interval"
    candidates.sort(key=rank, reverse=True)
    unit = "x the present gains" if gains is not None else "relative gain G (P controller)"
    reason = (
        f"{' + '.join(_stage_text(s) for s in best.stages)} at {rate:g} Hz (identified "
        f"{f0:.2f} Hz): largest worst-case stable gain {best.worst_case_gain:.3g} ({unit}) "
        f"of {len(candidates)} quantised settings{extra}"
    )
    return BiquadDesign(
        compensator=compensator(best.stages),
        ideal_frequency_hz=f0,
        candidates=tuple(candidates),
        reason=reason,
    )
