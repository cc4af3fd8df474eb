"""An experiment's samples reach the run file block by block, as they arrive."""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cia402.experiment import SafetyLimits
from drivers.errors import SafetyAbortError
from tuner.archive import RunWriter, read_run, recover_run
from tuner.archive.writer import ArchiveWriteError

from .conftest import owned_sim

FLUSH_INTERVAL_S = 0.1
BLOCK = 100


def _excitation(n: int) -> np.ndarray:
    return 0.05 * np.sin(2 * np.pi * 40.0 * np.arange(n) * 1e-3)


def test_blocks_join_to_the_capture_and_a_killed_run_keeps_them(tmp_path: Path) -> None:
    n = 1250
    snapshot = tmp_path / "at-kill.mcap"
    seen: list[dict[str, np.ndarray]] = []
    with (
        owned_sim(tmp_path) as (drive, _virtual),
        RunWriter.create(
            tmp_path / "runs", "identify", 1, [], flush_interval_s=FLUSH_INTERVAL_S
        ) as run,
        run.capture_sink("identify", drive.sample_period_s, {"excitation": "sine"}) as sink,
    ):

        def on_block(block: dict[str, np.ndarray]) -> None:
            seen.append({k: v.copy() for k, v in block.items()})
            sink(block)
            if len(seen) == 6:
                # What a kill -9 right now leaves: the file as the OS has it, once the
                # flush interval has passed (the experiment waits meanwhile).
                time.sleep(3 * FLUSH_INTERVAL_S)
                shutil.copy(run.path, snapshot)

        with drive.experiment("velocity", SafetyLimits(torque_nm=0.5)) as ex:
            capture = ex.run(
                target_velocity_rad_s=np.full(n, 2.0),
                torque_offset_nm=_excitation(n),
                on_block=on_block,
                block_cycles=BLOCK,
            )
    assert [len(b["t_s"]) for b in seen] == [BLOCK] * 12 + [50]
    arrays = {k: v for k, v in capture.to_dict().items() if isinstance(v, np.ndarray)}
    assert set(seen[0]) == set(arrays)
    for name, column in arrays.items():  # the blocks joined are the capture, dtypes too
        joined = np.concatenate([b[name] for b in seen])
        assert joined.dtype == column.dtype
        np.testing.assert_array_equal(joined, column)
    assert capture.lost_count == 0 and np.ptp(capture.speed_rad_s) > 0.5

    whole = read_run(run.path).captures["identify"]
    assert whole.meta == {"excitation": "sine"}
    for name, column in arrays.items():
        np.testing.assert_array_equal(whole.signals[name], column)
        assert whole.signals[name].dtype == column.dtype

    # The "killed" copy holds the six blocks handed over before it, and nothing made up.
    recovered = read_run(recover_run(snapshot)).captures["identify"]
    assert recovered.n_samples == 6 * BLOCK
    for name, column in arrays.items():
        np.testing.assert_array_equal(recovered.signals[name], column[: 6 * BLOCK])


def test_a_failing_experiment_hands_over_what_it_received(tmp_path: Path) -> None:
    blocks: list[int] = []
    with (
        owned_sim(tmp_path) as (drive, _virtual),
        pytest.raises(SafetyAbortError, match=r"left the window") as caught,
        drive.experiment("torque", SafetyLimits(speed_rad_s=5.0, torque_nm=0.5)) as ex,
    ):
        ex.run(
            target_torque_nm=0.5,
            n_cycles=3000,
            on_block=lambda b: blocks.append(len(b["t_s"])),
            block_cycles=4,
        )
    match = re.search(r"at cycle (\d+)", str(caught.value))
    assert match is not None
    tripped = int(match.group(1))
    assert 0 < tripped < 3000
    # Every cycle before the trip was handed over, full blocks then the partial rest.
    assert len(blocks) >= 2 and all(b == 4 for b in blocks[:-1]) and 0 < blocks[-1] <= 4
    assert sum(blocks) == tripped


def test_a_full_disk_stops_the_experiment_with_the_archive_error(tmp_path: Path) -> None:
    calls: list[int] = []

    def full(block: dict[str, Any]) -> None:
        calls.append(len(block["t_s"]))
        if len(calls) == 2:
            raise ArchiveWriteError("cannot write run file x.mcap: No space left on device")

    with owned_sim(tmp_path) as (drive, _virtual):
        with (
            pytest.raises(ArchiveWriteError, match="No space left"),
            drive.experiment("velocity") as ex,
        ):
            ex.run(target_velocity_rad_s=np.full(1000, 1.0), on_block=full, block_cycles=BLOCK)
        assert calls == [BLOCK, BLOCK]  # not called again after it failed
        assert drive.cia402_state == "SWITCH ON DISABLED"
