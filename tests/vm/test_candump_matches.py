"""The run files hold exactly the frames candump saw on the SocketCAN channel.

Runs inside the VM from ``tests/vm/vcan-e2e.sh``, which points
``SERVOTUNE_CANDUMP_LOG`` at a ``candump -L`` log of the whole session and
``SERVOTUNE_CANDUMP_RUNS`` at the archive its commands wrote; skips otherwise.
Over SocketCAN every frame reaches the host's socket and candump's with one
kernel time stamp, so within each run's span the two must agree frame for
frame: a frame missing from the run means the host dropped it, an extra one
means the run recorded something that never was on the bus.

``SERVOTUNE_CANDUMP_LOG=log SERVOTUNE_CANDUMP_RUNS=dir pytest tests/vm`` also
checks a kept log and archive afterwards (``SERVOTUNE_VM_KEEP``, run-vcan.sh).
"""

from __future__ import annotations

import collections
import os
from pathlib import Path

import can
import pytest

from tuner.archive import read_run

LOG = os.environ.get("SERVOTUNE_CANDUMP_LOG")
RUNS = os.environ.get("SERVOTUNE_CANDUMP_RUNS")
#: candump prints microseconds (truncated); a float time stamp near 1.7e9 s is good to 0.4 us.
STAMP_TOLERANCE_S = 2e-6
SYNC_COB_ID = 0x80

pytestmark = pytest.mark.skipif(
    not (LOG and RUNS),
    reason="set SERVOTUNE_CANDUMP_LOG and SERVOTUNE_CANDUMP_RUNS (tests/vm/vcan-e2e.sh does)",
)


def _key(msg: can.Message) -> tuple[int, bool, bool, bytes]:
    return (msg.arbitration_id, msg.is_error_frame, msg.is_remote_frame, bytes(msg.data))


def _from_drive(node: int) -> set[int]:
    """COB-IDs the drive sends: EMCY, TPDO 1-4, SDO response, heartbeat."""
    return {0x80 + node, 0x580 + node, 0x700 + node} | {0x180 + 0x100 * i + node for i in range(4)}


@pytest.fixture(scope="module")
def candump() -> list[can.Message]:
    assert LOG is not None
    frames = list(can.CanutilsLogReader(LOG))
    assert frames, f"candump logged nothing in {LOG}"
    return frames


@pytest.fixture(scope="module")
def run_paths() -> list[Path]:
    assert RUNS is not None
    paths = sorted(Path(RUNS).rglob("*.mcap"))
    assert paths, f"no run files under {RUNS}"
    return paths


def test_every_command_left_a_complete_run(run_paths: list[Path]) -> None:
    commands = {read_run(p).command for p in run_paths}
    assert {"identify", "apply", "verify"} <= commands
    assert all(read_run(p).status == "ok" for p in run_paths)


def _by_key(frames: list[can.Message]) -> dict[tuple[int, bool, bool, bytes], list[float]]:
    out: dict[tuple[int, bool, bool, bytes], list[float]] = collections.defaultdict(list)
    for m in frames:
        out[_key(m)].append(m.timestamp)
    return {k: sorted(v) for k, v in out.items()}


def test_run_frames_are_the_frames_candump_saw(
    candump: list[can.Message], run_paths: list[Path]
) -> None:
    for path in run_paths:
        run = read_run(path, frames=True)
        frames = run.frames
        assert frames, f"{run.name} holds no frames"
        # Arrival order is not time order: with two CPUs the kernel may hand the host its
        # own echoed request after the drive's answer. Compare by time stamp instead.
        t0 = min(m.timestamp for m in frames)
        t1 = max(m.timestamp for m in frames)
        seen = [
            m for m in candump if t0 - STAMP_TOLERANCE_S <= m.timestamp <= t1 + STAMP_TOLERANCE_S
        ]
        ours, theirs = _by_key(frames), _by_key(seen)
        missing = {k: len(v) - len(ours.get(k, [])) for k, v in theirs.items()}
        extra = {k: len(v) - len(theirs.get(k, [])) for k, v in ours.items()}
        assert not {k: n for k, n in missing.items() if n > 0}, f"{run.name}: not recorded"
        assert not {k: n for k, n in extra.items() if n > 0}, f"{run.name}: never on the bus"
        # The same kernel time stamp on both sockets, frame for frame.
        worst_s = max(abs(a - b) for k in ours for a, b in zip(ours[k], theirs[k], strict=True))
        assert worst_s <= STAMP_TOLERANCE_S, f"{run.name}: time stamps {worst_s:.2e} s apart"
        assert len(frames) == len(seen)


def test_directions_follow_the_cob_ids(run_paths: list[Path]) -> None:
    # Every frame sent on this machine comes in flagged local (vcan or not): the host must
    # tell its own frames from the drive's by COB-ID, not by python-can's is_rx.
    for path in run_paths:
        run = read_run(path, frames=True)
        assert run.node is not None
        drive_ids = _from_drive(run.node)
        wrong = [m for m in run.frames if m.is_rx != (m.arbitration_id in drive_ids)]
        assert not wrong, f"{run.name}: {len(wrong)} frames with the wrong direction"
        assert any(m.is_rx for m in run.frames) and any(not m.is_rx for m in run.frames)


def test_experiments_recorded_their_kernel_sync(run_paths: list[Path]) -> None:
    # SYNC comes from the kernel's broadcast manager, not from python's send(): it must be
    # in the run all the same, at least one per captured sample.
    checked = 0
    for path in run_paths:
        run = read_run(path, frames=True)
        samples = sum(c.n_samples for c in run.captures.values())
        if samples == 0:
            continue
        syncs = sum(1 for m in run.frames if m.arbitration_id == SYNC_COB_ID)
        assert syncs >= samples, f"{run.name}: {syncs} SYNCs for {samples} samples"
        checked += 1
    assert checked >= 2  # identify and verify


def test_lost_cycles_are_reported(
    run_paths: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    # Real time under software emulation: the figure goes into the log of the CI run.
    figures = []
    for path in run_paths:
        run = read_run(path)
        for name, result in run.results.items():
            if "lost_cycles" in result:
                samples = sum(c.n_samples for c in run.captures.values())
                figures.append(f"{run.command}/{name} {result['lost_cycles']} of {samples}")
    assert figures
    with capsys.disabled():
        print(f"\nlost cycles: {'; '.join(figures)}")
