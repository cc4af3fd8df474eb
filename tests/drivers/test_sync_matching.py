"""Fixed-period experiments: each TPDO answer goes to the SYNC it answers (issue 13).

In the SocketCAN VM run the emulated drive answered SYNCs late, often after the
next SYNC, and fell further behind during the run; the host took its late
answers for lost cycles ("at least 21 of 2075 cycles lost"). These tests replay
such frame orders, first straight into the matcher (time stamps as the kernel
sets them), then over python-can's ``virtual`` bus with a scripted drive that
answers a cycle late, with the host's SYNC echoed as on SocketCAN.
"""

from __future__ import annotations

import contextlib
import struct
import time
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest

from drivers.cia402 import Drive, connect_drive
from drivers.cia402.experiment import BEHIND_FRACTION, Experiment, SafetyLimits, _SyncSlots
from drivers.errors import ExperimentError

from .fakenode import FakeNode, drive_objects

PERIOD_S = 0.004
COBS = (0x181, 0x281, 0x381)
Put = tuple[int, dict[int, bytes] | None]


def answer(k: int) -> list[tuple[int, bytes]]:
    """The TPDOs a drive sends for SYNC number ``k`` (each carries ``k``)."""
    return [(cob, struct.pack("<I", k)) for cob in COBS]


class Script:
    """Feeds SYNC echoes and TPDOs to a matcher in receive order, with their time stamps."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setenv("SERVOTUNE_TIME_SCALE", "1")
        self.out: list[Put] = []
        self.slots = _SyncSlots(
            first_cob=COBS[0],
            period_s=PERIOD_S,
            by_sync=True,
            put=self.out.append,
            send_next=lambda _: None,
        )

    def sync(self, k: int) -> None:
        """The echo of SYNC number ``k``, sent at ``k`` periods."""
        self.slots.on_sync(0x80, bytearray(), k * PERIOD_S)

    def tpdo(self, cob: int, k: int, t_s: float) -> None:
        """One TPDO of the answer to SYNC ``k``, stamped ``t_s``."""
        self.slots.on_tpdo(cob, bytearray(struct.pack("<I", k)), t_s)

    def answer(self, k: int, t_s: float, *, without: int | None = None) -> None:
        for cob, _ in answer(k):
            if cob != without:
                self.tpdo(cob, k, t_s)

    def matched(self) -> dict[int, int | None]:
        """Slot -> the SYNC number its answer carries (``None``: lost, or a frame missing)."""
        out: dict[int, int | None] = {}
        for slot, frames in self.out:
            values = {struct.unpack("<I", d)[0] for d in (frames or {}).values()}
            complete = frames is not None and set(frames) == set(COBS) and len(values) == 1
            out[slot] = values.pop() if complete else None
        return out


def test_answers_a_cycle_late_and_split_by_the_next_sync_are_their_own_syncs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # As recorded in the VM: the drive answers SYNC k after SYNC k+1, and the next SYNC's
    # echo arrives between the frames of one answer.
    s = Script(monkeypatch)
    syncs = 0

    def sync_up_to(k: int) -> None:
        nonlocal syncs
        while syncs <= k:
            s.sync(syncs)
            syncs += 1

    for k in range(40):
        sync_up_to(k + 1)
        t = (k + 1.3) * PERIOD_S
        s.tpdo(COBS[0], k, t)
        if k % 3 == 0:
            sync_up_to(k + 2)  # the next echo arrives between the frames of one answer
        for cob in COBS[1:]:
            s.tpdo(cob, k, t + 1e-4)
    s.tpdo(COBS[0], 40, 41.3 * PERIOD_S)  # starts the next answer: answer 39 is complete
    matched = s.matched()
    assert matched == {k: k for k in range(40)}
    assert s.slots.stale == 0 and s.slots.behind is None


def test_an_answer_received_before_its_syncs_echo_is_still_matched_to_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The kernel stamps frames when they are queued; the echo of SYNC k can be delivered
    # after the drive's answer to it (another CPU's queue).
    s = Script(monkeypatch)
    for k in range(10):
        t_sync = k * PERIOD_S
        if k == 4:
            s.answer(4, t_sync + 1e-3)
            s.sync(4)
        else:
            s.sync(k)
            s.answer(k, t_sync + 1e-3)
    s.sync(10)
    s.tpdo(COBS[0], 10, 10.2 * PERIOD_S)
    assert s.matched() == {k: k for k in range(10)}
    assert s.slots.stale == 0


def test_answers_to_syncs_before_the_run_are_dropped_not_taken_for_its_first(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = Script(monkeypatch)
    # Run 1: SYNCs 0..9, the drive two cycles behind.
    for k in range(10):
        s.sync(k)
        if k >= 2:
            s.answer(k - 2, (k + 0.5) * PERIOD_S)
    s.slots.end()
    first_run = s.matched()
    # Run 2 starts with the next echo (SYNC 10); answers to SYNCs 8 and 9 are still coming.
    second: list[Put] = []
    s.slots.begin(second.append, lambda _: None)
    for k in range(10, 30):
        s.sync(k)
        s.answer(k - 2, (k + 0.5) * PERIOD_S)
    s.tpdo(COBS[0], 28, 30.5 * PERIOD_S)
    # Answer 7 was complete only after the run had ended (the next answer starts it).
    assert first_run == {k: k for k in range(7)}
    s.out = second
    assert s.matched() == {j: 10 + j for j in range(18)}  # slot 0 is SYNC 10's answer


def test_a_frame_missing_loses_exactly_that_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    s = Script(monkeypatch)
    for k in range(30):
        s.sync(k)
        t = (k + 0.5) * PERIOD_S
        if k == 7:
            s.answer(k, t, without=COBS[1])
        elif k == 12:
            s.answer(k, t, without=COBS[0])  # its first frame: the cycle still starts
        else:
            s.answer(k, t)
    s.sync(30)
    s.tpdo(COBS[0], 30, 30.5 * PERIOD_S)
    matched = s.matched()
    assert [k for k, v in matched.items() if v is None] == [7, 12]
    assert all(matched[k] == k for k in range(30) if k not in (7, 12))


def test_a_drive_that_falls_behind_stops_the_run_instead_of_losing_cycles(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Every SYNC is answered, but each answer takes 1.1 periods: the backlog grows.
    s = Script(monkeypatch)
    late_s = s.slots.late_s
    answered = 0
    k = 0
    while s.slots.behind is None and k < 2000:
        s.sync(k)
        now_s = k * PERIOD_S
        while (answered + 1) * 1.1 * PERIOD_S <= now_s:
            s.answer(answered, (answered + 1) * 1.1 * PERIOD_S)
            answered += 1
        k += 1
    assert s.slots.behind is not None
    cycles, lateness_s = s.slots.behind
    assert BEHIND_FRACTION * late_s < lateness_s < BEHIND_FRACTION * late_s + 2 * PERIOD_S
    assert cycles == pytest.approx(lateness_s / PERIOD_S, abs=2)
    matched = s.matched()
    assert None not in matched.values()  # no late answer was counted as a lost cycle
    assert all(matched[j] == j for j in matched)


def test_a_sync_left_unanswered_longer_than_any_answer_may_take_is_lost(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = Script(monkeypatch)
    late_periods = round(s.slots.late_s / PERIOD_S)
    for k in range(10):
        s.sync(k)
        s.answer(k, (k + 0.5) * PERIOD_S)
    # The drive is silent (it missed these SYNCs) for more than late_s, then answers again.
    silent = range(10, 10 + 2 * late_periods)
    for k in silent:
        s.sync(k)
    k = silent[-1] + 1
    s.sync(k)
    s.answer(k, (k + 0.5) * PERIOD_S)
    matched = s.matched()
    lost = [j for j, v in matched.items() if v is None]
    assert lost and lost == list(range(10, 10 + len(lost)))
    assert len(lost) >= late_periods
    assert s.slots.behind is not None  # and what is left cannot be told apart: the run stops


# -- over python-can's virtual bus, the host's frames echoed as on SocketCAN ------------------

NODE = 5


@contextlib.contextmanager
def echoing(fake_kwargs: dict[str, object]) -> Iterator[tuple[Drive, FakeNode]]:
    channel = f"late-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
    fake = FakeNode(node_bus, NODE, drive_objects(), **fake_kwargs)  # type: ignore[arg-type]
    try:
        with connect_drive(
            host_bus, node=NODE, profile="generic-cia402", channel_label="vtest", own_echo=True
        ) as drive:
            yield drive, fake
    finally:
        fake.close()
        host_bus.shutdown()
        node_bus.shutdown()


def _frames(exp: Experiment, k: int) -> list[tuple[int, bytes]]:
    """The experiment's TPDOs for SYNC ``k``: operation enabled, position ``k`` mrad."""
    raw = {"statusword": 0x1237, "speed_rad_s": 0, "position_rad": k}
    return [
        (pdo.cob_id, pdo.fmt.pack(*[raw.get(name, 0) for name, _ in pdo.signals]))
        for pdo in exp._tx
    ]


def test_a_drive_answering_a_cycle_late_loses_no_cycle_over_two_runs() -> None:
    holder: list[Experiment] = []

    def one_late(k: int) -> list[tuple[int, bytes]]:
        # Answers SYNC k-1 on SYNC k: a cycle late, every cycle, across runs.
        return _frames(holder[0], k - 1) if holder and k >= 1 else []

    with echoing({"on_sync": one_late}) as (drive, _):
        exp = Experiment(drive, "velocity", SafetyLimits(), max_lost_fraction=0.0, lockstep=False)
        exp.prepare()
        holder.append(exp)
        first = exp.run(target_velocity_rad_s=1.0, n_cycles=150, check_scale=False)
        time.sleep(0.05)  # SYNC runs on between the runs; answers keep coming
        second = exp.run(target_velocity_rad_s=1.0, n_cycles=150, check_scale=False)
        exp._stop_sync()
    for cap in (first, second):
        assert cap.lost_count == 0 and len(cap) == 150
        assert cap.position_rad is not None
        # One SYNC per sample, in order: the positions (= SYNC numbers) step by one.
        np.testing.assert_allclose(np.diff(cap.position_rad), 1e-3, atol=1e-9)
    assert first.position_rad is not None and first.position_rad[0] == pytest.approx(0.0)
    assert second.position_rad is not None
    assert second.position_rad[0] > first.position_rad[-1] + 1e-3 * 2  # SYNCs ran between


def test_a_drive_slower_than_the_sync_is_reported_as_behind_not_as_lost_cycles(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("SERVOTUNE_TIME_SCALE", "1")
    holder: list[Experiment] = []

    def slow(k: int) -> list[tuple[int, bytes]]:
        if not holder:
            return []
        time.sleep(0.0015)  # 1.5 ms per SYNC at a 1 ms period: falls behind for good
        return _frames(holder[0], k)

    with echoing({"on_sync": slow}) as (drive, fake):
        exp = Experiment(drive, "velocity", SafetyLimits(), max_lost_fraction=0.01, lockstep=False)
        exp.prepare()
        holder.append(exp)
        with pytest.raises(ExperimentError) as info:
            exp.run(target_velocity_rad_s=1.0, n_cycles=5000, check_scale=False)
        behind_by = len(exp._echo_slots.open) if exp._echo_slots is not None else 0
        started = time.monotonic()
        # Its SDO answers wait behind the SYNCs it has queued: the stop waits for them.
        exp.shutdown(quick=True, cause=info.value)
        stop_s = time.monotonic() - started
        assert drive.cia402_state == "SWITCH ON DISABLED"
        assert fake.written(0x60B2, 0)[-1] == 0  # the torque offset zeroed
    assert behind_by > 20
    assert stop_s >= 0.0015 * behind_by * 0.5  # it worked through its backlog first
    text = str(info.value)
    assert text.startswith(f"node {NODE} on vtest fell behind the SYNC at cycle ")
    assert "cannot keep up with this cycle period (0x1006); quick stop" in text
    assert "lost" not in text
