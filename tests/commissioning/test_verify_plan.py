"""verify plans its experiments before the axis moves, and tune verifies what apply chose.

The SYNC period given (``--sync-period``) holds for verify as for identify; a margin
whose crossing the model puts above what a capture at that period measures is refused
before verify starts (or, with ``--model-only``, rests on the model and says so); a run
that would leave the travel window is refused before anything moves.
"""

from __future__ import annotations

from pathlib import Path

from tests.commissioning.conftest import CliRunner
from tuner.archive.reader import list_runs, read_run

HERE = Path(__file__).resolve().parent
DAMPED = HERE / "plants" / "damped-shaft.toml"
#: The belt drive with a 1 ms control period (the SocketCAN VM's plant): with its
#: compensator the loop's phase crosses -180 deg near 200 Hz.
BELT_1MS = HERE.parents[0] / "vm" / "belt-1ms.toml"


def _only_run(archive: Path):  # type: ignore[no-untyped-def]
    (summary,) = list_runs(archive)
    return read_run(summary.path)


def test_tune_verifies_a_design_that_chose_no_compensator(cli: CliRunner, archive: Path) -> None:
    result = cli("tune", "--sim", "--sim-plant", str(DAMPED), "--json")
    assert "run `servotune apply` first" not in result.err
    out = result.json()
    assert out["apply"]["compensator"] == "none"
    assert out["verify"]["compensator"] == "none"
    assert result.code == (0 if out["verify"]["passed"] else 1)
    assert "open_loop" in _only_run(archive).captures


def test_a_margin_beyond_the_capture_band_is_refused_before_verify_moves(
    cli: CliRunner, archive: Path
) -> None:
    result = cli("tune", "--sim", "--sim-plant", str(BELT_1MS), "--sync-period", "0.006")
    assert result.code == 2, result.err
    (line,) = [x for x in result.err.splitlines() if x.startswith("error:")]
    assert "crossing at" in line and "a capture every 6 ms" in line
    assert "--sync-period 0.001" in line and "--model-only" in line
    run = _only_run(archive)
    assert "identify" in run.captures
    assert not {"step", "open_loop", "load_step"} & set(run.captures)


def test_model_only_verifies_at_the_sync_period_given_and_says_what_it_could_not_measure(
    cli: CliRunner, archive: Path
) -> None:
    result = cli(
        "tune", "--sim", "--sim-plant", str(BELT_1MS), "--sync-period", "0.006",
        "--model-only", "--json",
    )  # fmt: skip
    out = result.json()
    verified = out["verify"]
    assert verified["measured"]["gain_margin_db"] is None
    # The phase margin's crossing lies in the band: still measured.
    assert verified["measured"]["phase_margin_deg"] is not None
    assert verified["measured_std"]["phase_margin_deg"] > 0.0
    assert any("not measured: the model puts the gain margin" in w for w in verified["warnings"])
    run = _only_run(archive)
    # verify's experiments ran at the 6 ms SYNC asked for, and the drive's own came back
    assert run.captures["open_loop"].sample_period_s == 0.006
    assert run.captures["step"].sample_period_s == 0.006
    assert run.parameters["after"]["cycle_period_s"] == 0.001


def test_a_verify_that_would_leave_the_travel_window_is_refused_before_anything_moves(
    cli: CliRunner, archive: Path
) -> None:
    result = cli("tune", "--sim", "--duration", "16")
    assert result.code == 2, result.err
    (line,) = [x for x in result.err.splitlines() if x.startswith("error:")]
    assert "open-loop measurement would move the axis" in line
    assert "--duration of at most" in line and "travel window" in line
    assert not _only_run(archive).captures
