"""Write a run with every topic, read it back; statuses, names, thread safety."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from tuner.archive import RunWriter, list_runs, newest_run, read_run, resolve_run
from tuner.errors import ArchiveError, InputError


def test_every_topic_reads_back(archive: Path) -> None:
    rng = np.random.default_rng(1)
    n = 1234  # not a multiple of the block size: the last block is partial
    t = np.arange(n) * 1e-3
    arrays = {
        "t_s": t,
        "torque_offset_nm": rng.standard_normal(n),
        "speed_rad_s": 5.0 + rng.standard_normal(n),
        "lost": rng.random(n) < 0.01,
        "counter": np.arange(n, dtype=np.int32),
    }
    frame = can.Message(arbitration_id=0x181, data=b"\x01\x02\x03", is_extended_id=False)
    with RunWriter.create(archive, "identify", 3, ["servotune", "identify", "--sim"]) as run:
        run.write_identity({"vendor_id": 7, "product_code": 2})
        run.write_parameters("before", {"speed_kp": 0.8})
        run.write_parameters("backup", {"speed_kp": 0.8, "fir_delay": 0})
        run.write_capture("identify", arrays, 1e-3, {"excitation": "prbs", "amplitude_nm": 0.5})
        run.add_frame(frame, "tx")
        run.write_result("identify", {"resonance_hz": 157.6, "modes": [{"hz": 157.6}]})

    data = read_run(run.path, frames=True)
    assert data.meta["command"] == "identify"
    assert data.node == 3
    assert data.meta["argv"] == ["servotune", "identify", "--sim"]
    assert data.meta["tool_version"]
    assert data.identity == {"vendor_id": 7, "product_code": 2}
    assert data.parameters == {
        "before": {"speed_kp": 0.8},
        "backup": {"speed_kp": 0.8, "fir_delay": 0},
    }
    capture = data.captures["identify"]
    assert capture.sample_period_s == 1e-3
    assert capture.meta == {"excitation": "prbs", "amplitude_nm": 0.5}
    for name, values in arrays.items():
        np.testing.assert_array_equal(capture.signals[name], values)
        assert capture.signals[name].dtype == values.dtype
    assert data.results["identify"] == {"resonance_hz": 157.6, "modes": [{"hz": 157.6}]}
    assert [(f.arbitration_id, bytes(f.data), f.is_rx) for f in data.frames] == [
        (0x181, b"\x01\x02\x03", False)
    ]
    assert data.end is not None
    assert (data.status, data.end["exit_code"]) == ("ok", 0)


def test_topics_carry_json_schemas_for_foxglove(archive: Path) -> None:
    with RunWriter.create(archive, "identify", 1, []) as run:
        run.write_capture("identify", {"t_s": np.arange(3.0)}, 1e-3)
        run.add_frame(can.Message(arbitration_id=1, data=b""), "rx")
        run.write_result("identify", {"resonance_hz": 1.0})
    binary = {"/capture/identify"}  # sample blocks: binary columns, the preview is JSON
    with open(run.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        for channel in topics.values():
            schema = summary.schemas[channel.schema_id]
            if channel.topic in binary:
                assert channel.message_encoding == schema.encoding == "servotune.columns.v1"
                assert json.loads(schema.data)["columns"] == [
                    {"name": "t_s", "dtype": "<f8", "length": "count"}
                ]
                continue
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        for _schema, channel, message in reader.iter_messages():
            if channel.topic not in binary:
                json.loads(message.data)  # strict JSON: NaN would fail Foxglove's parser
    assert {
        "/run/meta",
        "/run/end",
        "/can/frames",
        "/capture/identify",
        "/capture/identify/preview",
        "/result/identify",
    } <= set(topics)


def test_non_finite_values_become_null_and_nan(archive: Path) -> None:
    with RunWriter.create(archive, "identify", 1, []) as run:
        run.write_capture("c", {"x": np.array([1.0, np.nan, np.inf])}, 1e-3)
        run.write_result("identify", {"damping": float("nan"), "ci": np.array([1.0, np.nan])})
    data = read_run(run.path)
    # Binary sample blocks keep NaN and infinities exactly; JSON (results, preview) has null.
    np.testing.assert_array_equal(data.captures["c"].signals["x"], [1.0, np.nan, np.inf])
    assert data.results["identify"] == {"damping": None, "ci": [1.0, None]}


def test_streamed_capture_equals_whole(archive: Path) -> None:
    values = np.linspace(0.0, 1.0, 1777)
    with RunWriter.create(archive, "identify", 1, []) as run:
        with run.open_capture("live", ["t_s", "speed_rad_s"], 1e-3) as capture:
            for start in range(0, values.size, 97):
                chunk = values[start : start + 97]
                capture.append({"t_s": chunk, "speed_rad_s": -chunk})
        with pytest.raises(InputError, match="differ"):
            run.open_capture("other", ["a"], 1e-3).append({"b": [1.0]})
    signals = read_run(run.path).captures["live"].signals
    np.testing.assert_array_equal(signals["t_s"], values)
    np.testing.assert_array_equal(signals["speed_rad_s"], -values)


@pytest.mark.parametrize(
    ("exc", "status", "code"),
    [(KeyboardInterrupt(), "interrupted", 130), (ArchiveError("disk gone"), "failed", 2)],
)
def test_exception_in_block_ends_run_and_keeps_file_valid(
    archive: Path, exc: BaseException, status: str, code: int
) -> None:
    with pytest.raises(type(exc)), RunWriter.create(archive, "identify", 1, []) as run:
        run.write_result("identify", {"resonance_hz": 157.6})
        raise exc
    data = read_run(run.path)
    assert data.status == status
    assert data.end is not None and data.end["exit_code"] == code
    assert data.results["identify"]["resonance_hz"] == 157.6


def test_explicit_close_sets_status(archive: Path) -> None:
    with RunWriter.create(archive, "verify", 1, []) as run:
        run.close("failed", 1, "gain margin 3 dB < 8 dB")
    data = read_run(run.path)
    assert data.end is not None
    assert (data.status, data.end["exit_code"], data.end["error"]) == (
        "failed",
        1,
        "gain margin 3 dB < 8 dB",
    )
    with pytest.raises(ArchiveError, match="closed"):
        run.write_result("verify", {})


def test_files_are_never_overwritten(archive: Path) -> None:
    paths: list[Path] = []
    for _ in range(3):  # same command, node and second: three names
        with RunWriter.create(archive, "identify", 1, []) as run:
            run.write_result("identify", {"n": len(paths)})
        paths.append(run.path)
    assert len(set(paths)) == 3
    assert [read_run(p).results["identify"]["n"] for p in paths] == [0, 1, 2]
    assert all(p.name.endswith("-identify-node1.mcap") or "-node1-" in p.name for p in paths)


def test_frames_from_many_threads_are_all_kept(archive: Path) -> None:
    per_thread = 2500
    with RunWriter.create(archive, "identify", 1, []) as run:

        def send(base: int) -> None:
            for k in range(per_thread):
                run.add_frame(can.Message(arbitration_id=base, data=k.to_bytes(2, "little")))

        threads = [threading.Thread(target=send, args=(0x100 + i,)) for i in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    frames = read_run(run.path, frames=True).frames
    for i in range(4):
        got = [int.from_bytes(f.data, "little") for f in frames if f.arbitration_id == 0x100 + i]
        assert got == list(range(per_thread))


def test_index_newest_and_resolve(archive: Path) -> None:
    made = {}
    for command, node, status in [
        ("identify", 1, "ok"),
        ("identify", 2, "ok"),
        ("identify", 1, "failed"),
        ("apply", 1, "ok"),
    ]:
        with RunWriter.create(archive, command, node, []) as run:
            run.write_result(command, {"resonance_hz": 100.0 + node})
            if status != "ok":
                run.close(status, 2)
        made[(command, node, status)] = run.path
    (archive / "notes.mcap").write_bytes(b"not an mcap file")  # skipped by the index

    runs = list_runs(archive)
    assert [r.path for r in runs] == list(made.values())
    assert [r.result for r in runs] == ["ok", "ok", "failed", "ok"]
    newest = newest_run(archive, node=1, has_result="identify")
    assert newest is not None and newest.path == made[("identify", 1, "ok")]
    assert newest_run(archive, command="verify") is None

    apply_path = made[("apply", 1, "ok")]
    assert resolve_run(archive, apply_path.stem) == apply_path
    assert resolve_run(archive, apply_path.name) == apply_path
    assert resolve_run(archive, str(apply_path)) == apply_path
    assert resolve_run(archive, "latest") == apply_path
    with pytest.raises(InputError, match="ambiguous"):
        resolve_run(archive, apply_path.name[:8])
    with pytest.raises(InputError, match="no run 'nope'"):
        resolve_run(archive, "nope")


def test_missing_and_foreign_files_are_archive_errors(tmp_path: Path) -> None:
    with pytest.raises(ArchiveError, match="no run file"):
        read_run(tmp_path / "missing.mcap")
    foreign = tmp_path / "x.mcap"
    foreign.write_bytes(b"0123456789abcdef0123")
    with pytest.raises(ArchiveError, match="not an MCAP run file"):
        read_run(foreign)


def test_capture_preview_is_scalar_per_message_at_sample_time(archive: Path) -> None:
    t = np.arange(1000) * 1e-3
    start_ns = 1_700_000_000_000_000_000
    with RunWriter.create(archive, "identify", 1, []) as run:
        run.write_capture("identify", {"t_s": t, "speed_rad_s": 2 * t}, 1e-3, start_ns=start_ns)
    with open(run.path, "rb") as f:
        previews = [
            (message.log_time, json.loads(message.data))
            for _s, _c, message in make_reader(f).iter_messages(
                topics=["/capture/identify/preview"]
            )
        ]
    step = 20  # 50 Hz of a 1 kHz capture
    assert [p["index"] for _, p in previews] == list(range(0, 1000, step))
    for log_time, preview in previews:
        assert log_time == start_ns + round(preview["index"] * 1e-3 * 1e9)
        assert preview["speed_rad_s"] == 2 * t[preview["index"]]
    assert list(read_run(run.path).captures) == ["identify"]  # the preview is no capture
