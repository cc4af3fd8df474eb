"""The commissioning procedures: identify, apply, verify, tune, over one drive.

Each procedure takes a connected :class:`drivers.cia402.Drive` and an open
:class:`tuner.archive.RunWriter`, moves the axis only inside
``drive.experiment(...)`` (which ends in quick stop and disable however it is
left), writes what it measured and decided into the run, and returns a
JSON-ready result whose keys the CLI prints (``--json``) and the report reads.

What the host knows of the axis it learns over the bus: the identified model
comes from the excitation experiment, the loop structure from the drive's
profile and read-only objects.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from drivers.capture import Capture
from drivers.cia402 import Drive
from drivers.errors import ProfileError
from drivers.experiment import SafetyLimits
from drivers.profile import COMPENSATOR_PARAMETERS
from identification import excitation as exc_mod
from identification.errors import IdentificationError
from identification.resonance import fit_ringdown
from identification.twomass import TwoMassParams
from tuner import analysis
from tuner.archive import RunWriter
from tuner.compensators import (
    FirCompensator,
    NoCompensator,
    NotchCompensator,
    choose_compensator,
)
from tuner.errors import DesignError, InputError, TuningError
from tuner.gains import largest_gain_multiplier
from tuner.loop import Compensator, LoopStructure, SpeedGains
from tuner.margins import (
    bandwidth,
    detuning_table,
    margins,
    max_relative_gain_p,
    max_stable_gain_multiplier,
)
from tuner.metrics import step_metrics

Progress = Callable[[str, int, int], None]
ExcitationKind = Literal["prbs", "chirp", "multisine", "step"]

COMPENSATOR_CODES = {"none": 0, "fir": 1, "notch": 2}
DETUNING_SHIFTS = tuple(round(x, 2) for x in np.arange(-0.25, 0.2501, 0.05))
# Parameters snapshotted before and after every command (where the profile has them).
SNAPSHOT_NAMES = (
    "speed_kp",
    "speed_ki",
    *COMPENSATOR_PARAMETERS,
    "feedback_side",
    "cycle_period_s",
    "max_torque_nm",
)


# --- options ---------------------------------------------------------------------------


@dataclass(frozen=True)
class IdentifyOptions:
    """How to excite the axis.

    Attributes
    ----------
    excitation : {"prbs", "chirp", "multisine", "step"}
        Signal injected as torque offset (or target torque with ``open_loop``).
    amplitude_nm : float or None
        Excitation amplitude, N m (default 5 % of the rated torque).
    duration_s : float
        Length of the excitation, s.
    band_hz : (float, float) or None
        Band searched for the resonance (and of chirp/multisine), Hz.
    speed_rad_s : float
        Constant speed held during a closed-loop experiment, rad/s; chosen so
        that speed plus excitation response does not cross zero.
    loop_gain : float or None
        Multiplier (<= 1) on the speed-loop gains during the experiment;
        the present gains are restored afterwards.
    open_loop : bool
        Cyclic synchronous torque instead of velocity mode.
    limits : SafetyLimits
        Torque clamp, speed and travel windows.
    seed : int
        Seed of the PRBS.
    """

    excitation: ExcitationKind = "prbs"
    amplitude_nm: float | None = None
    duration_s: float = 4.0
    band_hz: tuple[float, float] | None = None
    speed_rad_s: float = 5.0
    loop_gain: float | None = None
    open_loop: bool = False
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    seed: int = 1


@dataclass(frozen=True)
class VerifyOptions:
    """Pass criteria and test signals of ``verify``.

    Attributes
    ----------
    min_gm_db, min_pm_deg : float
        Smallest gain margin (dB) and phase margin (deg) that pass.
    max_model_mismatch_db : float
        Largest difference between measured and model gain margin, dB.
    max_residual : float
        Largest residual oscillation at f_osc after the speed step, relative to the step.
    step_rad_s : float
        Speed reference step, rad/s (the paper's 100 r/min is 10.5 rad/s).
    load_step_nm : float or None
        Load torque step where the drive has a load-torque input (default 10 % rated), N m.
    allow_none : bool
        Verify even when no compensator is active in the drive.
    """

    min_gm_db: float = 8.0
    min_pm_deg: float = 45.0
    max_model_mismatch_db: float = 2.0
    max_residual: float = 0.02
    step_rad_s: float = 10.5
    load_step_nm: float | None = None
    allow_none: bool = False
    identify: IdentifyOptions = field(default_factory=IdentifyOptions)


# --- helpers ---------------------------------------------------------------------------


def snapshot(drive: Drive) -> dict[str, float]:
    """The drive's tuning parameters by logical name (those its profile has)."""
    names = [name for name in SNAPSHOT_NAMES if drive.has(name)]
    return {name: float(value) for name, value in drive.read_many(names).items()}


def identity_dict(drive: Drive) -> dict[str, Any]:
    """The drive's identity as plain values, with node and profile."""
    return {**drive.identity.to_dict(), "node": drive.node_id, "profile": drive.profile.name}


def present_gains(drive: Drive) -> SpeedGains:
    """The speed-loop gains the drive runs with now."""
    if not (drive.has("speed_kp") and drive.has("speed_ki")):
        raise ProfileError(
            f"profile {drive.profile.name!r} has no speed-loop gain objects (speed_kp, speed_ki)"
        )
    kp = drive.read("speed_kp")
    ki = drive.read("speed_ki")
    if kp <= 0.0:
        raise InputError(f"the drive's speed-loop Kp is {kp:g}: enable a working speed loop first")
    return SpeedGains(kp=kp, ki=ki)


def feedback_side(drive: Drive) -> Literal["motor", "load"]:
    """Which speed the drive's sensor measures (motor unless the drive says load)."""
    if drive.has("feedback_side"):
        return "load" if round(drive.read("feedback_side")) == 1 else "motor"
    return "motor"


def loop_structure(drive: Drive) -> LoopStructure:
    """The tuner's loop structure from the drive's profile and read-only objects."""
    return LoopStructure.from_drive(drive.loop_structure, feedback_side(drive))


def _ramp_hold(n_settle: int, n_total: int, speed_rad_s: float) -> np.ndarray:
    """Target speed: a ramp over the first half of the settle time, then constant."""
    n_ramp = max(1, n_settle // 2)
    target = np.full(n_total, speed_rad_s)
    target[:n_ramp] = np.linspace(0.0, speed_rad_s, n_ramp, endpoint=False)
    return target


def make_excitation(
    opts: IdentifyOptions, sample_period_s: float, amplitude_nm: float
) -> np.ndarray:
    """Samples of the requested excitation, N m, one per SYNC period."""
    nyquist_hz = 0.5 / sample_period_s
    band = opts.band_hz or (5.0, 0.9 * nyquist_hz)
    if opts.excitation == "prbs":
        sig = exc_mod.prbs(
            amplitude_nm, sample_period_s, duration_s=opts.duration_s, seed=opts.seed
        )
    elif opts.excitation == "chirp":
        sig = exc_mod.log_chirp(amplitude_nm, sample_period_s, opts.duration_s, band[0], band[1])
    elif opts.excitation == "multisine":
        sig = exc_mod.multisine(
            amplitude_nm, sample_period_s, duration_s=opts.duration_s, band_hz=band
        )
    elif opts.excitation == "step":
        sig = exc_mod.step(amplitude_nm, sample_period_s, opts.duration_s)
    else:
        raise InputError(f"unknown excitation {opts.excitation!r}")
    return np.asarray(sig.samples, dtype=float)


def capture_arrays(capture: Capture) -> dict[str, np.ndarray]:
    """The per-sample arrays of a capture (its scalars go into the capture's meta)."""
    return {k: v for k, v in capture.to_dict().items() if isinstance(v, np.ndarray)}


def _progress_cb(progress: Progress | None, label: str) -> Callable[[int, int], None] | None:
    if progress is None:
        return None
    return lambda done, total: progress(label, done, total)


# --- identify --------------------------------------------------------------------------


def run_identify(
    drive: Drive, run: RunWriter, opts: IdentifyOptions, progress: Progress | None = None
) -> dict[str, Any]:
    """Excite the axis, capture, and identify the resonance and the two-mass model."""
    period = drive.sample_period_s
    rated = drive.rated_torque_nm
    amplitude = opts.amplitude_nm if opts.amplitude_nm is not None else 0.05 * rated
    limit = opts.limits.torque_nm if opts.limits.torque_nm is not None else 0.1 * rated
    if amplitude <= 0.0:
        raise InputError(f"--amplitude must be positive, got {amplitude:g} N m")
    if amplitude > limit:
        raise InputError(
            f"--amplitude {amplitude:g} N m exceeds the torque limit of the experiment "
            f"({limit:g} N m)"
        )
    feedback = feedback_side(drive)
    loop = loop_structure(drive)
    # Identified with the drive as it runs: an active compensator is part of the loop model.
    active = active_compensator(drive, loop)
    signal = make_excitation(opts, period, amplitude)
    gains = present_gains(drive) if not opts.open_loop else None
    run.write_parameters("before", snapshot(drive))

    restore: dict[str, float] = {}
    if opts.loop_gain is not None and gains is not None:
        if not 0.0 < opts.loop_gain <= 1.0:
            raise InputError(f"--loop-gain must be in (0, 1], got {opts.loop_gain:g}")
        restore = {"speed_kp": gains.kp, "speed_ki": gains.ki}
        gains = gains.scaled(opts.loop_gain)
        drive.write_many({"speed_kp": gains.kp, "speed_ki": gains.ki})
    try:
        n_settle = round(0.3 / period)
        injected = np.concatenate([np.zeros(n_settle), signal])
        with drive.experiment("torque" if opts.open_loop else "velocity", opts.limits) as ex:
            if opts.open_loop:
                capture = ex.run(
                    target_torque_nm=injected, progress=_progress_cb(progress, "identify")
                )
            else:
                target = _ramp_hold(n_settle, injected.size, opts.speed_rad_s)
                capture = ex.run(
                    target_velocity_rad_s=target,
                    torque_offset_nm=injected,
                    progress=_progress_cb(progress, "identify"),
                )
    finally:
        if restore:
            drive.write_many(restore)
    run.write_capture(
        "identify",
        capture_arrays(capture),
        period,
        meta=analysis.loop_meta(
            excitation=opts.excitation,
            amplitude_nm=amplitude,
            open_loop=opts.open_loop,
            settle_samples=n_settle,
            feedback=feedback,
            gains=gains,
            loop=loop,
            compensator=active,
        ),
    )
    result = analysis.identify_records(
        [capture],
        skip=n_settle,
        feedback=feedback,
        band_hz=opts.band_hz,
        open_loop=opts.open_loop,
        excitation=opts.excitation,
        gains=gains,
        loop=loop,
        compensator=active,
    )
    if not opts.open_loop and opts.excitation != "step":
        result["ringdown"] = _ringdown_check(drive, run, opts, result, limit)
    result["node"] = drive.node_id
    result["run"] = run.name
    result["lost_cycles"] = int(capture.lost_count)
    result["excitation"] = {
        "kind": opts.excitation,
        "amplitude_nm": amplitude,
        "duration_s": opts.duration_s,
    }
    if gains is not None:
        result["gains"] = {"kp": gains.kp, "ki": gains.ki}
    run.write_result("identify", result)
    run.write_parameters("after", snapshot(drive))
    return result


#: Ring-down and FRF resonances further apart than this raise a warning.
RINGDOWN_TOLERANCE = 0.03


def _ringdown_check(
    drive: Drive,
    run: RunWriter,
    opts: IdentifyOptions,
    result: dict[str, Any],
    torque_nm: float,
) -> dict[str, Any] | None:
    """Cross-check the FRF resonance with the ring-down after a torque pulse.

    The pulse lasts half an identified period (the width that excites the mode
    most) at the experiment's torque limit, in cyclic synchronous torque: with
    the speed loop closed the ring-down would show the loop's poles, not the
    plant's. Afterwards the axis coasts at the small speed the pulse gave it.
    """
    period = drive.sample_period_s
    f_hz = float(result["resonance_hz"])
    width = max(1, round(0.5 / (f_hz * period)))
    n_lead, n_tail = round(0.1 / period), round(0.5 / period)
    pulse = np.zeros(n_lead + width + n_tail)
    pulse[n_lead : n_lead + width] = torque_nm
    with drive.experiment("torque", opts.limits) as ex:
        cap = ex.run(target_torque_nm=pulse)
    run.write_capture(
        "ringdown",
        capture_arrays(cap),
        period,
        meta={"pulse_index": n_lead, "pulse_samples": width},
    )
    warnings: list[str] = result.setdefault("warnings", [])
    try:
        ring = fit_ringdown(
            cap.speed_rad_s,
            period,
            start_index=n_lead + width,
            band_hz=(0.7 * f_hz, min(1.3 * f_hz, 0.45 / period)),
        )
    except IdentificationError as exc:
        warnings.append(f"no ring-down cross-check: {exc}")
        return None
    deviation = ring.frequency_hz / f_hz - 1.0
    if abs(deviation) > RINGDOWN_TOLERANCE:
        warnings.append(
            f"the ring-down after a torque pulse rings at {ring.frequency_hz:.1f} Hz, "
            f"{deviation:+.1%} from the {f_hz:.1f} Hz of the frequency response"
        )
    return {
        "hz": ring.frequency_hz,
        "hz_ci": list(ring.frequency_ci_hz),
        "damping": ring.zeta,
        "damping_ci": list(ring.zeta_ci),
        "deviation": deviation,
    }


# --- apply -----------------------------------------------------------------------------


def compensator_writes(comp: Compensator) -> dict[str, float]:
    """Logical parameter values that put ``comp`` into the drive (type written last)."""
    if isinstance(comp, FirCompensator):
        return {
            "fir_delay_s": comp.delay_s,
            "fir_w0": comp.w0,
            "fir_w1": comp.w1,
            "compensator_type": COMPENSATOR_CODES["fir"],
        }
    if isinstance(comp, NotchCompensator):
        k1, k2, k3, k4, k5 = comp.coefficients
        return {
            "notch_k1": k1,
            "notch_k2": k2,
            "notch_k3": k3,
            "notch_k4": k4,
            "notch_k5": k5,
            "compensator_type": COMPENSATOR_CODES["notch"],
        }
    return {"compensator_type": COMPENSATOR_CODES["none"]}


def model_from_result(ident: Mapping[str, Any]) -> TwoMassParams:
    """The identified two-mass model stored in an identify result."""
    try:
        m = ident["model"]
        return TwoMassParams(jm=m["jm"], jl=m["jl"], ks=m["ks"], kv=m["kv"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"the identification holds no usable model ({exc})") from exc


def _ci(ident: Mapping[str, Any]) -> tuple[float, float] | None:
    ci = ident.get("resonance_ci_hz")
    if ci and all(isinstance(x, (int, float)) and math.isfinite(x) for x in ci):
        return (float(ci[0]), float(ci[1]))
    return None


#: How far the real resonance may move from the identified one in service (load,
#: position, temperature, wear), as a fraction; the design must hold over it.
DEFAULT_ALLOWANCE = 0.05


def design_interval(ident: Mapping[str, Any], allowance: float) -> tuple[float, float]:
    """The resonance interval a design must hold over, Hz.

    The identification's 95 % interval is only the measurement's uncertainty
    (often +-0.3 %); a compensator placed on it alone falls off its stability
    cliff when the resonance moves a few per cent in service. So the interval
    is widened to at least +-``allowance`` around the identified resonance.
    """
    f = float(ident["resonance_hz"])
    lo, hi = _ci(ident) or (f, f)
    return (min(lo, f * (1.0 - allowance)), max(hi, f * (1.0 + allowance)))


def _same(old: float, new: float) -> bool:
    # REAL32 objects keep about 7 digits.
    return math.isclose(old, new, rel_tol=2e-6, abs_tol=1e-9)


def write_parameters(drive: Drive, values: Mapping[str, float]) -> list[str]:
    """Write and read back parameters in order; raise on a mismatch."""
    done = []
    for name, value in values.items():
        drive.write(name, value)
        back = drive.read(name)
        if not _same(back, float(value)):
            raise TuningError(f"{name}: wrote {value:.9g}, drive reads back {back:.9g}")
        done.append(name)
    return done


def run_apply(
    drive: Drive,
    run: RunWriter,
    ident: Mapping[str, Any],
    *,
    mode: str = "auto",
    store: bool = False,
    dry_run: bool = False,
    notch_zeta_p: float = 0.5,
    allowance: float = DEFAULT_ALLOWANCE,
    robust_fir: bool = True,
) -> dict[str, Any]:
    """Design the compensator for the identified model and write it into the drive.

    ``auto`` compares none, FIR and notch by the largest speed-loop gain that keeps
    8 dB / 45 deg over the whole design interval (:func:`design_interval`): a bare
    stability limit says nothing of how well the resonance is damped below it.
    ``robust_fir`` biases the FIR delay to the safe side of its stability cliff.
    """
    model = model_from_result(ident)
    loop = loop_structure(drive)
    gains = present_gains(drive)
    interval = design_interval(ident, allowance)
    choice = choose_compensator(
        mode,  # type: ignore[arg-type]  # click restricts it to the four modes
        model,
        loop,
        gains,
        interval,
        notch_zeta_p=notch_zeta_p,
        robust_fir=robust_fir,
        criterion="tuned_gain",
    )
    comp = choice.compensator
    wanted = compensator_writes(comp)
    missing = [name for name in wanted if not drive.has(name)]
    if missing:
        raise ProfileError(
            f"profile {drive.profile.name!r} lacks the objects to write a {comp.kind} "
            f"compensator: {', '.join(missing)}"
        )
    backup = snapshot(drive)
    run.write_parameters("backup", backup)
    # Switch the stage off while its coefficients change, so no half-written filter runs.
    order = {
        "compensator_type": 0.0,
        **{k: v for k, v in wanted.items() if k != "compensator_type"},
    }
    order["compensator_type"] = float(wanted["compensator_type"])
    writes = []
    for name, new in wanted.items():
        param = drive.profile.parameter(name)
        writes.append(
            {
                "name": name,
                "index": param.index,
                "subindex": param.subindex,
                "old": backup.get(name),
                "new": float(new),
            }
        )
    result: dict[str, Any] = {
        "node": drive.node_id,
        "run": run.name,
        "identification": ident.get("run"),
        "compensator": comp.kind,
        "fir_delay_s": comp.delay_s if isinstance(comp, FirCompensator) else None,
        "fir_delay_samples": comp.delay_samples if isinstance(comp, FirCompensator) else None,
        "notch": (
            dict(zip(("K1", "K2", "K3", "K4", "K5"), comp.coefficients, strict=True))
            if isinstance(comp, NotchCompensator)
            else None
        ),
        "writes": writes,
        "stored": False,
        "dry_run": dry_run,
        "reason": choice.reason,
        "design_interval_hz": list(interval),
        "robust_fir": robust_fir,
        "comparison": [
            {
                "compensator": r.kind,
                "nominal_gain": r.nominal_gain,
                "worst_case_gain": r.worst_case_gain,
                "worst_shift": r.worst_case_shift,
                "note": r.note,
            }
            for r in choice.table
        ],
        "compensator_frf": analysis.compensator_frf(comp, model, loop),
    }
    if dry_run:
        run.write_result("apply", result)
        return result
    try:
        write_parameters(drive, order)
        if store:
            drive.store_parameters()
            result["stored"] = True
    except BaseException:
        # Any failure (a refused write, a read-back mismatch, Ctrl-C) restores the backup.
        restore_parameters(drive, backup, list(wanted))
        raise
    run.write_parameters("after", snapshot(drive))
    run.write_result("apply", result)
    return result


def restore_parameters(drive: Drive, backup: Mapping[str, float], names: list[str]) -> None:
    """Write the backed-up values of ``names`` back, the compensator type last."""
    values = {n: backup[n] for n in names if n in backup and n != "compensator_type"}
    if drive.has("compensator_type"):
        drive.write("compensator_type", 0)
        if "compensator_type" in backup:
            values["compensator_type"] = backup["compensator_type"]
    for name, value in values.items():
        drive.write(name, value)


def run_revert(drive: Drive, run: RunWriter, apply_run: Any) -> dict[str, Any]:
    """Restore the parameters backed up by an earlier apply run."""
    backup = apply_run.parameters.get("backup")
    if not backup:
        raise InputError(f"run {apply_run.name} holds no parameter backup")
    apply_result = apply_run.results.get("apply", {})
    names = [w["name"] for w in apply_result.get("writes", [])] or list(backup)
    run.write_parameters("before", snapshot(drive))
    restore_parameters(drive, backup, names)
    after = snapshot(drive)
    run.write_parameters("after", after)
    result = {
        "node": drive.node_id,
        "run": run.name,
        "reverted": apply_run.name,
        "restored": {n: backup[n] for n in names if n in backup},
    }
    run.write_result("revert", result)
    return result


# --- verify ----------------------------------------------------------------------------


def active_compensator(drive: Drive, loop: LoopStructure) -> Compensator:
    """The compensator the drive runs now, rebuilt from its parameters."""
    if not drive.has("compensator_type"):
        return NoCompensator()
    code = round(drive.read("compensator_type"))
    period = loop.control_period_s
    if code == COMPENSATOR_CODES["fir"]:
        delay_s = drive.read("fir_delay_s")
        samples = delay_s / period
        if loop.fir_realisation == "round":
            samples = float(round(samples))
        elif loop.fir_realisation == "truncate":
            samples = float(math.floor(samples))
        return FirCompensator(
            delay_s=delay_s,
            delay_samples=samples,
            sample_period_s=period,
            w0=drive.read("fir_w0"),
            w1=drive.read("fir_w1"),
            realisation=loop.fir_realisation,
        )
    if code == COMPENSATOR_CODES["notch"]:
        k = [drive.read(f"notch_k{i}") for i in range(1, 6)]
        return NotchCompensator(
            k1=k[0],
            k2=k[1],
            k3=k[2],
            k4=k[3],
            k5=k[4],
            frequency_hz=math.nan,
            zeta_z=math.nan,
            zeta_p=math.nan,
            sample_period_s=period,
        )
    if code == 0:
        return NoCompensator()
    raise DesignError(f"the drive runs compensator type {code}, which servotune cannot analyse")


def run_verify(
    drive: Drive,
    run: RunWriter,
    ident: Mapping[str, Any],
    opts: VerifyOptions,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Measure the loop with the compensator in and check the margins."""
    model = model_from_result(ident)
    loop = loop_structure(drive)
    gains = present_gains(drive)
    comp = active_compensator(drive, loop)
    if isinstance(comp, NoCompensator) and not opts.allow_none:
        raise InputError(
            f"node {drive.node_id} runs no compensator: run `servotune apply` first "
            "(or verify --allow-none)"
        )
    run.write_parameters("before", snapshot(drive))
    period = drive.sample_period_s
    rated = drive.rated_torque_nm
    iopts = opts.identify
    # The loop is known stable here: excite at the experiment's torque limit, for the
    # best resolution of the loop near its phase crossing.
    limit = iopts.limits.torque_nm if iopts.limits.torque_nm is not None else 0.1 * rated
    amplitude = iopts.amplitude_nm if iopts.amplitude_nm is not None else limit
    signal = make_excitation(replace(iopts, excitation="prbs"), period, amplitude)
    n_settle = round(0.3 / period)
    injected = np.concatenate([np.zeros(n_settle), signal])
    speed = iopts.speed_rad_s
    # A compensator keeps the loop from exciting the mode but adds no damping to it:
    # start each step only after a ring-down of the plant's own decay time has passed.
    decay_s = 1.0 / max(model.zeta_p * model.omega_p_rad_s, 1e-3)
    i_step = round(max(0.1, 4.0 * decay_s) / period)
    n_step = i_step + round(0.5 / period)
    load_step = opts.load_step_nm if opts.load_step_nm is not None else 0.1 * rated
    has_load = drive.profile.signals.get("load_torque") is not None
    reference = np.full(n_step, speed)
    reference[i_step:] = speed + opts.step_rad_s
    with drive.experiment("velocity", iopts.limits) as ex:
        step_capture = ex.run(
            target_velocity_rad_s=reference, progress=_progress_cb(progress, "speed step")
        )
        load_capture: Capture | None = None
        if has_load:
            load = np.zeros(n_step)
            load[i_step:] = load_step
            load_capture = ex.run(
                target_velocity_rad_s=speed + opts.step_rad_s,
                load_torque_nm=load,
                progress=_progress_cb(progress, "load step"),
            )
        loop_capture = ex.run(
            target_velocity_rad_s=_ramp_hold(n_settle, injected.size, speed),
            torque_offset_nm=injected,
            progress=_progress_cb(progress, "open loop"),
        )
    run.write_capture(
        "open_loop", capture_arrays(loop_capture), period, meta={"settle_samples": n_settle}
    )
    step_arrays = capture_arrays(step_capture)
    step_arrays["speed_reference_rad_s"] = reference
    run.write_capture("step", step_arrays, period, meta={"step_index": i_step})
    if load_capture is not None:
        run.write_capture(
            "load_step",
            capture_arrays(load_capture),
            period,
            meta={"step_index": i_step, "load_step_nm": load_step},
        )

    measured = analysis.measured_open_loop(loop_capture, skip=n_settle)
    predicted = analysis.model_agreement(model, loop, gains, comp, measured, period)
    model_m = margins(model, loop, gains, comp)
    k_max = max_stable_gain_multiplier(model, loop, gains, comp)
    g_none = max_relative_gain_p(model, loop, NoCompensator())
    g_comp = max_relative_gain_p(model, loop, comp)
    table = detuning_table(model, loop, gains, comp, DETUNING_SHIFTS)
    bw = bandwidth(model, loop, gains, comp)
    f_osc = model.resonance_hz
    step = step_metrics(step_capture.speed_rad_s, period, i_step, opts.step_rad_s, f_osc)
    load_metrics = None
    if load_capture is not None:
        load_metrics = step_metrics(load_capture.speed_rad_s, period, i_step, load_step, f_osc)

    # A speed sensor coarser than the loop's response near the phase crossing makes
    # the measured margin read low: that is the sensor's limit, not a model error.
    agree = analysis.margins_agree(
        predicted["gain_margin_db"], measured["gain_margin_db"], opts.max_model_mismatch_db
    )
    warnings: list[str] = []
    quantum = analysis.speed_quantum(loop_capture.speed_rad_s[n_settle:])
    f_gm = predicted["gain_margin_hz"]
    resolution_limited = False
    if not agree and quantum is not None and math.isfinite(f_gm):
        near = analysis.band_rms(
            loop_capture.speed_rad_s[n_settle:], period, (0.8 * f_gm, min(1.2 * f_gm, 0.5 / period))
        )
        resolution_limited = measured["gain_margin_db"] < predicted["gain_margin_db"] and (
            near < 2.0 * quantum
        )
        if resolution_limited:
            agree = True
            warnings.append(
                f"the measured gain margin ({measured['gain_margin_db']:.1f} dB) is limited by "
                f"the speed sensor's resolution: {near:.3f} rad/s RMS of response near "
                f"{f_gm:.0f} Hz against a {quantum:.3f} rad/s step; the model predicts "
                f"{predicted['gain_margin_db']:.1f} dB as measured"
            )
    checks = {
        "gain_margin": model_m.gain_margin_db >= opts.min_gm_db
        and measured["gain_margin_db"] >= opts.min_gm_db,
        "phase_margin": model_m.phase_margin_deg >= opts.min_pm_deg
        and measured["phase_margin_deg"] >= opts.min_pm_deg,
        "model_agreement": agree,
        "residual_oscillation": step.residual_oscillation <= opts.max_residual,
    }
    result: dict[str, Any] = {
        "node": drive.node_id,
        "run": run.name,
        "identification": ident.get("run"),
        "passed": all(checks.values()),
        "checks": checks,
        "compensator": comp.kind,
        "gain_margin_db": model_m.gain_margin_db,
        "gain_margin_hz": model_m.gm_freq_hz,
        "phase_margin_deg": model_m.phase_margin_deg,
        "phase_margin_hz": model_m.pm_freq_hz,
        "measured": {
            k: measured[k]
            for k in ("gain_margin_db", "gain_margin_hz", "phase_margin_deg", "phase_margin_hz")
        },
        "model_as_measured": predicted,
        "resolution_limited": resolution_limited,
        "speed_quantum_rad_s": quantum,
        "warnings": warnings,
        "max_stable_gain": {"uncompensated": g_none, "compensated": g_comp},
        "gain_multiplier": k_max,
        "relative_gain": gains.relative_gain(model),
        "gains": {"kp": gains.kp, "ki": gains.ki},
        "bandwidth_hz": bw.closed_loop_3db_hz,
        "crossover_hz": bw.crossover_hz,
        "detuning": [
            {
                "shift": r.shift,
                "resonance_hz": r.resonance_hz,
                "max_stable_gain": r.max_gain_multiplier,
                "max_relative_gain": r.max_relative_gain,
                "stable": r.stable_at_gains,
            }
            for r in table.rows
        ],
        "step": step.as_dict(),
        "load_step": load_metrics.as_dict() if load_metrics is not None else None,
        "limits": {
            "min_gm_db": opts.min_gm_db,
            "min_pm_deg": opts.min_pm_deg,
            "max_model_mismatch_db": opts.max_model_mismatch_db,
            "max_residual": opts.max_residual,
        },
        "lost_cycles": int(
            loop_capture.lost_count
            + step_capture.lost_count
            + (load_capture.lost_count if load_capture is not None else 0)
        ),
        "open_loop": measured["frf"],
        "model_open_loop": analysis.model_open_loop_frf(
            model, loop, gains, comp, measured["frf"]["freq_hz"]
        ),
        "model_open_loop_uncompensated": analysis.model_open_loop_frf(
            model, loop, gains, NoCompensator(), measured["frf"]["freq_hz"]
        ),
    }
    run.write_result("verify", result)
    return result


# --- tune ------------------------------------------------------------------------------


#: Headroom the gain design keeps above the pass limits, so that a measurement's
#: scatter does not turn a loop designed exactly onto the limit into a failure.
GAIN_HEADROOM_DB = 1.0
GAIN_HEADROOM_DEG = 3.0


def run_raise_gain(
    drive: Drive,
    run: RunWriter,
    ident: Mapping[str, Any],
    opts: VerifyOptions,
    store: bool = False,
    allowance: float = DEFAULT_ALLOWANCE,
) -> dict[str, Any]:
    """Raise the speed-loop gains as far as the margins allow, with the active compensator.

    Kp and Ki scale together (the drive's PI zero stays), the margins must hold over
    the design interval with a little headroom, and the gains are never lowered:
    present gains already at the limit are left as they are, and said so.
    """
    model = model_from_result(ident)
    loop = loop_structure(drive)
    before = present_gains(drive)
    comp = active_compensator(drive, loop)
    k = largest_gain_multiplier(
        model,
        loop,
        before,
        comp,
        min_gm_db=opts.min_gm_db + GAIN_HEADROOM_DB,
        min_pm_deg=opts.min_pm_deg + GAIN_HEADROOM_DEG,
        resonance_ci_hz=design_interval(ident, allowance),
    )
    raised = k > 1.0
    new = before.scaled(k) if raised else before
    bw_before = bandwidth(model, loop, before, comp)
    bw_after = bandwidth(model, loop, new, comp)
    if raised:
        backup = snapshot(drive)
        try:
            write_parameters(drive, {"speed_kp": new.kp, "speed_ki": new.ki})
            if store:
                drive.store_parameters()
        except BaseException:
            restore_parameters(drive, backup, ["speed_kp", "speed_ki"])
            raise
    result = {
        "before": {
            "kp": before.kp,
            "ki": before.ki,
            "relative_gain": before.relative_gain(model),
            "bandwidth_hz": bw_before.closed_loop_3db_hz,
            "crossover_hz": bw_before.crossover_hz,
        },
        "after": {
            "kp": new.kp,
            "ki": new.ki,
            "relative_gain": new.relative_gain(model),
            "bandwidth_hz": bw_after.closed_loop_3db_hz,
            "crossover_hz": bw_after.crossover_hz,
        },
        "multiplier": k,
        "raised": raised,
        "stored": store and raised,
    }
    run.write_result("raise_gain", result)
    return result
