"""`servotune tune --sim` and the single commands against the in-process virtual drive."""

from __future__ import annotations

from pathlib import Path

import pytest

from identification.twomass import TwoMassParams

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from tests.commissioning.conftest import PLANTS, CliRunner
from tuner.archive.reader import list_runs, read_run

PAPER_RESONANCE_HZ = 157.65  # omega_p = 990.5 rad/s of the paper plant


def test_tune_sim_identifies_applies_and_verifies_the_paper_plant(
    cli: CliRunner, archive: Path
) -> None:
    result = cli("tune", "--sim", "--json")
    assert result.code == 0, result.err
    out = result.json()
    ident, applied, verified = out["identify"], out["apply"], out["verify"]
    assert ident["resonance_hz"] == pytest.approx(PAPER_RESONANCE_HZ, rel=0.005)
    lo, hi = ident["resonance_ci_hz"]
    assert lo < ident["resonance_hz"] < hi
    assert ident["lost_cycles"] == 0
    assert set(ident["model"]) == {"jm", "jl", "ks", "kv"}
    assert applied["compensator"] in ("fir", "notch")
    assert {w["name"] for w in applied["writes"]} >= {"compensator_type"}
    assert verified["passed"] is True
    assert verified["gain_margin_db"] >= 8.0 and verified["measured"]["gain_margin_db"] >= 8.0
    assert verified["phase_margin_deg"] >= 45.0
    assert abs(verified["gain_margin_db"] - verified["measured"]["gain_margin_db"]) <= 2.0
    assert verified["max_stable_gain"]["compensated"] > verified["max_stable_gain"]["uncompensated"]
    # The run file exists, reads back, and holds what was printed.
    (summary,) = list_runs(archive)
    assert summary.command == "tune" and summary.result == "ok"
    run = read_run(summary.path)
    assert run.results["apply"]["compensator"] == applied["compensator"]
    assert run.results["verify"]["passed"] is True
    assert run.captures["identify"].signals["speed_rad_s"].size > 4000
    assert run.parameters["backup"]["compensator_type"] == 0


def test_identify_apply_verify_as_separate_commands_share_the_stored_state(
    cli: CliRunner,
) -> None:
    ident = cli("identify", "--sim", "--json")
    assert ident.code == 0, ident.err
    # Nothing applied yet: verify refuses, with one line and exit 2.
    refused = cli("verify", "--sim")
    assert refused.code == 2
    assert "runs no compensator" in refused.err and len(refused.err.splitlines()) == 1
    dry = cli("apply", "--sim", "--dry-run", "--json")
    assert dry.code == 0 and dry.json()["dry_run"] is True
    applied = cli("apply", "--sim", "--store", "--compensator", "fir", "--json")
    assert applied.code == 0, applied.err
    a = applied.json()
    assert a["compensator"] == "fir" and a["stored"] is True
    # The robust FIR sits on the safe side of T_osc/2: longer for a motor-side sensor.
    half_period_s = 0.5 / ident.json()["resonance_hz"]
    assert 1.0 <= a["fir_delay_s"] / half_period_s <= 1.16
    verified = cli("verify", "--sim", "--json")
    assert verified.code in (0, 1), verified.err
    assert verified.json()["compensator"] == "fir"


@pytest.mark.parametrize("plant", ["belt.toml", "stiff.toml", "paper-load.toml"])
def test_every_shipped_plant_is_identified_and_verified(cli: CliRunner, plant: str) -> None:
    result = cli("tune", "--sim", "--sim-plant", str(PLANTS / plant), "--json")
    assert result.code == 0, result.err
    out = result.json()
    cfg = tomllib.loads((PLANTS / plant).read_text())["plant"]
    truth = TwoMassParams(cfg["jm"], cfg["jl"], cfg["ks"], cfg["kv"]).resonance_hz
    assert out["identify"]["resonance_hz"] == pytest.approx(truth, rel=0.005)
    assert out["verify"]["passed"] is True


def test_raise_gain_then_report_then_revert(cli: CliRunner, archive: Path, tmp_path: Path) -> None:
    # The paper's bench as delivered with cautious gains (G = 0.14).
    plant = tmp_path / "cautious.toml"
    plant.write_text((PLANTS / "paper.toml").read_text() + "speed_kp = 0.2\nspeed_ki = 2.0\n")
    sim = ["--sim", "--sim-plant", str(plant)]
    tuned = cli("tune", *sim, "--raise-gain", "--store", "--json")
    assert tuned.code == 0, tuned.err
    out = tuned.json()
    before, after = out["raise_gain"]["before"], out["raise_gain"]["after"]
    assert out["raise_gain"]["raised"] is True
    assert after["kp"] > 1.5 * before["kp"]
    assert after["bandwidth_hz"] > before["bandwidth_hz"]
    assert out["verify"]["passed"] is True
    assert out["verify"]["gains"]["kp"] == pytest.approx(after["kp"], rel=1e-6)
    # The report of that run has the measured FRF, the loop and the steps.
    html = tmp_path / "report.html"
    reported = cli("report", "latest", "--out", str(html))
    assert reported.code == 0, reported.err
    page = html.read_text()
    assert page.count("data:image/png;base64,") >= 3
    # Revert restores what apply backed up: no compensator, as the drive came.
    reverted = cli("apply", *sim, "--revert", "--store", "--json")
    assert reverted.code == 0, reverted.err
    assert reverted.json()["restored"]["compensator_type"] == 0
    refused = cli("verify", *sim)
    assert refused.code == 2  # nothing applied any more
