"""apply on a drive that has no torque-reference filter, over a real CANopen bus.

The virtual drive answers as such a drive when apply is told so
(``filters=NoTorqueFilter()``, what a profile without a ``[torque_filter]`` table
gives): apply writes the speed-loop gains alone, and refuses a compensator the
drive cannot run before it writes anything. The gains read back by SDO are the
designed ones; revert restores the old ones.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from drivers.cia402 import Drive
from drivers.errors import ProfileError
from tests.drivers.conftest import owned_sim
from tuner.archive import RunWriter, read_run
from tuner.commissioning.apply import run_apply, run_revert, second_mode
from tuner.commissioning.drive_state import snapshot
from tuner.commissioning.identify import design_interval, run_identify
from tuner.commissioning.options import DesignOptions, IdentifyOptions
from tuner.commissioning.results import IdentifyResult, Mode
from tuner.design.compensators import BiquadFilterSpec, NoTorqueFilter
from tuner.design.loop import LoopStructure, SpeedGains, detuned
from tuner.design.margins import margins
from tuner.errors import DesignError, exit_code_for


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Drive, Any, IdentifyResult]]:
    tmp = tmp_path_factory.mktemp("capability")
    with owned_sim(tmp) as (drive, virtual):
        with RunWriter.create(tmp / "runs", "identify", drive.node_id) as run:
            ident = run_identify(drive, run, IdentifyOptions(duration_s=2.0))
        yield drive, virtual, ident


@pytest.mark.parametrize(
    ("mode", "filters"),
    [
        ("fir", NoTorqueFilter()),
        ("notch", NoTorqueFilter()),
        ("fir", BiquadFilterSpec(rate_hz=8000.0)),
    ],
)
def test_a_compensator_the_drive_cannot_run_is_refused_before_any_write(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path, mode: str, filters: Any
) -> None:
    drive, _virtual, ident = sim
    before = snapshot(drive)
    with (
        pytest.raises(DesignError) as err,
        RunWriter.create(tmp_path, "apply", drive.node_id) as run,
    ):
        run_apply(drive, run, ident, DesignOptions(compensator=mode), filters=filters)
    assert exit_code_for(err.value) == 2
    assert "\n" not in str(err.value)
    assert str(err.value).startswith(f"--compensator {mode}: this drive has no ")
    assert snapshot(drive) == before
    (path,) = tmp_path.glob("*.mcap")
    assert "backup" not in read_run(path).parameters


def test_gains_alone_on_a_drive_without_a_torque_filter(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path
) -> None:
    drive, _virtual, ident = sim
    before = snapshot(drive)
    with RunWriter.create(tmp_path, "apply", drive.node_id) as run:
        result = run_apply(drive, run, ident, filters=NoTorqueFilter())
    assert result.compensator == "none"
    assert result.reason.startswith(
        "this drive has no torque-reference filter: gains tuned with the resonance "
        "uncompensated, G "
    )
    assert result.gains_only is not None
    assert set(result.written_names) == {"speed_kp", "speed_ki"}
    # What an independent SDO read finds is what was designed; nothing else changed.
    after = snapshot(drive)
    assert after["speed_kp"] == pytest.approx(result.gains_only.after.kp, rel=1e-6)
    assert after["speed_ki"] == pytest.approx(result.gains_only.after.ki, rel=1e-6)
    assert {k: v for k, v in after.items() if k not in ("speed_kp", "speed_ki")} == {
        k: v for k, v in before.items() if k not in ("speed_kp", "speed_ki")
    }
    assert after["speed_kp"] / before["speed_kp"] == pytest.approx(
        result.gains_only.multiplier, rel=1e-6
    )
    # The written gains keep 8 dB / 45 deg (the pass limits) uncompensated over the
    # design interval, by the identified model.
    model = ident.model.params()
    gains = SpeedGains(kp=after["speed_kp"], ki=after["speed_ki"])
    loop = LoopStructure.from_drive(drive.loop)
    lo, hi = design_interval(ident, DesignOptions().allowance)
    for f in (lo, model.resonance_hz, hi):
        plant = detuned(model, f / model.resonance_hz - 1.0)
        assert margins(plant, loop, gains, None).meets(8.0, 45.0), f
    # The JSON carries it; the virtual drive's keys are unchanged for FIR/notch runs.
    data = result.as_dict()
    assert data["gains_only"]["after"]["kp"] == result.gains_only.after.kp
    assert "filter_stages" not in data
    # Revert restores the gains.
    apply_run = read_run(next(tmp_path.glob("*.mcap")))
    with RunWriter.create(tmp_path / "revert", "apply", drive.node_id) as run:
        run_revert(drive, run, apply_run)
    assert snapshot(drive) == pytest.approx(before)


def test_a_second_measured_mode_gets_the_second_biquad_stage(
    sim: tuple[Drive, Any, IdentifyResult],
) -> None:
    _drive, _virtual, ident = sim
    spec = BiquadFilterSpec(rate_hz=8000.0)
    f0 = ident.model.params().resonance_hz
    assert second_mode(ident, spec) is None  # the virtual plant has one mode
    other = Mode(hz=7.7 * f0, damping=0.012, prominence_db=12.0, damping_resolved=True)
    weak = Mode(hz=5.1 * f0, damping=0.02, prominence_db=3.0, damping_resolved=True)
    near = Mode(hz=1.1 * f0, damping=0.02, prominence_db=20.0, damping_resolved=True)
    two = replace(ident, modes=(*ident.modes, near, weak, other))
    assert second_mode(two, spec) == (other.hz, other.damping)
    assert second_mode(two, BiquadFilterSpec(rate_hz=8000.0, n_stages=1)) is None
    assert second_mode(two, NoTorqueFilter()) is None
    assert second_mode(two, None) is None


def test_biquads_on_a_profile_without_their_objects_are_refused_before_any_write(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path
) -> None:
    # The virtual profile has no biquad objects: the design runs, the write is refused.
    drive, _virtual, ident = sim
    before = snapshot(drive)
    with (
        pytest.raises(ProfileError, match="lacks the objects to write a biquad") as err,
        RunWriter.create(tmp_path, "apply", drive.node_id) as run,
    ):
        run_apply(drive, run, ident, filters=BiquadFilterSpec(rate_hz=8000.0))
    assert exit_code_for(err.value) == 2
    assert "filter1_frequency_hz" in str(err.value)
    assert snapshot(drive) == before
