"""The commissioning procedures over one drive: options, excitation, and identify.

``apply`` and ``--raise-gain`` live in :mod:`tuner.commissioning.apply`, ``verify`` in
:mod:`tuner.commissioning.verify`, what they read and write of the drive in
:mod:`tuner.commissioning.drive_state`.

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
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from drivers.capture import Capture
from drivers.cia402 import Drive
from drivers.cia402.experiment import SafetyLimits
from identification import excitation as exc_mod
from identification.errors import IdentificationError
from identification.resonance import fit_ringdown
from identification.twomass import TwoMassParams
from tuner.archive import RunWriter
from tuner.commissioning import analysis
from tuner.commissioning.drive_state import (
    active_compensator,
    feedback_side,
    loop_structure,
    present_gains,
    snapshot,
)
from tuner.errors import InputError

Progress = Callable[[str, int, int], None]


ExcitationKind = Literal["prbs", "chirp", "multisine", "step"]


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


def ramp_hold(n_settle: int, n_total: int, speed_rad_s: float) -> np.ndarray:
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


def progress_callback(progress: Progress | None, label: str) -> Callable[[int, int], None] | None:
    if progress is None:
        return None
    return lambda done, total: progress(label, done, total)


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
                    target_torque_nm=injected, progress=progress_callback(progress, "identify")
                )
            else:
                target = ramp_hold(n_settle, injected.size, opts.speed_rad_s)
                capture = ex.run(
                    target_velocity_rad_s=target,
                    torque_offset_nm=injected,
                    progress=progress_callback(progress, "identify"),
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
