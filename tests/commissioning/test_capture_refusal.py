"""identify refuses a capture of a loop that grew, saturated or tripped a window.

The plant is the paper's bench with the sensor on the load, whose speed loop is
unstable above a relative gain of about 0.024 (Kp ~ 0.035 N m s/rad): the
delivered gains here are Kp 0.2, so ``--loop-gain 0.2`` gives Kp 0.04 (just
above the limit: the loop grows slowly) and 0.3 gives Kp 0.06 (it runs away).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tuner.archive import list_runs, read_run
from tuner.commissioning import identify as identify_mod

from .conftest import PLANTS, CliRunner


@pytest.fixture
def hot_load_plant(tmp_path: Path) -> Path:
    text = (PLANTS / "paper-load.toml").read_text()
    text = text.replace("speed_kp = 0.01", "speed_kp = 0.2").replace(
        "speed_ki = 0.02", "speed_ki = 0.4"
    )
    assert "speed_kp = 0.2" in text and "speed_ki = 0.4" in text
    path = tmp_path / "hot-load.toml"
    path.write_text(text)
    return path


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_a_growing_loop_is_refused_not_fitted(
    cli: CliRunner, archive: Path, hot_load_plant: Path
) -> None:
    r = cli("identify", "--sim", "--sim-plant", str(hot_load_plant), "--loop-gain", "0.2")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "identify refused the capture" in line
    assert "grew over the record" in line
    assert "--loop-gain" in line and "--open-loop" in line
    # Nothing to design from: the run holds the capture (evidence) but no identification.
    (summary,) = list_runs(archive)
    run = read_run(summary.path)
    assert "identify" in run.captures and "identify" not in run.results
    assert run.status == "failed"
    nothing = cli("apply", "--sim", "--dry-run")
    assert nothing.code == 2 and "no identification" in nothing.err


def test_a_loop_just_above_its_limit_is_refused_by_its_own_model(
    cli: CliRunner, archive: Path, hot_load_plant: Path
) -> None:
    # Kp 0.036, 3 % above the limit: it grows too slowly over the record for the growth
    # check (a lightly damped stable mode builds up alike), but the model fitted to the
    # capture is unstable at the gains it ran at, so nothing fitted to it is trusted.
    r = cli("identify", "--sim", "--sim-plant", str(hot_load_plant), "--loop-gain", "0.18")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "identify refused the capture" in line
    assert "puts the stability limit at 0.9" in line
    assert "--loop-gain" in line and "--open-loop" in line
    (summary,) = list_runs(archive)
    assert "identify" not in read_run(summary.path).results


def test_a_loop_that_runs_away_is_refused_with_what_to_do(
    cli: CliRunner, hot_load_plant: Path
) -> None:
    r = cli("identify", "--sim", "--sim-plant", str(hot_load_plant), "--loop-gain", "0.3")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "identify refused the capture" in line
    assert "--loop-gain" in line and "(now 0.3)" in line


def test_a_saturated_capture_is_refused(cli: CliRunner) -> None:
    # The loop's reaction adds to the 0.285 N m excitation: the demand reaches ~1 N m.
    # Forced gains: unforced, the safe start retries at lower gains (whose reaction fits).
    r = cli("identify", "--sim", "--max-torque", "0.6", "--loop-gain", "1")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "the torque demand was at the clamp of 0.6 N m" in line
    assert "--amplitude" in line and "--max-torque" in line


def test_a_stable_capture_is_still_accepted(cli: CliRunner, hot_load_plant: Path) -> None:
    # Kp 0.02: below the limit.
    r = cli("identify", "--sim", "--sim-plant", str(hot_load_plant), "--loop-gain", "0.1", "--json")
    assert r.code == 0, r.err
    assert r.json()["resonance_hz"] == pytest.approx(157.6, rel=0.03)
    shipped = cli("identify", "--sim", "--sim-plant", str(PLANTS / "paper-load.toml"), "--json")
    assert shipped.code == 0, shipped.err


def test_at_the_defaults_a_capture_refused_by_its_model_is_retried_lower(
    cli: CliRunner, archive: Path, hot_load_plant: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The probe misjudges the limit (a low or sharp mode it cannot resolve, as on the
    # benchmark's plants #24 and #51): it sends the experiment to 0.18 x, 3 % above the
    # limit, where only the fitted model shows the loop was unstable. Unforced, the safe
    # start then lowers the gain (a third) and identifies, every attempt in the run file.
    def misjudged(*args: object, **kwargs: object) -> identify_mod.LoopGainChoice:
        return identify_mod.LoopGainChoice(0.18, 0.36, "the probe (misjudged here)")

    monkeypatch.setattr(identify_mod, "choose_loop_gain", misjudged)
    r = cli("identify", "--sim", "--sim-plant", str(hot_load_plant), "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["resonance_hz"] == pytest.approx(157.6, rel=0.03)
    attempts = out["experiment"]["attempts"]
    assert [a["loop_gain"] for a in attempts] == pytest.approx([0.18, 0.06])
    assert "puts the stability limit at 0.9" in attempts[0]["outcome"]
    assert attempts[1]["outcome"] == "ok"
    assert out["experiment"]["loop_gain"] == pytest.approx(0.06)
    assert "gave an unstable model at 0.18 x" in out["experiment"]["reason"]
    (summary,) = list_runs(archive)
    run = read_run(summary.path)
    assert run.results["safe_start"]["attempts"] == attempts
    assert {"identify", "identify_2"} <= set(run.captures)
