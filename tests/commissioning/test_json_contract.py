"""The keys of `--json`, `--json-full` and of the run file's results are a contract.

The expected keys were captured from `servotune tune --sim --json --raise-gain` before
the results became dataclasses (and the command line was split one module a command);
that full object is now `--json-full` and the run file's. `--json` prints a summary: the
same keys without the FRF arrays (``ARRAYS``), which the run file keeps.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tests.commissioning.conftest import CliRunner
from tuner.archive.format import to_jsonable
from tuner.archive.reader import list_runs, read_run
from tuner.commissioning.results import IdentifyResult

FRF = ["freq_hz", "re", "im"]
MARGINS = ["gain_margin_db", "gain_margin_hz", "phase_margin_deg", "phase_margin_hz"]
STEP = [
    "step_size",
    "overshoot",
    "residual_oscillation",
    "residual_amplitude",
    "peak_deviation",
    "resonance_hz",
    "recovery_s",
]
GAIN_POINT = ["kp", "ki", "relative_gain", "bandwidth_hz", "crossover_hz"]

EXPECTED_KEYS: dict[str, list[str]] = {
    "identify": [
        "resonance_hz",
        "resonance_ci_hz",
        "antiresonance_hz",
        "antiresonance_ci_hz",
        "damping",
        "damping_ci",
        "t_osc_s",
        "t_osc_ci_s",
        "resonance_ratio",
        "coherence",
        "modes",
        "antiresonances",
        "model",
        "j_total",
        "delay_s",
        "feedback",
        "closed_loop",
        "sample_period_s",
        "samples",
        "frf",
        "model_frf",
        "warnings",
        "ringdown",
        "node",
        "run",
        "lost_cycles",
        "excitation",
        "gains",
        "experiment",
        # Added by issue 10: which mode the design is for and why, what the interval holds.
        "design_mode",
        "interval_includes",
        # Added by issue 10 (honest intervals): what set the interval, over how many
        # segments, and the fit's own interval before the widening.
        "interval_basis",
        "interval_segments",
        "fit_resonance_ci_hz",
    ],
    "identify.modes[]": [
        "hz",
        "damping",
        "prominence_db",
        "damping_resolved",
        "gain_db",  # added by issue 10: the mode's strength
        "designed_for",  # added by issue 10
    ],
    "identify.model": ["jm", "jl", "ks", "kv"],
    "identify.frf": [*FRF, "coherence"],
    "identify.model_frf": FRF,
    "identify.ringdown": ["hz", "hz_ci", "damping", "damping_ci", "deviation"],
    "identify.excitation": ["kind", "amplitude_nm", "duration_s"],
    "identify.gains": ["kp", "ki"],
    # Added with the safe start (issue 10): the loop gain the experiment ran at and why.
    "identify.experiment": ["loop_gain", "limit", "reason", "attempts", "segments"],
    "apply": [
        "node",
        "run",
        "identification",
        "compensator",
        "fir_delay_s",
        "fir_delay_samples",
        "notch",
        "writes",
        "stored",
        "dry_run",
        "reason",
        "design_interval_hz",
        "robust_fir",
        "comparison",
        "compensator_frf",
    ],
    "apply.writes[]": ["name", "index", "subindex", "old", "new"],
    "apply.comparison[]": [
        "compensator",
        "nominal_gain",
        "worst_case_gain",
        "worst_shift",
        "note",
    ],
    "apply.compensator_frf": FRF,
    "raise_gain": [
        "before",
        "after",
        "multiplier",
        "raised",
        "stored",
        "action",
        "reason",
        "bandwidth_change",
        "writes",
    ],
    "raise_gain.before": GAIN_POINT,
    "raise_gain.after": GAIN_POINT,
    "verify": [
        "node",
        "run",
        "identification",
        "passed",
        "checks",
        "compensator",
        "gain_margin_db",
        "gain_margin_hz",
        "phase_margin_deg",
        "phase_margin_hz",
        "measured",
        "model_as_measured",
        "resolution_limited",
        "speed_quantum_rad_s",
        "warnings",
        "max_stable_gain",
        "gain_multiplier",
        "relative_gain",
        "gains",
        "bandwidth_hz",
        "crossover_hz",
        "detuning",
        "step",
        "load_step",
        "limits",
        "lost_cycles",
        "open_loop",
        "model_open_loop",
        "model_open_loop_uncompensated",
        "drift",
        "model_only",
        "reasons",
        "model_mismatch_tolerance_db",
        "measured_std",
    ],
    "verify.checks": [
        "gain_margin",
        "phase_margin",
        "model_agreement",
        "residual_oscillation",
        "closed_loop_stable",
        "drift",
    ],
    "verify.measured": MARGINS,
    "verify.model_as_measured": MARGINS,
    "verify.measured_std": ["gain_margin_db", "phase_margin_deg"],
    "verify.max_stable_gain": ["uncompensated", "compensated"],
    "verify.gains": ["kp", "ki"],
    "verify.detuning[]": [
        "shift",
        "resonance_hz",
        "max_stable_gain",
        "max_relative_gain",
        "stable",
    ],
    "verify.step": STEP,
    "verify.load_step": STEP,
    "verify.limits": [
        "min_gm_db",
        "min_pm_deg",
        "max_model_mismatch_db",
        "max_residual",
        "min_drift",
    ],
    "verify.open_loop": [*FRF, "coherence"],
    "verify.model_open_loop": FRF,
    "verify.model_open_loop_uncompensated": FRF,
    "verify.drift": ["stable", "margins", "min_gm_db", "min_pm_deg", "limit", "min_drift"],
}


#: The array keys ``--json`` leaves out (each an FRF of hundreds of points).
ARRAYS: dict[str, list[str]] = {
    "identify": ["frf", "model_frf"],
    "apply": ["compensator_frf"],
    "verify": ["open_loop", "model_open_loop", "model_open_loop_uncompensated"],
}


def summary_keys() -> dict[str, list[str]]:
    """:data:`EXPECTED_KEYS` without the arrays: the key layout of ``--json``."""
    out: dict[str, list[str]] = {}
    for path, keys in EXPECTED_KEYS.items():
        section, _, key = path.partition(".")
        dropped = ARRAYS.get(section, [])
        if key in dropped:
            continue
        out[path] = [k for k in keys if "." in path or k not in dropped]
    return out


def key_layout(out: dict[str, Any]) -> dict[str, list[str]]:
    """Keys of each section, of its nested objects and of the first item of its lists."""
    found: dict[str, list[str]] = {}
    for section, body in out.items():
        found[section] = list(body)
        for key, value in body.items():
            if isinstance(value, dict):
                found[f"{section}.{key}"] = list(value)
            elif isinstance(value, list) and value and isinstance(value[0], dict):
                found[f"{section}.{key}[]"] = list(value[0])
    return found


def test_tune_json_full_and_run_file_keep_their_keys(cli: CliRunner, archive: Path) -> None:
    result = cli("tune", "--sim", "--json-full", "--raise-gain")
    assert result.code == 0, result.err
    out = result.json()
    assert list(out) == ["identify", "apply", "raise_gain", "verify"]
    assert key_layout(out) == EXPECTED_KEYS
    # The run file's /result/<kind> messages hold what was printed.
    (summary,) = list_runs(archive)
    run = read_run(summary.path)
    for kind in ("identify", "apply", "raise_gain", "verify"):
        assert to_jsonable(run.results[kind]) == out[kind], kind
    # An identification read back from the run gives the same JSON again.
    again = IdentifyResult.from_dict(run.results["identify"]).as_dict()
    assert json.loads(json.dumps(to_jsonable(again))) == out["identify"]


def test_tune_json_is_the_run_file_result_without_its_arrays(cli: CliRunner, archive: Path) -> None:
    result = cli("tune", "--sim", "--json", "--raise-gain")
    assert result.code == 0, result.err
    out = result.json()
    assert key_layout(out) == summary_keys()
    # Every number of the summary is the run file's; only the arrays are left out.
    (summary,) = list_runs(archive)
    run = read_run(summary.path)
    for kind in ("identify", "apply", "raise_gain", "verify"):
        stored = to_jsonable(run.results[kind])
        assert all(key in stored for key in ARRAYS.get(kind, [])), kind
        trimmed = {k: v for k, v in stored.items() if k not in ARRAYS.get(kind, [])}
        assert trimmed == out[kind], kind
    # Small enough to read: a few kB, not the 250 kB of the arrays.
    assert len(result.out) < 20_000, len(result.out)


def test_an_old_identification_without_newer_keys_still_designs(
    cli: CliRunner, archive: Path
) -> None:
    first = cli("identify", "--sim", "--json")
    assert first.code == 0, first.err
    ident = first.json()
    # What an early version wrote: no ring-down, excitation, gains or antiresonances.
    old = {k: v for k, v in ident.items() if k not in ("ringdown", "excitation", "gains")}
    old.pop("antiresonances")
    back = IdentifyResult.from_dict(old)
    assert back.ringdown is None and back.excitation is None and back.gains is None
    assert "ringdown" not in back.as_dict() and back.antiresonances == ()
    assert back.model.params().jm == ident["model"]["jm"]
