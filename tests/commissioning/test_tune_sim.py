"""`servotune tune --sim` and the single commands against the in-process virtual drive."""

from __future__ import annotations

import shutil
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
    # The measured margins' own scatter (the summary's +-, at 95 %) is reported.
    std = verified["measured_std"]
    assert 0.0 < std["gain_margin_db"] < 1.0 and 0.0 < std["phase_margin_deg"] < 5.0
    assert verified["max_stable_gain"]["compensated"] > verified["max_stable_gain"]["uncompensated"]
    # The run file exists, reads back, and holds what was printed.
    (summary,) = list_runs(archive)
    assert summary.command == "tune" and summary.result == "ok"
    run = read_run(summary.path)
    assert run.results["apply"]["compensator"] == applied["compensator"]
    assert run.results["verify"]["passed"] is True
    assert run.captures["identify"].signals["speed_rad_s"].size > 4000
    assert run.parameters["backup"]["compensator_type"] == 0
    # The paper's FIR holds the margins for a few per cent of drift either way, and
    # the loop goes unstable when the real resonance is ~8 % lower: reported, not hidden.
    drift = verified["drift"]
    assert verified["checks"]["drift"] is True and verified["checks"]["closed_loop_stable"]
    assert -0.10 < drift["margins"][0] <= -0.05 and drift["margins"][1] >= 0.05
    assert -0.12 < drift["stable"][0] < drift["margins"][0]
    assert drift["min_drift"] == 0.05 and verified["reasons"] == []


def test_verify_fails_with_the_reason_on_drift_and_on_a_model_that_is_not_this_axis(
    cli: CliRunner, archive: Path, tmp_path: Path
) -> None:
    tuned = cli("tune", "--sim", "--store", "--json")
    assert tuned.code == 0, tuned.err
    # The same loop, asked to survive 10 % drift, fails and says why.
    strict = cli("verify", "--sim", "--min-drift", "0.1")
    assert strict.code == 1, strict.err
    assert "FAILED: drift" in strict.out
    assert "narrower than --min-drift +-10 %" in strict.out
    assert "holds margins for resonance -6." in strict.out
    # A model of another axis (the stiff 300 Hz plant) with this drive's FIR and gains
    # is an unstable loop: verify fails on it although the axis ran stably.
    other = tmp_path / "other"
    ident = cli(
        "identify",
        "--sim",
        "--sim-plant",
        str(PLANTS / "stiff.toml"),
        "--json",
        "--archive",
        str(other),
        with_archive=False,
    )
    assert ident.code == 0, ident.err
    (stiff_run,) = list_runs(other)
    shutil.copy(stiff_run.path, archive)
    wrong = cli("verify", "--sim", "--from", ident.json()["run"], "--json")
    assert wrong.code == 1, wrong.err
    out = wrong.json()
    assert out["passed"] is False and out["identification"] == ident.json()["run"]
    assert out["checks"]["closed_loop_stable"] is False
    assert out["gain_margin_db"] < 0.0 and out["phase_margin_deg"] is None
    assert any("the model does not describe it" in r for r in out["reasons"])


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
    assert verified.code == 0, verified.err
    v = verified.json()
    assert v["compensator"] == "fir" and v["passed"] is True
    assert v["identification"] == ident.json()["run"]


@pytest.mark.parametrize(
    ("plant", "extra"),
    [
        ("belt.toml", []),
        ("stiff.toml", []),
        # Delivered at G 0.007 the loop's gain crossing (1 Hz) lies below the
        # measured band; raised, it is measured and passes.
        ("paper-load.toml", ["--raise-gain"]),
    ],
)
def test_every_shipped_plant_is_identified_and_verified(
    cli: CliRunner, plant: str, extra: list[str]
) -> None:
    result = cli("tune", "--sim", "--sim-plant", str(PLANTS / plant), *extra, "--json")
    assert result.code == 0, result.err
    out = result.json()
    cfg = tomllib.loads((PLANTS / plant).read_text())["plant"]
    truth = TwoMassParams(cfg["jm"], cfg["jl"], cfg["ks"], cfg["kv"]).resonance_hz
    assert out["identify"]["resonance_hz"] == pytest.approx(truth, rel=0.005)
    assert out["verify"]["passed"] is True
    assert out["verify"]["measured"]["phase_margin_deg"] >= 45.0


def test_a_slow_loop_gets_the_record_its_crossing_needs_or_a_plan_that_fits(
    cli: CliRunner, archive: Path
) -> None:
    # Delivered at G 0.007 the load-side loop's gain crossing is near 1.1 Hz: in the
    # default 4 s its phase margin was "not measured". Verify's open loop now holds 16
    # of its periods (some 14 s), which at 5 rad/s would leave the travel window.
    sim = ["--sim", "--sim-plant", str(PLANTS / "paper-load.toml")]
    refused = cli("tune", *sim)
    assert refused.code == 2, refused.err
    (line,) = [x for x in refused.err.splitlines() if x.startswith("error:")]
    assert "open-loop measurement would move the axis" in line
    assert "slowest margin crossing" in line and "lower --speed (at most" in line
    slower = cli("tune", *sim, "--speed", "3", "--json")
    assert slower.code == 0, slower.err
    v = slower.json()["verify"]
    assert v["passed"] is True and v["phase_margin_hz"] < 2.0
    measured, std = v["measured"]["phase_margin_deg"], v["measured_std"]["phase_margin_deg"]
    assert measured >= 45.0 and abs(measured - v["phase_margin_deg"]) < 1.96 * std + 3.0
    tuned = [r for r in list_runs(archive) if r.result == "ok"]
    loop = read_run(tuned[0].path).captures["open_loop"]
    assert loop.n_samples * loop.sample_period_s > 16.0 / v["phase_margin_hz"]


def test_tune_lowers_gains_that_miss_the_drift_allowance(
    cli: CliRunner, archive: Path, tmp_path: Path
) -> None:
    # The stiff plant delivered with hotter gains: with the notch the margins hold
    # only down to a resonance ~4.7 % lower, short of the 5 % allowance.
    plant = tmp_path / "stiff-hot.toml"
    text = (PLANTS / "stiff.toml").read_text()
    plant.write_text(
        text.replace("speed_kp = 0.25 ", "speed_kp = 0.4  ").replace(
            "speed_ki = 2.5 ", "speed_ki = 4.0 "
        )
    )
    sim = ["--sim", "--sim-plant", str(plant)]
    kept = cli("tune", *sim, "--keep-gains")
    assert kept.code == 1, kept.err
    assert "FAILED: drift" in kept.out and "narrower than --min-drift +-5 %" in kept.out
    tuned = cli("tune", *sim, "--store", "--json")
    assert tuned.code == 0, tuned.err
    out = tuned.json()
    step = out["raise_gain"]
    assert step["action"] == "lowered" and step["raised"] is False
    assert 0.7 < step["multiplier"] < 0.95
    assert step["after"]["kp"] == pytest.approx(0.4 * step["multiplier"], rel=1e-5)
    assert step["bandwidth_change"] < 0.0
    assert [w["name"] for w in step["writes"]] == ["speed_ki", "speed_kp"]
    assert out["verify"]["passed"] is True
    assert out["verify"]["gains"]["kp"] == pytest.approx(step["after"]["kp"], rel=1e-6)
    # Revert restores the delivered gains as well as the compensator.
    reverted = cli("apply", *sim, "--revert", "--json")
    assert reverted.code == 0, reverted.err
    restored = reverted.json()["restored"]
    assert restored["speed_kp"] == pytest.approx(0.4) and restored["speed_ki"] == 4.0
    revert_run = read_run(
        next(r for r in list_runs(archive) if r.run == reverted.json()["run"]).path
    )
    after = revert_run.parameters["after"]
    assert after["speed_kp"] == pytest.approx(0.4) and after["compensator_type"] == 0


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
