"""``verify``: measure the loop with the compensator in and check the margins."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TypeVar

import numpy as np

from drivers.capture import Capture
from drivers.cia402 import Drive
from identification import excitation as exc_mod
from tuner.archive import RunWriter
from tuner.commissioning import analysis
from tuner.commissioning.apply import drive_compensator
from tuner.commissioning.drive_state import (
    drive_filters,
    loop_structure,
    present_gains,
    snapshot,
)
from tuner.commissioning.identify import (
    Progress,
    capture_arrays,
    make_excitation,
    progress_callback,
    ramp_hold,
    sync_advice,
    sync_period,
)
from tuner.commissioning.options import IdentifyOptions, VerifyOptions
from tuner.commissioning.results import (
    DetuningRow,
    Drift,
    Gains,
    IdentifyResult,
    MarginStd,
    StableGain,
    VerifyChecks,
    VerifyLimits,
    VerifyResult,
)
from tuner.commissioning.results import Margins as MeasuredMargins
from tuner.design.compensators import (
    NoCompensator,
    NoTorqueFilter,
    TorqueFilter,
)
from tuner.design.margins import (
    DriftRange,
    Margins,
    bandwidth,
    detuning_table,
    drift_range,
    margins,
    max_relative_gain_p,
    max_stable_gain_multiplier,
)
from tuner.design.metrics import step_metrics
from tuner.errors import InputError

#: Settling before the open-loop measurement's excitation, s.
OPEN_LOOP_SETTLE_S = 0.3
#: The open-loop record holds at least this many periods of its slowest crossing.
CROSSING_PERIODS = 16

DETUNING_SHIFTS = tuple(round(x, 2) for x in np.arange(-0.25, 0.2501, 0.05))


def run_verify(
    drive: Drive,
    run: RunWriter,
    ident: IdentifyResult,
    opts: VerifyOptions,
    iopts: IdentifyOptions,
    progress: Progress | None = None,
    *,
    filters: TorqueFilter | None = None,
) -> VerifyResult:
    """Measure the loop with the compensator in and check the margins.

    ``iopts`` gives the speed held, the excitation amplitude and the safety windows
    of the experiments (the excitation itself is always a PRBS). ``filters`` is what
    the drive can run (``None``: the virtual drive's FIR/notch stage): the model
    margins, G_max and the detuning table use the filter the drive really runs,
    read back over the bus (a biquad drive's quantised stages at their rate). A
    drive without a torque filter is verified without one (no ``--allow-none``).
    """
    if filters is None:
        filters = drive_filters(drive)
    opts.check_window(iopts)
    model = ident.model.params()
    loop = loop_structure(drive)
    gains = present_gains(drive)
    comp = drive_compensator(drive, loop, filters)
    no_filter = isinstance(filters, NoTorqueFilter)
    if isinstance(comp, NoCompensator) and not (opts.allow_none or no_filter):
        raise InputError(
            f"node {drive.node_id} runs no compensator: run `servotune apply` first "
            "(or verify --allow-none)"
        )
    run.write_parameters("before", snapshot(drive))
    # --sync-period holds for verify's experiments as for identify's (0x1006 restored after).
    with sync_period(drive, iopts.sync_period_s, loop.control_period_s):
        period = drive.sample_period_s
        rated = drive.rated_torque_nm
        # The loop is known stable here: excite strongly (10 % of rated), for the best
        # resolution of the loop near its phase crossing, but at a third of the clamp at
        # most: the loop's own reaction adds up to about twice the injected torque.
        limit = iopts.limits.torque_clamp_nm(rated)
        amplitude = (
            iopts.amplitude_nm if iopts.amplitude_nm is not None else min(0.1 * rated, limit / 3.0)
        )
        model_m = margins(model, loop, gains, comp)
        record_s = open_loop_record_s(model_m, iopts.duration_s)
        signal = make_excitation(
            replace(iopts, excitation="prbs", duration_s=record_s), period, amplitude
        )
        n_settle = round(OPEN_LOOP_SETTLE_S / period)
        injected = np.concatenate([np.zeros(n_settle), signal])
        speed = iopts.speed_rad_s
        # A compensator keeps the loop from exciting the mode but adds no damping to it:
        # start each step only after a ring-down of the plant's own decay time has passed.
        decay_s = 1.0 / max(model.zeta_p * model.omega_p_rad_s, 1e-3)
        i_step = round(max(0.1, 4.0 * decay_s) / period)
        n_step = i_step + round(0.5 / period)
        # The loop must hold the load step inside the clamp, with room for its transient.
        load_step = (
            opts.load_step_nm if opts.load_step_nm is not None else min(0.1 * rated, limit / 2)
        )
        if load_step >= limit:
            raise InputError(
                f"--load-step {load_step:g} N m is not below the torque clamp of the experiment "
                f"({limit:g} N m): the drive could not hold the speed against it"
            )
        has_load = drive.profile.signals.get("load_torque") is not None
        beyond = _beyond_capture(model_m, period, loop.control_period_s)
        if beyond is not None and not opts.model_only:
            raise InputError(f"{beyond.why}, or --model-only (verify did not start)")
        check_travel(iopts, opts, injected.size * period, n_step * period, record_s)
        # Every run starts from the axis's measured present speed (the previous run's end).
        with drive.experiment("velocity", iopts.limits) as ex:
            reference = ramp_hold(i_step, n_step, speed, ex.present_speed_rad_s())
            reference[i_step:] = speed + opts.step_rad_s
            step_capture = ex.run(
                target_velocity_rad_s=reference, progress=progress_callback(progress, "speed step")
            )
            load_capture: Capture | None = None
            if has_load:
                load = np.zeros(n_step)
                load[i_step:] = load_step
                load_meta = {"step_index": i_step, "load_step_nm": load_step}
                with run.capture_sink("load_step", period, meta=load_meta) as sink:
                    load_capture = ex.run(
                        target_velocity_rad_s=ramp_hold(
                            i_step, n_step, speed + opts.step_rad_s, ex.present_speed_rad_s()
                        ),
                        load_torque_nm=load,
                        progress=progress_callback(progress, "load step"),
                        on_block=sink,
                    )
            with run.capture_sink("open_loop", period, meta={"settle_samples": n_settle}) as sink:
                loop_capture = ex.run(
                    target_velocity_rad_s=ramp_hold(
                        n_settle, injected.size, speed, ex.present_speed_rad_s()
                    ),
                    torque_offset_nm=injected,
                    progress=progress_callback(progress, "open loop"),
                    on_block=sink,
                )
    # The step's capture also keeps its reference, which the blocks do not carry.
    step_arrays = capture_arrays(step_capture)
    step_arrays["speed_reference_rad_s"] = reference
    run.write_capture("step", step_arrays, period, meta={"step_index": i_step})

    loop_measured = analysis.measured_open_loop(loop_capture, skip=n_settle)
    measured = loop_measured.margins
    predicted = analysis.model_agreement(model, loop, gains, comp, loop_measured, period)
    warnings: list[str] = []
    scatter = MarginStd(loop_measured.gain_margin_std_db, loop_measured.phase_margin_std_deg)
    if beyond is not None:
        # --model-only: what the band holds is not the margin that limits the loop.
        measured, predicted = beyond.blank(measured), beyond.blank(predicted)
        scatter = beyond.blank(scatter)
        warnings.append(f"not measured: {beyond.why}")
    k_max = max_stable_gain_multiplier(model, loop, gains, comp)
    g_none = max_relative_gain_p(model, loop, NoCompensator())
    g_comp = max_relative_gain_p(model, loop, comp)
    table = detuning_table(model, loop, gains, comp, DETUNING_SHIFTS)
    bw = bandwidth(model, loop, gains, comp)
    f_osc = model.resonance_hz
    step = step_metrics(step_capture.speed_rad_s, period, i_step, opts.step_rad_s, f_osc)
    load_metrics = None
    if load_capture is not None:
        load_metrics = step_metrics(
            load_capture.speed_rad_s, period, i_step, load_step, f_osc, kind="load"
        )

    # A speed sensor coarser than the loop's response near the phase crossing makes
    # the measured margin read low: that is the sensor's limit, not a model error.
    # The measured margin's own scatter widens the model error allowed: a large
    # margin is a small loop gain, measured no better than the record allows.
    tolerance_db = analysis.mismatch_tolerance_db(
        opts.max_model_mismatch_db, loop_measured.gain_margin_std_db
    )
    agree = analysis.margins_agree(predicted.gain_margin_db, measured.gain_margin_db, tolerance_db)
    quantum = analysis.speed_quantum(loop_capture.speed_rad_s[n_settle:])
    f_gm = predicted.gain_margin_hz
    resolution_limited = False
    if not agree and quantum is not None and math.isfinite(f_gm):
        near = analysis.band_rms(
            loop_capture.speed_rad_s[n_settle:], period, (0.8 * f_gm, min(1.2 * f_gm, 0.5 / period))
        )
        resolution_limited = measured.gain_margin_db < predicted.gain_margin_db and (
            near < 2.0 * quantum
        )
        if resolution_limited:
            agree = True
            warnings.append(
                f"the measured gain margin ({measured.gain_margin_db:.1f} dB) is limited by "
                f"the speed sensor's resolution: {near:.3f} rad/s RMS of response near "
                f"{f_gm:.0f} Hz against a {quantum:.3f} rad/s step; the model predicts "
                f"{predicted.gain_margin_db:.1f} dB as measured"
            )
    drift = drift_range(model, loop, gains, comp, opts.min_gm_db, opts.min_pm_deg)
    checks, reasons, notes = verdict(
        model_m, measured, drift, agree, step.residual_oscillation, opts, tolerance_db
    )
    warnings.extend(notes)
    result = VerifyResult(
        node=drive.node_id,
        run=run.name,
        identification=ident.run,
        passed=not checks.failed,
        checks=checks,
        compensator=comp.kind,
        gain_margin_db=model_m.gain_margin_db,
        gain_margin_hz=model_m.gm_freq_hz,
        phase_margin_deg=model_m.phase_margin_deg,
        phase_margin_hz=model_m.pm_freq_hz,
        measured=measured,
        model_as_measured=predicted,
        resolution_limited=resolution_limited,
        speed_quantum_rad_s=quantum,
        model_mismatch_tolerance_db=tolerance_db,
        measured_std=scatter,
        warnings=tuple(warnings),
        max_stable_gain=StableGain(uncompensated=g_none, compensated=g_comp),
        gain_multiplier=k_max,
        relative_gain=gains.relative_gain(model),
        gains=Gains.of(gains),
        bandwidth_hz=bw.closed_loop_3db_hz,
        crossover_hz=bw.crossover_hz,
        detuning=tuple(
            DetuningRow(
                shift=r.shift,
                resonance_hz=r.resonance_hz,
                max_stable_gain=r.max_gain_multiplier,
                max_relative_gain=r.max_relative_gain,
                stable=r.stable_at_gains,
            )
            for r in table.rows
        ),
        step=step,
        load_step=load_metrics,
        limits=VerifyLimits(
            min_gm_db=opts.min_gm_db,
            min_pm_deg=opts.min_pm_deg,
            max_model_mismatch_db=opts.max_model_mismatch_db,
            max_residual=opts.max_residual,
            min_drift=opts.required_drift,
        ),
        lost_cycles=int(
            loop_capture.lost_count
            + step_capture.lost_count
            + (load_capture.lost_count if load_capture is not None else 0)
        ),
        open_loop=loop_measured.frf,
        model_open_loop=analysis.model_open_loop_frf(
            model, loop, gains, comp, loop_measured.frf["freq_hz"]
        ),
        model_open_loop_uncompensated=analysis.model_open_loop_frf(
            model, loop, gains, NoCompensator(), loop_measured.frf["freq_hz"]
        ),
        drift=Drift(
            stable=drift.stable,
            margins=drift.margins,
            min_gm_db=drift.min_gm_db,
            min_pm_deg=drift.min_pm_deg,
            limit=drift.limit,
            min_drift=opts.required_drift,
        ),
        model_only=opts.model_only,
        reasons=tuple(reasons),
    )
    run.write_result("verify", result.as_dict())
    return result


def _pct(shift: float) -> str:
    """A relative shift as a signed percentage; ``nan`` as ``-``."""
    return "-" if not math.isfinite(shift) else f"{100.0 * shift:+.1f} %"


def drift_text(drift: DriftRange | Drift) -> str:
    """``"-1.4 % .. +30.0 %"``: the shifts over which the margins hold."""
    lo, hi = drift.margins
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "none (the identified resonance itself misses the margins)"
    text = f"{_pct(lo)} .. {_pct(hi)}"
    return text + (" (searched limit)" if max(-lo, hi) >= drift.limit - 1e-9 else "")


_R = TypeVar("_R", MeasuredMargins, MarginStd)


@dataclass(frozen=True)
class _Beyond:
    """Margins whose crossing lies above what the capture measures, and why."""

    gain_margin: bool
    phase_margin: bool
    why: str

    def blank(self, record: _R) -> _R:
        """``record`` (margins or their scatter) with the margins beyond the band NaN."""
        names = ("gain_margin",) * self.gain_margin + ("phase_margin",) * self.phase_margin
        nan = {f.name: math.nan for f in fields(record) if f.name.startswith(names)}
        return replace(record, **nan)


def _beyond_capture(model_m: Margins, period_s: float, control_period_s: float) -> _Beyond | None:
    """Which margins the open loop measured every ``period_s`` cannot show, and why.

    A margin's crossing above :func:`analysis.measurable_hz` lies outside the measured
    band: the band would at best show another, larger margin. ``None`` when both
    crossings are inside.
    """
    edge_hz = analysis.measurable_hz(period_s)
    crossings = {"gain margin": model_m.gm_freq_hz, "phase margin": model_m.pm_freq_hz}
    beyond = {n: f for n, f in crossings.items() if math.isfinite(f) and f > edge_hz}
    if not beyond:
        return None
    crossing_hz = max(beyond.values())
    what = (
        f"the {next(iter(beyond))}'s crossing at"
        if len(beyond) == 1
        else "the gain and the phase margin's crossings at up to"
    )
    why = (
        f"the model puts {what} {crossing_hz:.0f} Hz, above the {edge_hz:.0f} Hz that a "
        f"capture every {period_s * 1e3:g} ms measures: "
        f"{sync_advice(crossing_hz, control_period_s)}"
    )
    return _Beyond("gain margin" in beyond, "phase margin" in beyond, why)


def open_loop_record_s(model_m: Margins, duration_s: float) -> float:
    """Length of verify's open-loop excitation, s: ``duration_s``, or longer for a slow loop.

    At least :data:`CROSSING_PERIODS` periods of the model's lowest crossing (at most
    600 s), so that the record's quarter-length Welch segments resolve it in
    several bins (a 1 Hz gain crossing read in 1 Hz bins is "not measured").
    """
    crossings = [f for f in (model_m.pm_freq_hz, model_m.gm_freq_hz) if math.isfinite(f) and f > 0]
    if not crossings:
        return duration_s
    return float(min(600.0, max(duration_s, CROSSING_PERIODS / min(crossings))))


def check_travel(
    iopts: IdentifyOptions,
    opts: VerifyOptions,
    loop_s: float,
    step_s: float = 0.0,
    record_s: float | None = None,
) -> None:
    """Raise :class:`InputError` when a verify run would leave the travel window.

    Checked before the axis moves. The window counts from each run's start: the
    steps hold the stepped speed for ``step_s``, the open-loop measurement the speed
    for ``loop_s`` (its settling included), s; ``record_s`` is its excitation when
    longer than ``--duration`` (:func:`open_loop_record_s`).
    """
    travel_rad = iopts.limits.travel_rad
    if travel_rad is None:
        return
    allowed_rad = exc_mod.TRAVEL_MARGIN * travel_rad
    speed = abs(iopts.speed_rad_s)
    runs = (
        ("the speed step", speed + abs(opts.step_rad_s), step_s),
        ("the open-loop measurement", speed, loop_s),
    )
    for name, speed_rad_s, duration_s in runs:
        moved_rad = speed_rad_s * duration_s
        if moved_rad > allowed_rad:
            lengthened = record_s is not None and record_s > iopts.duration_s
            fits_s = allowed_rad / speed_rad_s - (loop_s - iopts.duration_s)
            shorter = (
                f"--duration of at most {fits_s:.3g} s, "
                if name == "the open-loop measurement" and fits_s > 0.1 and not lengthened
                else ""
            )
            why = (
                f" (a {record_s:.3g} s record: {CROSSING_PERIODS} periods of the loop's "
                "slowest margin crossing)"
                if lengthened and name == "the open-loop measurement"
                else ""
            )
            raise InputError(
                f"verify's {name[4:]} would move the axis {moved_rad:.3g} rad at "
                f"{speed_rad_s:g} rad/s{why}, outside the travel window of +-{travel_rad:g} "
                f"rad: give a {shorter}lower --speed (at most "
                f"{allowed_rad / (moved_rad / speed_rad_s):.2g} rad/s) or a larger --max-travel"
            )


def verdict(
    model: Margins,
    measured: MeasuredMargins,
    drift: DriftRange,
    agree: bool,
    residual: float,
    opts: VerifyOptions,
    tolerance_db: float | None = None,
) -> tuple[VerifyChecks, list[str], list[str]]:
    """The checks of a verification, one sentence for every failed one, and notes.

    A check passes only on numbers it has: a measured margin that is missing or
    not finite (the open-loop measurement located no crossing with enough
    coherence) is "not measured" and fails, unless ``opts.model_only``, where the
    model's margin stands alone and a note says so. A measured margin cannot show
    the closed loop stable (it covers only the measured band), so stability comes
    from the model's closed-loop poles; an unstable model never passes.

    Parameters
    ----------
    model : Margins
        The model's margins at the present gains (``closed_loop_stable`` set).
    measured : tuner.commissioning.results.Margins
        The margins of the measured open loop.
    drift : DriftRange
        The resonance drift the model loop tolerates.
    agree : bool
        Whether the model's gain margin agrees with the measured one.
    residual : float
        Residual oscillation at f_osc after the speed step, fraction of the step.
    opts : VerifyOptions
        The pass criteria.

    Returns
    -------
    checks, reasons, notes
        The checks; why each failed one failed; what the verdict rests on.
    """
    reasons: list[str] = []
    notes: list[str] = []
    stable = model.closed_loop_stable is not False
    if not stable:
        reasons.append(
            "the model's closed loop is unstable at the present gains "
            f"(they must fall by {_db(-model.gain_margin_db)} to be stable)"
            + (
                "; the axis ran stably through the test, so the model does not describe it"
                if math.isfinite(measured.gain_margin_db)
                else ""
            )
        )

    def margin_check(name: str, unit: str, limit: float, mod: float, meas: float) -> bool:
        ok = True
        if not (math.isfinite(mod) and mod >= limit) and not (math.isinf(mod) and mod > 0):
            ok = False
            reasons.append(
                f"{name}: model {_num(mod, unit)} < {limit:g} {unit}"
                if math.isfinite(mod)
                else f"{name}: the model has none (closed loop unstable)"
            )
        if math.isfinite(meas):
            if meas < limit:
                ok = False
                reasons.append(f"{name}: measured {meas:.1f} {unit} < {limit:g} {unit}")
        elif opts.model_only:
            notes.append(
                f"{name} not measured (the open loop shows no crossing with enough "
                f"coherence): the verdict on it rests on the model alone (--model-only)"
            )
        else:
            ok = False
            reasons.append(
                f"{name} not measured (the open loop shows no crossing with enough "
                "coherence); --model-only accepts the model's "
                f"{_num(mod, unit)}"
            )
        return ok

    gm_ok = margin_check(
        "gain margin", "dB", opts.min_gm_db, model.gain_margin_db, measured.gain_margin_db
    )
    pm_ok = margin_check(
        "phase margin", "deg", opts.min_pm_deg, model.phase_margin_deg, measured.phase_margin_deg
    )
    if not agree and opts.model_only and not math.isfinite(measured.gain_margin_db):
        agree = True  # nothing measured to disagree with; the notes say so
    if not agree:
        allowed = opts.max_model_mismatch_db
        tol = allowed if tolerance_db is None else tolerance_db
        widened = (
            f" ({allowed:g} dB allowed, widened by the measurement's own scatter)"
            if tol > allowed + 0.05
            else ""
        )
        reasons.append(
            f"model and measurement disagree by more than {tol:.3g} dB in gain margin{widened}"
        )
    residual_ok = bool(residual <= opts.max_residual)
    if not residual_ok:
        reasons.append(
            f"residual oscillation at f_osc {_num(100.0 * residual, '%')} of the step > "
            f"{100.0 * opts.max_residual:g} %"
        )
    need = opts.required_drift
    drift_ok = drift.covers(need)
    if not drift_ok:
        reasons.append(
            f"margins hold only for resonance drift {drift_text(drift)}, narrower than "
            f"--min-drift +-{100.0 * need:g} %"
        )
    checks = VerifyChecks(
        gain_margin=gm_ok,
        phase_margin=pm_ok,
        model_agreement=agree,
        residual_oscillation=residual_ok,
        closed_loop_stable=stable,
        drift=drift_ok,
    )
    return checks, reasons, notes


def _num(value: float, unit: str) -> str:
    return f"{value:.1f} {unit}" if math.isfinite(value) else f"{value} {unit}"


def _db(value: float) -> str:
    return f"{value:.1f} dB" if math.isfinite(value) else "an unknown amount"
