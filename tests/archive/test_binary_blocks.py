"""Binary sample blocks: the documented layout, and run files of the JSON era still read."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from tuner.archive import RunWriter, read_run

#: Written by the JSON-block writer (commit 9f42bcb): a streamed capture of 1200
#: samples (float with a NaN at 7, int64 statusword, bool lost) and a whole one of 300.
OLD_RUN = Path(__file__).parent / "data" / "old-json-blocks.mcap"


def test_a_run_file_with_json_sample_blocks_still_reads() -> None:
    run = read_run(OLD_RUN)
    ident = run.captures["identify"]
    assert ident.meta == {"excitation": "prbs"}
    assert ident.n_samples == 1200
    t = np.arange(1200) * 1e-3
    np.testing.assert_array_equal(ident.signals["t_s"], t)
    speed = ident.signals["speed_rad_s"]
    assert np.isnan(speed[7]) and np.isnan(speed).sum() == 1
    np.testing.assert_allclose(np.delete(speed, 7), np.delete(np.sin(2 * np.pi * 5 * t), 7))
    assert ident.signals["statusword"].dtype == np.int64
    assert (ident.signals["statusword"] == 0x1237).all()
    np.testing.assert_array_equal(ident.signals["lost"], np.arange(1200) % 97 == 0)
    step = run.captures["step"]
    assert step.meta == {"step_index": 10} and step.n_samples == 300
    np.testing.assert_allclose(step.signals["speed_rad_s"], 2 * speed[:300])
    assert run.results["identify"] == {"resonance_hz": 157.6}


def _by_the_documented_layout(data: bytes, dtypes: list[str]) -> tuple[int, list[np.ndarray]]:
    """Decode one block with struct and numpy from the layout in tuner.archive.format."""
    magic, _block, first, count, _period = struct.unpack_from("<4sIQId", data)
    assert magic == b"STB1"
    offset, columns = 28, []
    for text in dtypes:
        dtype = np.dtype(text)
        columns.append(np.frombuffer(data, dtype, count, offset))
        offset += count * dtype.itemsize
    assert offset == len(data)
    return first, columns


def test_blocks_follow_the_documented_little_endian_layout(tmp_path: Path) -> None:
    n = 1234  # the last block is partial
    speed = np.linspace(-3.0, 3.0, n)
    speed[5] = np.nan
    columns = {
        "speed_rad_s": speed,
        "statusword": np.arange(n, dtype=np.uint16),
        "lost": np.arange(n) % 10 == 0,
    }
    with RunWriter.create(tmp_path, "identify", 1, []) as run:
        run.write_capture("identify", columns, 1e-3)
    with open(run.path, "rb") as f:
        reader = make_reader(f)
        got: dict[int, list[np.ndarray]] = {}
        for _schema, channel, message in reader.iter_messages(topics=["/capture/identify"]):
            dtypes = json.loads(channel.metadata["dtypes"])
            assert dtypes == {"speed_rad_s": "<f8", "statusword": "<u2", "lost": "|b1"}
            first, cols = _by_the_documented_layout(message.data, list(dtypes.values()))
            got[first] = cols
            # 8 + 2 + 1 bytes a sample and a 28-byte header: no JSON text
            assert len(message.data) == 28 + 11 * len(cols[0])
    assert sorted(got) == [0, 500, 1000]
    for i, (name, values) in enumerate(columns.items()):
        joined = np.concatenate([got[k][i] for k in sorted(got)])
        np.testing.assert_array_equal(joined, values, err_msg=name)
    back = read_run(run.path).captures["identify"].signals
    for name, values in columns.items():
        np.testing.assert_array_equal(back[name], values)
        assert back[name].dtype == values.dtype


def test_a_reader_given_signals_keeps_only_those_columns(tmp_path: Path) -> None:
    n = 2345  # five blocks, the last partial
    columns = {
        "t_s": np.arange(n) * 1e-3,
        "speed_rad_s": np.sin(np.arange(n) * 0.01),
        "statusword": np.arange(n, dtype=np.uint16),
        "lost": np.arange(n) % 7 == 0,
    }
    with RunWriter.create(tmp_path, "identify", 1, []) as run:
        run.write_capture("identify", columns, 1e-3, meta={"excitation": "prbs"})
        run.write_capture("step", {"speed_rad_s": np.ones(10)}, 1e-3)
    back = read_run(run.path, signals={"speed_rad_s", "lost", "not_there"})
    ident = back.captures["identify"]
    assert set(ident.signals) == {"speed_rad_s", "lost"}
    assert ident.n_samples == n and ident.meta == {"excitation": "prbs"}
    np.testing.assert_array_equal(ident.signals["speed_rad_s"], columns["speed_rad_s"])
    np.testing.assert_array_equal(ident.signals["lost"], columns["lost"])
    assert ident.signals["lost"].dtype == np.bool_
    np.testing.assert_array_equal(back.captures["step"].signals["speed_rad_s"], np.ones(10))
    # Files of the JSON era too.
    old = read_run(OLD_RUN, signals={"statusword"}).captures["identify"]
    assert set(old.signals) == {"statusword"} and old.n_samples == 1200
