"""apply's writes on a running axis: the bus order, and what the torque demand does.

The axis is enabled and its speed loop holds 5 rad/s while apply writes; after
every SDO write the test runs the speed loop for a few SYNC cycles (the gap an
SDO round trip leaves on a busy bus) and keeps the torque demand the drive
reports in its TPDOs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cia402 import Drive, SafetyLimits
from drivers.errors import DriveError, SdoError
from tests.drivers.conftest import owned_sim
from tuner.archive import RunWriter, read_run
from tuner.commissioning.apply import run_apply, run_revert
from tuner.commissioning.drive_state import (
    compensator_writes,
    ordered_writes,
    snapshot,
    write_parameters,
)
from tuner.commissioning.identify import run_identify
from tuner.commissioning.options import DesignOptions, IdentifyOptions
from tuner.commissioning.results import IdentifyResult
from tuner.design.compensators import NotchCompensator
from tuner.errors import TuningError

SPEED_RAD_S = 5.0
#: SYNC cycles (1 ms each) the speed loop runs after each write.
GAP_CYCLES = 10
#: The drive's own torque limit stays as high as the plant's (24 N m): this test
#: shows what the write order does, not what a clamp would hide.
WIDE = SafetyLimits(torque_nm=20.0)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Drive, Any, IdentifyResult]]:
    tmp = tmp_path_factory.mktemp("safe-writes")
    with owned_sim(tmp) as (drive, virtual):
        with RunWriter.create(tmp / "runs", "identify", drive.node_id) as run:
            ident = run_identify(drive, run, IdentifyOptions(duration_s=2.0))
        yield drive, virtual, ident


class Replay:
    """Patches ``drive.write`` so that the speed loop runs after every write."""

    def __init__(self, drive: Drive, ex: Any) -> None:
        self.drive, self.ex = drive, ex
        self.names: list[str] = []
        self.peak_nm: list[float] = []
        self._write = drive.write

    def __call__(self, name: str, value: float) -> None:
        self._write(name, value)
        self.names.append(name)
        cap = self.ex.run(target_velocity_rad_s=SPEED_RAD_S, n_cycles=GAP_CYCLES)
        self.peak_nm.append(float(np.nanmax(np.abs(cap.torque_demand_nm))))


def with_axis_running(
    drive: Drive, action: Callable[[], Any]
) -> tuple[Replay, BaseException | None]:
    """Run ``action`` with the axis enabled at 5 rad/s and the loop running between writes."""
    error: BaseException | None = None
    with drive.experiment("velocity", WIDE) as ex:
        ex.run(target_velocity_rad_s=np.linspace(0.0, SPEED_RAD_S, 300))
        ex.run(target_velocity_rad_s=SPEED_RAD_S, n_cycles=200)
        replay = Replay(drive, ex)
        drive.write = replay  # type: ignore[method-assign]
        try:
            action()
        except DriveError as exc:  # a trip or a window left: that is the finding
            error = exc
        finally:
            del drive.write
    return replay, error


def notch_of(drive: Drive, ident: IdentifyResult, tmp_path: Path) -> NotchCompensator:
    with RunWriter.create(tmp_path, "apply", drive.node_id) as run:
        result = run_apply(drive, run, ident, DesignOptions(compensator="notch"), dry_run=True)
    assert result.notch is not None
    k = result.notch
    return NotchCompensator(
        k1=k["K1"], k2=k["K2"], k3=k["K3"], k4=k["K4"], k5=k["K5"],
        frequency_hz=float("nan"), zeta_z=float("nan"), zeta_p=float("nan"),
        sample_period_s=125e-6,
    )  # fmt: skip


def reset_compensator(drive: Drive) -> None:
    """No compensator, and the notch coefficients at the drive's defaults (a pass-through)."""
    defaults = zip((f"notch_k{i}" for i in range(1, 6)), (0.0, 0.0, 1.0, 0.0, 0.0), strict=True)
    write_parameters(drive, [("compensator_type", 0.0), *defaults])


def test_apply_on_a_running_axis_keeps_the_torque_demand_small(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path
) -> None:
    drive, _virtual, ident = sim
    reset_compensator(drive)
    rated = drive.rated_torque_nm
    results = []

    def apply() -> None:
        with RunWriter.create(tmp_path, "apply", drive.node_id) as run:
            results.append(run_apply(drive, run, ident, DesignOptions(compensator="notch")))

    replay, error = with_axis_running(drive, apply)
    assert error is None, error
    # The bus order from no compensator: K1..K5 (the stage is off already), stage on last.
    notch = [f"notch_k{i}" for i in range(1, 6)]
    assert replay.names == [*notch, "compensator_type"]
    result = results[0]
    assert [w.name for w in result.writes] == replay.names
    assert result.writes[-1].new == 2.0
    assert max(replay.peak_nm) < 0.05 * rated, replay.peak_nm
    peaks = list(replay.peak_nm)
    # Reverting on the running axis: the same order, the same small demand.
    apply_run = read_run(result_path(tmp_path))

    def revert() -> None:
        with RunWriter.create(tmp_path, "apply", drive.node_id) as run:
            run_revert(drive, run, apply_run)

    replay, error = with_axis_running(drive, revert)
    assert error is None, error
    # From a running notch: stage off first, then the old coefficients back.
    assert replay.names == ["compensator_type", *notch]
    peaks = [*peaks, *replay.peak_nm]
    print(f"apply and revert on the running axis: peaks up to {max(peaks):.3f} N m")
    assert max(replay.peak_nm) < 0.05 * rated, replay.peak_nm
    assert round(drive.read("compensator_type")) == 0


def test_a_new_notch_over_a_running_one_switches_the_stage_off_first(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path
) -> None:
    drive, _virtual, ident = sim
    reset_compensator(drive)
    with RunWriter.create(tmp_path, "apply", drive.node_id) as run:
        run_apply(drive, run, ident, DesignOptions(compensator="notch"))
    results = []

    def apply_again() -> None:
        wider = DesignOptions(compensator="notch", allowance=0.15, notch_damping=0.3)
        with RunWriter.create(tmp_path, "apply", drive.node_id) as run:
            results.append(run_apply(drive, run, ident, wider))

    replay, error = with_axis_running(drive, apply_again)
    assert error is None, error
    notch = [f"notch_k{i}" for i in range(1, 6)]
    assert replay.names == ["compensator_type", *notch, "compensator_type"]
    writes = results[0].writes
    assert [w.name for w in writes] == replay.names
    assert (writes[0].old, writes[0].new) == (2.0, 0.0)
    assert (writes[-1].old, writes[-1].new) == (0.0, 2.0)
    assert max(replay.peak_nm) < 0.05 * drive.rated_torque_nm, replay.peak_nm
    reset_compensator(drive)


def result_path(archive: Path) -> Path:
    runs = [p for p in sorted(archive.glob("*.mcap")) if "apply" in read_run(p).results]
    return [p for p in runs if not read_run(p).results["apply"]["dry_run"]][-1]


def test_a_write_refused_midway_restores_the_backup(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    drive, _virtual, ident = sim
    reset_compensator(drive)
    before = snapshot(drive)
    real = drive.write
    calls: list[str] = []

    def flaky(name: str, value: float) -> None:
        calls.append(name)
        if len(calls) == 3:  # stage off, K1, then K2 is refused
            raise SdoError(f"writing {name}: SDO abort 0x06090030 (value range exceeded)")
        real(name, value)

    monkeypatch.setattr(drive, "write", flaky)
    with RunWriter.create(tmp_path, "apply", drive.node_id) as run, pytest.raises(SdoError):
        run_apply(drive, run, ident, DesignOptions(compensator="notch"))
    monkeypatch.undo()
    after = snapshot(drive)
    for name in ("compensator_type", "notch_k1", "notch_k2"):
        assert after[name] == pytest.approx(before[name], rel=1e-6), name


def test_a_failed_restore_says_which_values_are_unknown(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    drive, _virtual, ident = sim
    reset_compensator(drive)
    real = drive.write
    calls: list[str] = []

    def dying(name: str, value: float) -> None:
        calls.append(name)
        if len(calls) >= 3:  # the link dies after two writes
            raise SdoError(f"writing {name}: no SDO response")
        real(name, value)

    monkeypatch.setattr(drive, "write", dying)
    run = RunWriter.create(tmp_path, "apply", drive.node_id)
    with run, pytest.raises(DriveError) as err:
        run_apply(drive, run, ident, DesignOptions(compensator="notch"))
    monkeypatch.undo()
    text = str(err.value)
    assert "now unknown" in text
    assert "notch_k1" in text and "compensator_type" in text
    reset_compensator(drive)


def test_gain_writes_keep_the_smaller_integral_between_the_two_writes() -> None:
    present = {"speed_kp": 0.5, "speed_ki": 5.0}
    raising = ordered_writes({"speed_kp": 1.0, "speed_ki": 10.0}, present)
    lowering = ordered_writes({"speed_kp": 0.25, "speed_ki": 2.5}, present)
    assert [n for n, _ in raising] == ["speed_kp", "speed_ki"]
    assert [n for n, _ in lowering] == ["speed_ki", "speed_kp"]
    # The intermediate state: one endpoint's Kp and the smaller of the two Ki.
    for writes in (raising, lowering):
        state = dict(present)
        state[writes[0][0]] = writes[0][1]
        assert state["speed_ki"] == min(present["speed_ki"], dict(writes)["speed_ki"])


def test_tuning_error_on_read_back_mismatch_is_raised(
    sim: tuple[Drive, Any, IdentifyResult], monkeypatch: pytest.MonkeyPatch
) -> None:
    drive, _virtual, _ident = sim
    monkeypatch.setattr(drive, "read", lambda name: 0.123)
    with pytest.raises(TuningError, match="reads back"):
        write_parameters(drive, [("notch_k1", 1.5)])


def test_coefficients_are_only_ever_written_with_the_stage_off() -> None:
    notch = {"notch_k1": 1.87, "notch_k2": 0.9, "compensator_type": 2.0}
    for present in ({}, {"compensator_type": 2.0}, {"compensator_type": 1.0}):
        writes = ordered_writes(notch, present)
        assert writes[0] == ("compensator_type", 0.0)
        assert writes[-1] == ("compensator_type", 2.0)
    # The stage is off already: no "off" write; switching to none: no second write.
    assert ordered_writes(notch, {"compensator_type": 0.0})[0] == ("notch_k1", 1.87)
    to_none = ordered_writes({"notch_k1": 0.0, "compensator_type": 0.0}, {"compensator_type": 2.0})
    assert to_none == [("compensator_type", 0.0), ("notch_k1", 0.0)]


# Last: it leaves the axis of the shared drive coasting.
def test_the_old_order_would_have_driven_the_torque_to_the_limit(
    sim: tuple[Drive, Any, IdentifyResult], tmp_path: Path
) -> None:
    drive, _virtual, ident = sim
    reset_compensator(drive)
    comp = notch_of(drive, ident, tmp_path)
    wanted = compensator_writes(comp)
    # What apply did before: the new type first, then K1..K5 one by one.
    old: Sequence[tuple[str, float]] = [
        ("compensator_type", wanted["compensator_type"]),
        *((n, v) for n, v in wanted.items() if n != "compensator_type"),
    ]
    # The new order, from the same state, stays quiet...
    replay, error = with_axis_running(drive, lambda: write_parameters(drive, wanted))
    assert error is None, error
    assert max(replay.peak_nm) < 0.05 * drive.rated_torque_nm, replay.peak_nm
    reset_compensator(drive)
    # ...the old one does not (it trips the drive or drives the torque to its limit).
    replay, error = with_axis_running(drive, lambda: write_parameters(drive, old))
    tripped = error is not None
    print(f"old order: peaks {replay.peak_nm} N m, error {error}")
    assert tripped or max(replay.peak_nm) > 0.5 * drive.rated_torque_nm, replay.peak_nm
    reset_compensator(drive)
