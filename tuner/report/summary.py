"""The verdict and the few numbers that matter, each with its unit and its meaning.

Read from the run's results (the ``as_dict()`` of
:mod:`tuner.commissioning.results`); the identification through
:meth:`IdentifyResult.from_dict` where the record is complete, the rest key by
key, so that a partial or older run still gives what it holds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from tuner.archive.reader import Run
from tuner.commissioning.results import IdentifyResult
from tuner.errors import InputError
from tuner.report.data import number, pair


@dataclass(frozen=True)
class Verdict:
    """The banner: ``kind`` is ``passed``, ``failed`` or ``info``; ``text`` one line."""

    kind: str
    text: str
    detail: tuple[str, ...] = ()


@dataclass(frozen=True)
class Headline:
    """One number that matters: ``label``, ``value`` (with unit), ``meaning`` (a sentence)."""

    label: str
    value: str
    meaning: str


def verdict(run: Run) -> Verdict:
    """What the run concluded, in one line (and the reasons of a failure)."""
    verify = run.results.get("verify")
    incomplete = run.status not in ("ok", "failed")
    if isinstance(verify, Mapping) and "passed" in verify:
        gm = number(verify, "limits", "min_gm_db")
        pm = number(verify, "limits", "min_pm_deg")
        limits = f" (gain margin >= {gm:g} dB, phase margin >= {pm:g} deg)" if gm and pm else ""
        comp = verify.get("compensator") or run.results.get("apply", {}).get("compensator")
        with_comp = f" with the {comp} compensator" if comp else ""
        if verify.get("passed"):
            return Verdict("passed", f"PASSED: the loop{with_comp} keeps its margins{limits}")
        failed = [str(x) for x in verify.get("reasons", ())]
        checks = verify.get("checks")
        if not failed and isinstance(checks, Mapping):
            failed = [f"{k.replace('_', ' ')} not met" for k, ok in checks.items() if not ok]
        return Verdict(
            "failed", f"FAILED: the loop{with_comp} misses its pass criteria", tuple(failed)
        )
    if incomplete:
        return Verdict("failed", f"INCOMPLETE: the run ended as {run.status!r}")
    if "apply" in run.results:
        return Verdict("info", "NOT VERIFIED: compensator designed, the loop not measured yet")
    if "identify" in run.results:
        return Verdict("info", "IDENTIFIED: resonance found, no compensator designed in this run")
    return Verdict("info", f"{run.command or 'run'}: no identification or verification in it")


def _identify_rows(identify: Mapping[str, Any]) -> list[Headline]:
    try:
        typed: IdentifyResult | None = IdentifyResult.from_dict(identify)
    except (InputError, KeyError, TypeError, ValueError):
        typed = None
    rows: list[Headline] = []
    res = typed.resonance_hz if typed else number(identify, "resonance_hz")
    if res is None:
        return rows
    interval = typed.interval_ci_hz if typed else pair(identify, "resonance_ci_hz")
    value = f"{res:.1f} Hz"
    if interval is not None:
        value += f" (95 % interval {interval[0]:.1f} .. {interval[1]:.1f} Hz)"
    rows.append(
        Headline(
            "Resonance",
            value,
            "The frequency at which motor and load swing against each other through the "
            "compliant coupling; the compensator is designed around it.",
        )
    )
    anti = number(identify, "antiresonance_hz")
    if anti is not None:
        rows.append(
            Headline(
                "Antiresonance",
                f"{anti:.1f} Hz",
                "Where the load holds the motor still: the dip below the resonance.",
            )
        )
    return rows


def _compensator_row(apply: Mapping[str, Any]) -> Headline | None:
    name = apply.get("compensator")
    if not name:
        return None
    delay = number(apply, "fir_delay_s")
    notch = apply.get("notch")
    if name == "fir" and delay is not None:
        samples = number(apply, "fir_delay_samples")
        value = f"FIR 0.5 + 0.5 z^-n, delay {delay * 1e3:.3f} ms" + (
            f" ({samples:.2f} samples)" if samples is not None else ""
        )
        meaning = (
            f"Averages the speed with itself half a resonance period earlier, so that the "
            f"oscillation cancels; its zeros lie at {1.0 / (2.0 * delay):.1f} Hz and odd "
            "multiples."
        )
    elif name == "notch" and isinstance(notch, Mapping):
        value = "notch " + ", ".join(f"{k} {float(v):.4g}" for k, v in notch.items())
        meaning = "A second-order notch (coefficients K1..K5) that removes the resonance."
    else:
        value = str(name)
        meaning = "No compensator: the loop runs on its gains alone."
    written = "written to the drive" if apply.get("writes") else "not written"
    if apply.get("dry_run"):
        written = "dry run, nothing written"
    stored = "stored (0x1010)" if apply.get("stored") else "not stored (lost at power-off)"
    return Headline("Compensator", f"{value}; {written}, {stored}", meaning)


def _margin_row(verify: Mapping[str, Any], key: str, unit: str, label: str) -> Headline | None:
    model = number(verify, f"{key}")
    measured = number(verify, "measured", key)
    if model is None and measured is None:
        return None
    limit = number(verify, "limits", "min_gm_db" if unit == "dB" else "min_pm_deg")
    parts = [f"measured {measured:.1f} {unit}" if measured is not None else "not measured"]
    if model is not None:
        parts.append(f"model {model:.1f} {unit}")
    if limit is not None:
        parts.append(f"pass >= {limit:g} {unit}")
    meaning = (
        "How far the loop gain could rise before the loop oscillates."
        if unit == "dB"
        else "How much extra delay (phase lag at the crossover) the loop tolerates."
    )
    return Headline(label, ", ".join(parts), meaning)


def _gain_row(verify: Mapping[str, Any]) -> Headline | None:
    comp = number(verify, "max_stable_gain", "compensated")
    if comp is None:
        return None
    unc = number(verify, "max_stable_gain", "uncompensated")
    now = number(verify, "relative_gain")
    mult = number(verify, "gain_multiplier")
    value = f"G {comp:.3g} with the compensator" + (f", {unc:.3g} without" if unc else "")
    if now is not None:
        value += f"; present G {now:.3g}"
    if mult is not None:
        value += f" (x{mult:.2f} to the limit)"
    return Headline(
        "Largest stable gain",
        value,
        "G is the relative speed-loop gain Kp / ((Jm + Jl) omega_p); above the largest "
        "stable G the loop oscillates (a limit with no margin left).",
    )


def _drift_row(verify: Mapping[str, Any]) -> Headline | None:
    drift = verify.get("drift")
    margins = pair(drift, "margins") if isinstance(drift, Mapping) else None
    stable = pair(drift, "stable") if isinstance(drift, Mapping) else None
    if margins is None and stable is None:
        return None
    parts = []
    if margins is not None:
        parts.append(f"margins hold {100 * margins[0]:+.1f} % .. {100 * margins[1]:+.1f} %")
    if stable is not None:
        parts.append(f"stable {100 * stable[0]:+.1f} % .. {100 * stable[1]:+.1f} %")
    need = number(drift, "min_drift")
    if need is not None:
        parts.append(f"need +-{100 * need:g} %")
    return Headline(
        "Drift range",
        ", ".join(parts),
        "How far the resonance may move in service (load, temperature, wear) with the "
        "present gains before the margins, or stability, are lost.",
    )


def _step_row(verify: Mapping[str, Any]) -> Headline | None:
    step = verify.get("step")
    overshoot = number(step, "overshoot")
    if overshoot is None:
        return None
    recovery = number(step, "recovery_s")
    value = f"overshoot {100 * overshoot:.1f} %"
    if recovery is not None:
        value += f", settled within 5 % after {recovery * 1e3:.0f} ms"
    return Headline(
        "Speed step", value, "How the speed follows a step of its reference with these gains."
    )


def headlines(run: Run) -> list[Headline]:
    """The few numbers that matter, in reading order (what the run holds of them)."""
    identify = run.results.get("identify", {})
    apply = run.results.get("apply", {})
    verify = run.results.get("verify", {})
    rows = _identify_rows(identify) if isinstance(identify, Mapping) else []
    candidates = [
        _compensator_row(apply) if isinstance(apply, Mapping) else None,
    ]
    if isinstance(verify, Mapping):
        candidates += [
            _margin_row(verify, "gain_margin_db", "dB", "Gain margin"),
            _margin_row(verify, "phase_margin_deg", "deg", "Phase margin"),
            _gain_row(verify),
            _drift_row(verify),
            _step_row(verify),
        ]
    rows += [c for c in candidates if c is not None]
    return rows
