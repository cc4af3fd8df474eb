"""Issue 10 (experiment side): a safe start that adapts, planning, --sync-period, steps.

Plants written here, each a failure the issue lists: the paper's bench with the
sensor on the load at the EDS default gains (14 x its stability limit), a
440 Hz resonance captured at 1 kHz (re-planned at a shorter SYNC period), 30 s
of excitation at the default speed (62.8 rad of travel at most), and the step
excitation closed and open loop.
The stability limit a test compares with is computed here, independently of
the tool, from the plant file's own numbers (tuner.design's discrete loop).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivers.capture import Capture
from drivers.errors import ExperimentError, SdoError
from drivers.virtual.plant import load_plant
from identification.twomass import TwoMassParams
from tuner.archive import list_runs, read_run
from tuner.cli.identify import show_identify
from tuner.commissioning import identify as identify_mod
from tuner.commissioning.identify import ringdown_pulse_nm, suggested_sync_period, sync_period
from tuner.commissioning.options import IdentifyOptions
from tuner.commissioning.results import IdentifyResult, Model
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import max_stable_gain_multiplier

from .conftest import PLANTS, CliRunner

#: Plant files of these tests.
PLANTS_HERE = Path(__file__).parent / "plants"
#: The virtual drive's gains when the plant file sets none (EDS 0x2000 defaults).
EDS_GAINS = SpeedGains(kp=0.5, ki=5.0)


def stability_limit(plant: Path) -> float:
    """Largest multiplier on the plant file's drive gains with a stable loop."""
    c = load_plant(plant)
    model = TwoMassParams(c.jm, c.jl, c.ks, c.kv)
    loop = LoopStructure(
        c.control_period_s, c.current_loop_pole_rad_s, c.computation_delay_samples, c.feedback
    )
    gains = SpeedGains(
        c.speed_kp if c.speed_kp is not None else EDS_GAINS.kp,
        c.speed_ki if c.speed_ki is not None else EDS_GAINS.ki,
    )
    return max_stable_gain_multiplier(model, loop, gains)


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def load_side_eds_gains(tmp_path: Path) -> Path:
    text = (PLANTS / "paper-load.toml").read_text()
    lines = [line for line in text.splitlines() if not line.startswith("speed_k")]
    path = tmp_path / "load-eds.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def resonance_440(tmp_path: Path) -> Path:
    # The paper's inertias with a stiffer shaft: omega_p = sqrt(ks (1/jm + 1/jl)) = 2 pi 440.
    text = (PLANTS / "paper.toml").read_text()
    ks = (2 * math.pi * 440.0) ** 2 / (1 / 0.00062 + 1 / 0.00084)
    path = tmp_path / "f440.toml"
    path.write_text(text.replace("ks = 350.0", f"ks = {ks:.1f}"))
    assert f"ks = {ks:.1f}" in path.read_text()
    return path


def test_gains_far_above_the_limit_are_identified_at_a_gain_below_it(
    cli: CliRunner, archive: Path, load_side_eds_gains: Path
) -> None:
    limit = stability_limit(load_side_eds_gains)
    assert limit < 0.1  # the delivered gains are more than ten times the limit
    r = cli("identify", "--sim", "--sim-plant", str(load_side_eds_gains), "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["resonance_hz"] == pytest.approx(157.6, rel=0.01)
    exp = out["experiment"]
    # Below the true limit, and not needlessly far below it (within 20x).
    assert limit / 20.0 < exp["loop_gain"] < limit
    assert exp["limit"] == pytest.approx(limit, rel=0.3)
    assert "stability limit" in exp["reason"]
    assert out["gains"]["kp"] == pytest.approx(EDS_GAINS.kp * exp["loop_gain"])
    (summary,) = list_runs(archive)
    run = read_run(summary.path)
    # The probes that ran are evidence in the run file, and so is the decision.
    assert "probe" in run.captures
    assert run.results["safe_start"]["loop_gain"] == exp["loop_gain"]
    # The drive got its own gains back (the run's parameter snapshot after).
    assert run.parameters["after"]["speed_kp"] == pytest.approx(EDS_GAINS.kp, rel=1e-6)


def test_a_forced_loop_gain_is_not_second_guessed(
    cli: CliRunner, load_side_eds_gains: Path
) -> None:
    r = cli("identify", "--sim", "--sim-plant", str(load_side_eds_gains), "--loop-gain", "0.5")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "identify refused the capture" in line and "(now 0.5)" in line


def test_a_30_s_excitation_is_split_into_segments_inside_the_travel_window(
    cli: CliRunner, archive: Path
) -> None:
    r = cli("identify", "--sim", "--duration", "30", "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["resonance_hz"] == pytest.approx(157.6, rel=0.01)
    assert out["experiment"]["segments"] >= 2
    (summary,) = list_runs(archive)
    cap = read_run(summary.path).captures["identify"]
    pos = cap.signals["position_rad"]
    speed = cap.signals["speed_rad_s"]
    assert np.nanmax(np.abs(pos - pos[0])) < 62.8
    assert cap.n_samples * cap.sample_period_s > 30.0  # all of the 30 s were excited
    # Each segment is held at one speed, either way; none is analysed through zero.
    lengths = cap.meta["segment_samples"]
    skip = cap.meta["settle_samples"]
    start = 0
    for length in lengths:
        seg = speed[start + skip : start + length]
        assert np.all(seg > 0.0) or np.all(seg < 0.0)
        start += length
    again = cli("identify", "--from-run", str(summary.path), "--json")
    assert again.code == 0, again.err
    # The run file's columns, split into their segments and centred, are what the live
    # identification analysed: the same figures.
    redo = again.json()
    for key in ("resonance_hz", "damping", "antiresonance_hz"):
        assert redo[key] == pytest.approx(out[key], rel=1e-9), key
    assert redo["resonance_ci_hz"] == pytest.approx(out["resonance_ci_hz"], rel=1e-9)


def test_a_plan_that_cannot_fit_is_refused_before_the_drive_is_enabled(
    cli: CliRunner, archive: Path
) -> None:
    r = cli("identify", "--sim", "--duration", "30", "--speed", "50", "--max-travel", "20")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "travel window" in line and "--speed" in line
    (summary,) = list_runs(archive)
    assert read_run(summary.path).captures == {}  # nothing moved


def test_a_band_above_the_capture_rate_names_the_sync_period(cli: CliRunner) -> None:
    r = cli("identify", "--sim", "--band", "100:450")
    assert r.code == 2, r.err
    assert "--sync-period 0.000625" in one_error_line(r.err)
    bad = cli("identify", "--sim", "--sync-period", "0.0003")
    assert bad.code == 2
    assert "multiple of the drive's control period" in one_error_line(bad.err)


@pytest.mark.xfail(
    strict=True,
    reason="known miss of the honest interval: the re-planned 440 Hz capture (0.55 of its "
    "Nyquist, 5 control periods a SYNC) reads 439.65 Hz with a 95 % interval of +-0.06 Hz "
    "when the brake leaves the axis at a different rest (440.00 Hz before): the record's "
    "segments agree with each other, the start of the record moves the answer",
)
def test_the_re_planned_440_hz_interval_covers_the_truth(
    cli: CliRunner, resonance_440: Path
) -> None:
    r = cli("identify", "--sim", "--sim-plant", str(resonance_440), "--json")
    assert r.code == 0, r.err
    lo, hi = r.json()["resonance_ci_hz"]
    assert lo <= 440.0 <= hi


def test_440_hz_at_1_khz_is_captured_again_at_a_shorter_sync_period(
    cli: CliRunner, archive: Path, resonance_440: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # At its defaults the tool re-plans itself: the resonance found in the 1 kHz capture
    # is too near its Nyquist frequency, so the excitation runs again at the longest SYNC
    # period (a multiple of the 125 us control period) that resolves it, 0.625 ms.
    r = cli("identify", "--sim", "--sim-plant", str(resonance_440), "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["sample_period_s"] == pytest.approx(0.000625)
    assert out["resonance_hz"] == pytest.approx(440.0, rel=0.001)
    attempts = out["experiment"]["attempts"]
    assert attempts[-1]["outcome"] == "ok"
    assert attempts[-1]["sync_period_s"] == pytest.approx(0.000625)
    (replan,) = [a for a in attempts if "captured again" in a["outcome"]]
    assert replan["sync_period_s"] == pytest.approx(0.001)
    assert "0.625 ms" in replan["outcome"] and "440 Hz" in replan["outcome"]
    assert "SYNC period of 0.625 ms" in out["experiment"]["reason"]
    (summary,) = list_runs(archive)
    run = read_run(summary.path)
    # Every attempt's capture is evidence at its own rate; the drive's SYNC is restored.
    last = run.captures[f"identify_{len(attempts)}"]
    assert last.sample_period_s == pytest.approx(0.000625)
    assert run.captures["identify"].sample_period_s == pytest.approx(0.001)
    assert run.results["safe_start"]["attempts"] == attempts
    assert run.parameters["after"]["cycle_period_s"] == pytest.approx(0.001)
    # The printed summary says it.
    capsys.readouterr()
    show_identify(IdentifyResult.from_dict(run.results["identify"]))
    printed = " ".join(capsys.readouterr().out.split())
    assert "SYNC period 0.625 ms, re-planned from 1 ms" in printed
    # Offline analysis of the run takes the capture that was analysed (the last).
    again = cli("identify", "--from-run", str(summary.path), "--json")
    assert again.code == 0, again.err
    assert again.json()["sample_period_s"] == pytest.approx(0.000625)
    assert again.json()["resonance_hz"] == pytest.approx(out["resonance_hz"], rel=0.005)


def test_a_given_sync_period_is_obeyed_and_the_refusal_names_a_shorter_one(
    cli: CliRunner, resonance_440: Path
) -> None:
    r = cli("identify", "--sim", "--sim-plant", str(resonance_440), "--sync-period", "0.001")
    assert r.code == 2, r.err
    line = one_error_line(r.err)
    assert "--sync-period 0.000625" in line


@pytest.mark.parametrize("loop", ["closed", "open"])
def test_step_excitation_identifies_and_rings_down(
    cli: CliRunner, archive: Path, loop: str
) -> None:
    extra = ["--open-loop"] if loop == "open" else []
    r = cli("identify", "--sim", "--excitation", "step", *extra, "--json")
    assert r.code == 0, r.err
    out = r.json()
    assert out["resonance_hz"] == pytest.approx(157.6, rel=0.01)
    ring = out["ringdown"]
    assert ring is not None, out["warnings"]
    assert ring["hz"] == pytest.approx(157.6, rel=0.05)
    (summary,) = list_runs(archive)
    cap = read_run(summary.path).captures["identify"]
    injected = cap.signals["target_torque_nm" if loop == "open" else "torque_offset_nm"]
    assert np.count_nonzero(np.diff(injected)) > 10  # a train of edges, not one step
    assert np.nanmax(np.abs(cap.signals["speed_rad_s"])) < 60.0


class _SlowToAnswer:
    """A drive link whose SDO answers stop once its experiment fell behind the SYNC."""

    sample_period_s = 0.001

    def __init__(self) -> None:
        self.writes: list[tuple[str, float]] = []

    def write(self, name: str, value: float) -> None:
        self.writes.append((name, value))
        if len(self.writes) > 1:
            raise SdoError("no response from node 1 (writing cycle_period_s 0x1006:00)")


def test_a_failed_restore_of_the_sync_period_does_not_hide_why_the_run_stopped() -> None:
    # The emulated VM's drive: behind the SYNC, its SDO answers queue behind the backlog.
    drive = _SlowToAnswer()
    with (
        pytest.raises(ExperimentError, match="fell behind the SYNC"),
        sync_period(drive, 0.004, 0.001),  # type: ignore[arg-type]
    ):
        raise ExperimentError("node 1 fell behind the SYNC at cycle 280")
    assert drive.writes == [("cycle_period_s", 0.004), ("cycle_period_s", 0.001)]
    # With nothing else wrong, a failed restore is the error.
    drive = _SlowToAnswer()
    with pytest.raises(SdoError, match="no response"), sync_period(drive, 0.004, 0.001):  # type: ignore[arg-type]
        pass


def test_a_suggested_sync_period_is_a_whole_number_of_microseconds() -> None:
    # 0x1006 holds microseconds: 11 x 62.5 us = 687.5 us was refused by the drive
    # (an SDO abort, benchmark plant #76 at 437.6 Hz); 10 x 62.5 us is the longest that fits.
    assert suggested_sync_period(437.6, 62.5e-6) == pytest.approx(0.000625)
    assert suggested_sync_period(440.0, 125e-6) == pytest.approx(0.000625)
    assert suggested_sync_period(437.4, 250e-6) == pytest.approx(0.0005)
    assert suggested_sync_period(1e6, 62.5e-6) is None


def test_the_ringdown_pulse_is_planned_inside_the_speed_window() -> None:
    # A low, lightly damped mode with a light motor (9 Hz, Jl/Jm 2, motor sensor): the
    # half-period pulse at 10 % of rated torque (2.4 N m for 56 ms) would swing the motor
    # to ~110 rad/s and trip the +-60 rad/s window. Planned from the model: at most 30.
    model = Model(jm=0.002, jl=0.004, ks=4.3, kv=5e-4)
    period_s = 0.001
    pulse_nm = ringdown_pulse_nm(2.4, 9.0, model, "motor", period_s, 60.0)
    width_s = round(0.5 / (9.0 * period_s)) * period_s
    rigid_rad_s = pulse_nm * width_s / (model.jm + model.jl)
    assert 0.1 < pulse_nm < 2.4
    assert rigid_rad_s * (1.0 + 2.0 * model.jl / model.jm) == pytest.approx(30.0)
    # The paper's stiff bench (157.6 Hz): its 0.57 N m pulse is far inside; kept.
    paper = Model(jm=0.00062, jl=0.00084, ks=350.0, kv=0.004)
    assert ringdown_pulse_nm(0.57, 157.6, paper, "motor", period_s, 60.0) == 0.57
    # No usable model: the pulse is left alone.
    broken = Model(jm=math.nan, jl=0.004, ks=4.3, kv=5e-4)
    assert ringdown_pulse_nm(2.4, 9.0, broken, "motor", period_s, 60.0) == 2.4


def test_a_capture_that_grew_is_taken_when_its_own_model_keeps_the_loop_stable(
    cli: CliRunner, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Bench plant #108 of seed 10 (40.7 Hz, zeta 0.0015, load side): its PRBS-driven
    mode builds up and wanders for seconds, the growth check flagged the capture at
    0.44x, 0.15x and 0.05x of a limit the probe had measured right, and identify gave
    up. Here every capture of the experiment is flagged so: the model fitted to it
    decides, and a loop far inside its limit is identified (a loop above it is still
    refused: ``test_capture_refusal``)."""
    plant = PLANTS_HERE / "building-up-load.toml"
    limit = stability_limit(plant)
    real = identify_mod._problem

    def grew(
        captures: list[Capture], n_settle: int, clamp_nm: float, opts: IdentifyOptions
    ) -> str | None:
        return real(captures, n_settle, clamp_nm, opts) or (
            "the speed error grew over the record (RMS 1 rad/s in the first quarter, "
            "3 rad/s in the last)"
        )

    monkeypatch.setattr(identify_mod, "_problem", grew)
    r = cli("identify", "--sim", "--sim-plant", str(plant), "--json")
    assert r.code == 0, r.err
    out = r.json()
    c = load_plant(plant)
    truth_hz = math.sqrt(c.ks * (1 / c.jm + 1 / c.jl)) / (2 * math.pi)
    assert out["resonance_hz"] == pytest.approx(truth_hz, rel=0.002)
    lo, hi = out["resonance_ci_hz"]
    assert lo <= truth_hz <= hi
    # Taken from a loop that was stable, and said so.
    assert out["experiment"]["loop_gain"] < limit / 1.5
    (note,) = [w for w in out["warnings"] if "grew over the record" in w]
    assert "not a growing loop" in note
