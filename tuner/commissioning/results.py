"""What each commissioning step found and did, as frozen dataclasses.

The procedures return these; the printers and the next step read them by attribute.
``as_dict()`` gives the JSON of ``--json`` and of the run file's ``/result/<kind>``
messages (its keys are a contract: scripts and :mod:`tuner.report` read them), and
``from_dict`` reads a result back from a run file, old ones included (a key an older
version did not write becomes NaN or empty).

Field order is key order. A field with ``metadata={"omit_none": True}`` is left out of
the dict when ``None`` (a key only some runs have); one with ``{"internal": True}`` is
never written; one with ``{"array": True}`` (the FRFs, hundreds of numbers each) is
written by ``as_dict()`` (the run file, ``--json-full``) and left out of
``as_dict(full=False)`` (the summary ``--json`` prints).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from identification.twomass import TwoMassParams
from tuner.design.loop import SpeedGains
from tuner.design.metrics import StepMetrics
from tuner.errors import InputError

#: An FRF as the archive stores it: ``{"freq_hz", "re", "im"[, "coherence"]}`` lists.
FrfDict = Mapping[str, Sequence[float]]

_OMIT = {"omit_none": True}
_INTERNAL = {"internal": True}
_ARRAY = {"array": True}


def _plain(value: Any, full: bool) -> Any:
    if isinstance(value, Record):
        return value.as_dict(full=full)
    if hasattr(value, "as_dict"):
        return value.as_dict()
    if isinstance(value, (list, tuple)):
        return [_plain(v, full) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v, full) for k, v in value.items()}
    return value


class Record:
    """Base of the result dataclasses: ``as_dict()`` from the fields, in order."""

    def as_dict(self, *, full: bool = True) -> dict[str, Any]:
        """The result as plain JSON-ready values, keys in field order (see module doc).

        Parameters
        ----------
        full
            With the array fields (FRFs), as the run file stores them; ``False``
            gives the summary of ``--json``, every other key unchanged.
        """
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]
            if f.metadata.get("internal") or (not full and f.metadata.get("array")):
                continue
            value = getattr(self, f.name)
            if value is None and f.metadata.get("omit_none"):
                continue
            out[f.name] = _plain(value, full)
        return out


def _float(data: Mapping[str, Any], key: str) -> float:
    value = data.get(key)
    return math.nan if value is None else float(value)


def _pair(data: Mapping[str, Any], key: str) -> tuple[float, float]:
    value = data.get(key) or (None, None)
    lo, hi = (math.nan if v is None else float(v) for v in value)
    return (lo, hi)


@dataclass(frozen=True)
class Gains(Record):
    """Speed PI gains as the drive holds them (``kp`` N m s/rad, ``ki`` 1/s)."""

    kp: float
    ki: float

    @classmethod
    def of(cls, gains: SpeedGains) -> Gains:
        return cls(kp=gains.kp, ki=gains.ki)


@dataclass(frozen=True)
class Model(Record):
    """Identified two-mass model: inertias (kg m^2), stiffness (N m/rad), damping (N m s/rad)."""

    jm: float
    jl: float
    ks: float
    kv: float

    def params(self) -> TwoMassParams:
        """The model as :class:`identification.twomass.TwoMassParams`."""
        try:
            return TwoMassParams(jm=self.jm, jl=self.jl, ks=self.ks, kv=self.kv)
        except (TypeError, ValueError) as exc:
            raise InputError(f"the identification holds no usable model ({exc})") from exc


@dataclass(frozen=True)
class Mode(Record):
    """One resonance of the measured plant: frequency (Hz), damping ratio, prominence (dB).

    ``gain_db`` is its strength, the peak over the rigid-body response 1/(J s), dB;
    ``designed_for`` marks the mode the two-mass model (and so the compensator) is fitted
    to (see ``IdentifyResult.design_mode``).
    """

    hz: float
    damping: float
    prominence_db: float
    damping_resolved: bool
    gain_db: float = math.nan
    designed_for: bool = False


@dataclass(frozen=True)
class Antiresonance(Record):
    """One antiresonance of the measured plant: frequency (Hz) and damping ratio."""

    hz: float
    damping: float


@dataclass(frozen=True)
class Ringdown(Record):
    """Resonance fitted to a ring-down: frequency (Hz) and damping with 95 % intervals.

    ``deviation`` (relative to the FRF resonance) is there for the torque-pulse
    cross-check of a live identification only.
    """

    hz: float
    hz_ci: tuple[float, float]
    damping: float
    damping_ci: tuple[float, float]
    deviation: float | None = field(default=None, metadata=_OMIT)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Ringdown:
        dev = data.get("deviation")
        return cls(
            hz=_float(data, "hz"),
            hz_ci=_pair(data, "hz_ci"),
            damping=_float(data, "damping"),
            damping_ci=_pair(data, "damping_ci"),
            deviation=None if dev is None else float(dev),
        )


@dataclass(frozen=True)
class Excitation(Record):
    """The excitation a live identification used: kind, amplitude (N m), length (s)."""

    kind: str
    amplitude_nm: float
    duration_s: float


@dataclass(frozen=True)
class Attempt(Record):
    """One excitation attempt of a live identification.

    ``loop_gain`` is the multiplier on the present speed-loop gains it ran at
    (``None``: open loop), ``outcome`` ``"ok"`` or what stopped or spoiled it,
    ``sync_period_s`` the SYNC (capture) period it ran at, s (``None`` in older runs).
    """

    loop_gain: float | None
    outcome: str
    sync_period_s: float | None = None


@dataclass(frozen=True)
class ExperimentLoop(Record):
    """The loop gain an experiment ran at and why (the safe start's decision).

    ``loop_gain``: multiplier on the present speed-loop gains (``None``: open
    loop); ``limit``: the stability limit the probe measured, as the same kind
    of multiplier (``None`` where not measured); ``reason``: one sentence;
    ``attempts``: every excitation tried, in order; ``segments``: how many
    constant-speed segments the excitation was split into (travel window).
    """

    loop_gain: float | None
    limit: float | None
    reason: str
    attempts: tuple[Attempt, ...] = ()
    segments: int = 1


@dataclass(frozen=True, kw_only=True)
class IdentifyResult(Record):
    """Resonance, modes and two-mass model found by ``identify``.

    Frequencies in Hz, times in s, ``*_ci*`` are 95 % intervals. ``node`` and
    ``run`` are filled in once the result belongs to a run; ``lost_cycles``,
    ``excitation`` and ``gains`` are those of a live experiment, ``source`` the
    recorded data of an offline one. ``ringdown`` is written when a ring-down was
    tried (``has_ringdown``), ``null`` when that fit failed. ``resonance_ci_hz`` is
    the final interval: the larger of the fit's own (``fit_resonance_ci_hz``) and
    the Student-t interval of the resonance over ``interval_segments`` segments of
    the record; ``interval_basis`` says which one set it (``"fit"`` or
    ``"segments"``), ``interval_includes`` what it accounts for.
    """

    resonance_hz: float
    resonance_ci_hz: tuple[float, float]
    antiresonance_hz: float
    antiresonance_ci_hz: tuple[float, float]
    damping: float
    damping_ci: tuple[float, float]
    t_osc_s: float
    t_osc_ci_s: tuple[float, float]
    resonance_ratio: float
    coherence: float
    modes: tuple[Mode, ...]
    antiresonances: tuple[Antiresonance, ...]
    model: Model
    j_total: float
    delay_s: float
    feedback: str
    closed_loop: bool
    sample_period_s: float
    samples: int
    frf: FrfDict = field(metadata=_ARRAY)
    model_frf: FrfDict = field(metadata=_ARRAY)
    warnings: tuple[str, ...] = ()
    ringdown: Ringdown | None = None
    node: int | None = None
    run: str | None = None
    lost_cycles: int | None = field(default=None, metadata=_OMIT)
    excitation: Excitation | None = field(default=None, metadata=_OMIT)
    gains: Gains | None = field(default=None, metadata=_OMIT)
    source: str | list[str] | None = field(default=None, metadata=_OMIT)
    experiment: ExperimentLoop | None = field(default=None, metadata=_OMIT)
    design_mode: str = ""
    interval_includes: str = ""
    interval_basis: str = ""
    interval_segments: int = 0
    fit_resonance_ci_hz: tuple[float, float] = (math.nan, math.nan)
    has_ringdown: bool = field(default=False, metadata=_INTERNAL)

    def as_dict(self, *, full: bool = True) -> dict[str, Any]:
        out = super().as_dict(full=full)
        if not self.has_ringdown:
            out.pop("ringdown")
        return out

    @property
    def interval_ci_hz(self) -> tuple[float, float] | None:
        """The resonance's 95 % interval, Hz, or ``None`` where it is not finite."""
        lo, hi = self.resonance_ci_hz
        return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) else None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> IdentifyResult:
        """Read an identify result back from a run file (older files included)."""
        try:
            m = data["model"]
            model = Model(jm=m["jm"], jl=m["jl"], ks=m["ks"], kv=m["kv"])
            resonance_hz = float(data["resonance_hz"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"the identification holds no usable model ({exc})") from exc
        exc_d = data.get("excitation")
        gains = data.get("gains")
        ring = data.get("ringdown")
        return cls(
            resonance_hz=resonance_hz,
            resonance_ci_hz=_pair(data, "resonance_ci_hz"),
            antiresonance_hz=_float(data, "antiresonance_hz"),
            antiresonance_ci_hz=_pair(data, "antiresonance_ci_hz"),
            damping=_float(data, "damping"),
            damping_ci=_pair(data, "damping_ci"),
            t_osc_s=_float(data, "t_osc_s"),
            t_osc_ci_s=_pair(data, "t_osc_ci_s"),
            resonance_ratio=_float(data, "resonance_ratio"),
            coherence=_float(data, "coherence"),
            modes=tuple(
                Mode(
                    hz=_float(x, "hz"),
                    damping=_float(x, "damping"),
                    prominence_db=_float(x, "prominence_db"),
                    damping_resolved=bool(x.get("damping_resolved", False)),
                    gain_db=_float(x, "gain_db"),
                    designed_for=bool(x.get("designed_for", False)),
                )
                for x in data.get("modes", [])
            ),
            antiresonances=tuple(
                Antiresonance(hz=_float(x, "hz"), damping=_float(x, "damping"))
                for x in data.get("antiresonances", [])
            ),
            model=model,
            j_total=_float(data, "j_total"),
            delay_s=_float(data, "delay_s"),
            feedback=str(data.get("feedback", "motor")),
            closed_loop=bool(data.get("closed_loop", False)),
            sample_period_s=_float(data, "sample_period_s"),
            samples=int(data.get("samples", 0)),
            frf=data.get("frf") or {},
            model_frf=data.get("model_frf") or {},
            warnings=tuple(data.get("warnings", ())),
            ringdown=Ringdown.from_dict(ring) if ring else None,
            has_ringdown="ringdown" in data,
            design_mode=str(data.get("design_mode", "")),
            interval_includes=str(data.get("interval_includes", "")),
            interval_basis=str(data.get("interval_basis", "")),
            interval_segments=int(data.get("interval_segments", 0) or 0),
            fit_resonance_ci_hz=_pair(data, "fit_resonance_ci_hz"),
            node=data.get("node"),
            run=data.get("run"),
            lost_cycles=data.get("lost_cycles"),
            excitation=(
                Excitation(
                    kind=str(exc_d.get("kind")),
                    amplitude_nm=_float(exc_d, "amplitude_nm"),
                    duration_s=_float(exc_d, "duration_s"),
                )
                if exc_d
                else None
            ),
            gains=Gains(kp=float(gains["kp"]), ki=float(gains["ki"])) if gains else None,
            source=data.get("source"),
            experiment=_experiment_loop(data.get("experiment")),
        )


def _experiment_loop(data: Any) -> ExperimentLoop | None:
    """An :class:`ExperimentLoop` read back (``None`` for older runs or bad data)."""
    if not isinstance(data, Mapping):
        return None
    try:
        return ExperimentLoop(
            loop_gain=None if data.get("loop_gain") is None else float(data["loop_gain"]),
            limit=None if data.get("limit") is None else float(data["limit"]),
            reason=str(data.get("reason", "")),
            attempts=tuple(
                Attempt(
                    loop_gain=None if a.get("loop_gain") is None else float(a["loop_gain"]),
                    outcome=str(a.get("outcome", "")),
                    sync_period_s=(
                        None if a.get("sync_period_s") is None else float(a["sync_period_s"])
                    ),
                )
                for a in data.get("attempts", [])
            ),
            segments=int(data.get("segments", 1)),
        )
    except (TypeError, ValueError, AttributeError):
        return None


@dataclass(frozen=True)
class ParameterWrite(Record):
    """One parameter ``apply`` writes: logical name, CANopen address, old and new value."""

    name: str
    index: int
    subindex: int
    old: float | None
    new: float


@dataclass(frozen=True)
class DesignCandidate(Record):
    """One row of ``apply``'s comparison: a compensator and the gains it allows."""

    compensator: str
    nominal_gain: float
    worst_case_gain: float
    worst_shift: float
    note: str


@dataclass(frozen=True)
class FilterStage(Record):
    """One parametric biquad stage written to a drive (frequency Hz, gain dB)."""

    type: str
    type_code: int
    frequency_hz: float
    q: float
    gain_db: float


@dataclass(frozen=True)
class GainsOnly(Record):
    """Gains ``apply`` set on a drive without a torque-reference filter.

    ``multiplier`` is the factor on the present Kp and Ki; ``relative_gain`` the
    G of the new gains and ``limit_relative_gain`` the G where the loop with the
    resonance uncompensated turns unstable.
    """

    before: Gains
    after: Gains
    multiplier: float
    relative_gain: float
    limit_relative_gain: float


@dataclass(frozen=True, kw_only=True)
class ApplyResult(Record):
    """The compensator ``apply`` designed and what it wrote (or would write).

    ``fir_delay_s`` (s) and ``fir_delay_samples`` are those of an FIR, ``notch`` the
    K1..K5 of a notch; ``design_interval_hz`` the resonance interval the design holds
    over; ``compensator_frf`` the compensator's response for the report.
    ``filter_stages`` and ``filter_rate_hz`` (Hz) are the biquad stages written to a
    drive with parametric filters; ``gains_only`` the gains set on a drive without a
    torque-reference filter (keys present only for such drives).
    """

    node: int
    run: str
    identification: str | None
    compensator: str
    fir_delay_s: float | None
    fir_delay_samples: float | None
    notch: Mapping[str, float] | None
    writes: tuple[ParameterWrite, ...]
    stored: bool
    dry_run: bool
    reason: str
    design_interval_hz: tuple[float, float]
    robust_fir: bool
    comparison: tuple[DesignCandidate, ...]
    compensator_frf: FrfDict = field(metadata=_ARRAY)
    filter_stages: tuple[FilterStage, ...] | None = field(default=None, metadata=_OMIT)
    filter_rate_hz: float | None = field(default=None, metadata=_OMIT)
    gains_only: GainsOnly | None = field(default=None, metadata=_OMIT)

    @property
    def written_names(self) -> list[str]:
        """Logical names of the parameters written, in order."""
        return [w.name for w in self.writes]

    @staticmethod
    def written_names_of(data: Mapping[str, Any]) -> list[str]:
        """:attr:`written_names` of an apply result read from a run file."""
        return [str(w["name"]) for w in data.get("writes", [])]


@dataclass(frozen=True)
class RevertResult(Record):
    """What ``apply --revert`` restored: the apply run it undid and the values by name."""

    node: int
    run: str
    reverted: str
    restored: Mapping[str, float]


@dataclass(frozen=True)
class GainPoint(Record):
    """Speed-loop gains with what they give: relative gain G, bandwidths (Hz)."""

    kp: float
    ki: float
    relative_gain: float
    bandwidth_hz: float
    crossover_hz: float


@dataclass(frozen=True)
class RaiseGainResult(Record):
    """What the gain step of ``tune`` did: gains before and after, the multiplier found.

    ``multiplier`` is the largest factor on the present Kp and Ki (together) that
    keeps the margins, with headroom, over the design interval. ``action`` is
    ``raised``, ``lowered`` (the present gains missed the margins or the drift
    allowance) or ``kept``; ``reason`` says why in words; ``bandwidth_change`` is
    the relative change of the closed-loop bandwidth (-0.2 = 20 % lower);
    ``writes`` are the parameters written, in bus order.
    """

    before: GainPoint
    after: GainPoint
    multiplier: float
    raised: bool
    stored: bool
    action: str = "kept"
    reason: str = ""
    bandwidth_change: float = 0.0
    writes: tuple[ParameterWrite, ...] = ()

    @property
    def lowered(self) -> bool:
        """True when the gains were lowered to meet the margins."""
        return self.action == "lowered"

    @staticmethod
    def written_names_of(data: Mapping[str, Any]) -> list[str]:
        """Logical names of the gains a gain step wrote, from a run file's result."""
        return [str(w["name"]) for w in data.get("writes", [])]


@dataclass(frozen=True)
class Margins(Record):
    """Gain margin (dB) and phase margin (deg) with their frequencies (Hz)."""

    gain_margin_db: float
    gain_margin_hz: float
    phase_margin_deg: float
    phase_margin_hz: float

    @classmethod
    def of(cls, m: Any) -> Margins:
        """From a :class:`tuner.design.margins` result (``gm_freq_hz``, ``pm_freq_hz``)."""
        return cls(
            gain_margin_db=m.gain_margin_db,
            gain_margin_hz=m.gm_freq_hz,
            phase_margin_deg=m.phase_margin_deg,
            phase_margin_hz=m.pm_freq_hz,
        )


@dataclass(frozen=True)
class MarginStd(Record):
    """Standard deviations of measured margins: gain margin in dB, phase margin in deg."""

    gain_margin_db: float
    phase_margin_deg: float


@dataclass(frozen=True)
class VerifyChecks(Record):
    """Which of ``verify``'s pass criteria held.

    ``gain_margin`` and ``phase_margin`` need the model's and the measured margin
    (the measured one only where it was not measured and ``--model-only``);
    ``closed_loop_stable`` is the model's closed loop at the present gains;
    ``drift`` that the margins hold for resonance drift of at least ``--min-drift``
    either way.
    """

    gain_margin: bool
    phase_margin: bool
    model_agreement: bool
    residual_oscillation: bool
    closed_loop_stable: bool = True
    drift: bool = True

    @property
    def failed(self) -> list[str]:
        """Names of the criteria that did not hold."""
        return [k for k, ok in self.as_dict().items() if not ok]


@dataclass(frozen=True)
class Drift(Record):
    """Resonance drift the loop tolerates at the present gains (shifts as fractions).

    ``stable`` and ``margins`` are (lo, hi) relative shifts of the real resonance
    from the identified one over which the model loop stays stable / keeps the
    margins (``nan`` when the identified plant itself misses them); ``limit`` the
    largest shift searched (an edge at +-limit means "at least"); ``min_drift`` the
    drift the margins must cover either way to pass.
    """

    stable: tuple[float, float]
    margins: tuple[float, float]
    min_gm_db: float
    min_pm_deg: float
    limit: float
    min_drift: float


@dataclass(frozen=True)
class StableGain(Record):
    """Largest stable relative gain G without and with the compensator."""

    uncompensated: float
    compensated: float


@dataclass(frozen=True)
class DetuningRow(Record):
    """The loop with the resonance moved by ``shift`` (fraction): stable gains."""

    shift: float
    resonance_hz: float
    max_stable_gain: float
    max_relative_gain: float
    stable: bool


@dataclass(frozen=True)
class VerifyLimits(Record):
    """The pass limits a verify ran with (dB, deg, fraction)."""

    min_gm_db: float
    min_pm_deg: float
    max_model_mismatch_db: float
    max_residual: float
    min_drift: float = math.nan


@dataclass(frozen=True, kw_only=True)
class VerifyResult(Record):
    """What ``verify`` measured and concluded.

    Model margins at the top level, ``measured`` from the injected open loop,
    ``model_as_measured`` the model seen the way the host sees the drive; the
    FRFs are there for the report. ``identification`` is the identify run the
    model came from. ``drift`` is the resonance drift the loop tolerates,
    ``model_only`` whether margins that were not measured were taken from the model
    alone (``--model-only``), ``reasons`` one sentence for every failed check.
    ``model_mismatch_tolerance_db`` is the gain-margin disagreement accepted between
    model and measurement, dB: ``--max-model-mismatch`` combined with the measured
    margin's own 95 % scatter (at most 3x the allowed error).
    """

    node: int
    run: str
    identification: str | None
    passed: bool
    checks: VerifyChecks
    compensator: str
    gain_margin_db: float
    gain_margin_hz: float
    phase_margin_deg: float
    phase_margin_hz: float
    measured: Margins
    model_as_measured: Margins
    resolution_limited: bool
    speed_quantum_rad_s: float | None
    warnings: tuple[str, ...]
    max_stable_gain: StableGain
    gain_multiplier: float
    relative_gain: float
    gains: Gains
    bandwidth_hz: float
    crossover_hz: float
    detuning: tuple[DetuningRow, ...]
    step: StepMetrics
    load_step: StepMetrics | None
    limits: VerifyLimits
    lost_cycles: int
    open_loop: FrfDict = field(metadata=_ARRAY)
    model_open_loop: FrfDict = field(metadata=_ARRAY)
    model_open_loop_uncompensated: FrfDict = field(metadata=_ARRAY)
    drift: Drift | None = None
    model_only: bool = False
    reasons: tuple[str, ...] = ()
    model_mismatch_tolerance_db: float = math.nan
    measured_std: MarginStd | None = None


@dataclass(frozen=True, kw_only=True)
class TuneResult(Record):
    """The steps of one ``tune`` run (``raise_gain`` only with ``--raise-gain``)."""

    identify: IdentifyResult
    apply: ApplyResult
    raise_gain: RaiseGainResult | None = field(default=None, metadata=_OMIT)
    verify: VerifyResult
