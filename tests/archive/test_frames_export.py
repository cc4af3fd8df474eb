"""CAN frames recorded from a python-can virtual bus pair; exports to CSV and CAN logs."""

from __future__ import annotations

import csv
import json
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from tuner.archive import RunWriter, read_run
from tuner.archive.export import export_frames, export_samples_csv, time_ordered
from tuner.archive.format import encode
from tuner.archive.writer import _frame_json, _frame_record
from tuner.errors import InputError


def _sent_frames() -> list[can.Message]:
    return [
        can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),  # SYNC
        can.Message(arbitration_id=0x201, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x181, data=b"\xde\xad\xbe\xef", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF, data=b"\x07", is_extended_id=True),
        can.Message(arbitration_id=0x601, dlc=8, data=bytes(8), is_extended_id=False),
    ] * 40


class _Counter(can.Listener):
    """Sets ``done`` once ``expected`` frames went by (the run got them before it)."""

    def __init__(self, expected: int) -> None:
        self.count = 0
        self.expected = expected
        self.done = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        self.count += 1
        if self.count >= self.expected:
            self.done.set()


def record_from_virtual_bus(archive: Path) -> tuple[Path, list[can.Message]]:
    """One bus sends, the other is the drive side's bus; its notifier feeds the run."""
    # Ends in digits beyond BLF's 16-bit channel field: the export must cope.
    channel = f"archive-test-{uuid.uuid4().hex}-{10**6}"
    sent = _sent_frames()
    counter = _Counter(len(sent) + 1)
    with (
        can.Bus(interface="virtual", channel=channel) as host,
        can.Bus(interface="virtual", channel=channel) as drive,
        RunWriter.create(archive, "identify", 1, []) as run,
    ):
        notifier = can.Notifier(drive, [run.frame_listener(), counter], timeout=0.05)
        try:
            with run.tap_sent_frames(host):
                for msg in sent:
                    host.send(msg)
            host.send(
                can.Message(arbitration_id=0x7FF, is_extended_id=False)
            )  # after the tap: not recorded as tx
            assert counter.done.wait(5.0), f"only {counter.count} of {len(sent)} frames arrived"
        finally:
            notifier.stop()
    return run.path, sent


@pytest.fixture
def recorded(archive: Path) -> tuple[Path, list[can.Message]]:
    return record_from_virtual_bus(archive)


def _key(msg: can.Message) -> tuple[int, bool, bytes]:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))


def test_listener_records_received_frames(recorded: tuple[Path, list[can.Message]]) -> None:
    path, sent = recorded
    frames = read_run(path, frames=True).frames
    rx = [f for f in frames if f.is_rx]
    tx = [f for f in frames if not f.is_rx]
    assert [_key(f) for f in rx] == [_key(m) for m in sent] + [(0x7FF, False, b"")]
    assert [_key(f) for f in tx] == [_key(m) for m in sent]
    assert all(f.timestamp > 1e9 for f in frames)  # bus time stamps; sent ones stamped


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_frame_exports_read_back_with_python_can(
    recorded: tuple[Path, list[can.Message]], tmp_path: Path, suffix: str
) -> None:
    path, _sent = recorded
    # Exports are in time-stamp order (the file holds them in the order recorded).
    stored = sorted(read_run(path, frames=True).frames, key=lambda m: m.timestamp)
    out = tmp_path / f"frames{suffix}"
    assert export_frames(path, out) == len(stored)
    back = list(can.LogReader(out))
    assert [_key(m) for m in back] == [_key(m) for m in stored]
    # .asc keeps times relative to its first frame: compare times since the first one
    for original, copy in zip(stored, back, strict=True):
        since_first = copy.timestamp - back[0].timestamp
        assert since_first == pytest.approx(original.timestamp - stored[0].timestamp, abs=1e-3)
    if suffix != ".log":  # candump logs do not carry the direction
        assert [m.is_rx for m in back] == [m.is_rx for m in stored]
    with pytest.raises(InputError, match="exists"):
        export_frames(path, out)


def test_frame_export_refuses_unknown_format(
    recorded: tuple[Path, list[can.Message]], tmp_path: Path
) -> None:
    with pytest.raises(InputError, match=r"\.log \(candump\), \.asc or \.blf"):
        export_frames(recorded[0], tmp_path / "frames.trc")


def test_samples_csv_reads_back_exactly(archive: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    t = np.arange(700) * 125e-6
    speed = rng.standard_normal(700)
    with RunWriter.create(archive, "identify", 1, []) as run:
        run.write_capture("identify", {"t_s": t, "speed_rad_s": speed}, 125e-6)
        run.write_capture("step", {"t_s": t[:10], "speed_rad_s": speed[:10]}, 125e-6)
    with pytest.raises(InputError, match="several captures"):
        export_samples_csv(run.path, tmp_path / "a.csv")
    out = tmp_path / "identify.csv"
    assert export_samples_csv(run.path, out, "identify") == ("identify", 700)
    with open(out, newline="") as f:
        description = f.readline()
        rows = list(csv.reader(f))
    # The comment line that lets identify --from-csv model the capture's loop.
    assert description.startswith("# servotune-capture: {")
    assert json.loads(description.split(":", 1)[1])["sample_period_s"] == 125e-6
    assert rows[0] == ["t_s", "speed_rad_s"]
    values = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(values[:, 0], t)
    np.testing.assert_array_equal(values[:, 1], speed)
    with pytest.raises(InputError, match="no capture 'ramp'"):
        export_samples_csv(run.path, tmp_path / "b.csv", "ramp")


def test_time_ordered_sorts_late_frames_within_the_window() -> None:
    rng = np.random.default_rng(3)
    stamps = np.arange(2000) * 1e-3 + 1.7e9
    jittered = stamps + rng.uniform(0.0, 0.2, stamps.size)  # up to 200 ms late
    frames = [can.Message(timestamp=float(t), arbitration_id=k) for k, t in enumerate(jittered)]
    ordered = list(time_ordered(iter(frames), window_s=0.5))
    assert [m.timestamp for m in ordered] == sorted(float(t) for t in jittered)


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(
            timestamp=1766050000.125, arbitration_id=0x181, data=b"\x01\xff", channel="vcan0"
        ),
        can.Message(timestamp=1.5e-3, arbitration_id=0x1ABCDEF, is_extended_id=True, data=bytes(8)),
        can.Message(timestamp=2.0, arbitration_id=0x80, is_remote_frame=True, dlc=3, channel=0),
        can.Message(timestamp=3.0, is_error_frame=True, channel='k\u00e4nal "1"\\'),
        can.Message(
            timestamp=4.0,
            arbitration_id=0x7FF,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=False,
            data=bytes(range(64)),
            channel="can0",
        ),
        can.Message(timestamp=5.0, arbitration_id=0x100, channel=[1, 2]),
        can.Message(timestamp=0.0, arbitration_id=0x701, data=b"\x05"),
    ],
)
@pytest.mark.parametrize("timestamp", [None, 1766050001.0000002, 7])
def test_a_frame_is_archived_as_the_json_of_its_record(
    msg: can.Message, timestamp: float | None
) -> None:
    # The frame's JSON is formatted directly (no dict per frame): it must be the text the
    # run file always held, and read back as the same frame.
    text = _frame_json(msg, "rx", timestamp)
    record = _frame_record(msg, "rx")
    if timestamp is not None:
        record["timestamp"] = timestamp
    elif msg.timestamp == 0.0:
        record["timestamp"] = json.loads(text)["timestamp"]  # stamped at the call
        assert abs(record["timestamp"] - time.time()) < 3600.0
    assert text == encode(record).decode()
