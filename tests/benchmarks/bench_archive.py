"""Archive throughput: samples/s and frames/s written, file size per hour of 1 kHz capture.

Run: pytest tests/benchmarks/bench_archive.py -o python_files='bench_*.py' -s
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import can
import numpy as np
import pytest

from tuner.archive import RunWriter, read_run

RATE_HZ = 1000.0
# Three minutes of capture by default, scaled to an hour for the size figure;
# SERVOTUNE_BENCH_SECONDS sets another length (the README row: 600).
SECONDS = float(os.environ.get("SERVOTUNE_BENCH_SECONDS", "180"))
SIGNALS = ("t_s", "torque_offset_nm", "torque_demand_nm", "speed_rad_s", "load_speed_rad_s")


def _capture(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE_HZ
    arrays = {s: rng.standard_normal(n) for s in SIGNALS[1:]}
    arrays["t_s"] = t
    arrays["lost"] = np.zeros(n, dtype=bool)
    return arrays


@pytest.mark.parametrize("preview_hz", [None, 50.0])
def test_capture_write_throughput_and_size(tmp_path: Path, preview_hz: float | None) -> None:
    n = int(SECONDS * RATE_HZ)
    arrays = _capture(n)
    start = time.perf_counter()
    with (
        RunWriter.create(tmp_path, "identify", 1, []) as run,
        run.open_capture("identify", list(arrays), 1.0 / RATE_HZ, preview_hz=preview_hz) as capture,
    ):
        for k in range(0, n, 100):  # as the per-SYNC batches arrive
            capture.append({s: v[k : k + 100] for s, v in arrays.items()})
    write_s = time.perf_counter() - start
    size_b = run.path.stat().st_size
    start, cpu = time.perf_counter(), time.process_time()
    back = read_run(run.path).captures["identify"]
    read_s, read_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    assert back.n_samples == n
    per_hour_mb = size_b * (3600.0 / SECONDS) / 1e6
    print(
        f"\ncapture {len(arrays)} signals at {RATE_HZ:.0f} Hz, preview {preview_hz} Hz: "
        f"write {n / write_s:,.0f} samples/s "
        f"({write_s / SECONDS * 3600:.1f} s per hour of capture), "
        f"read {n / read_s:,.0f} samples/s ({n / read_cpu_s:,.0f} on CPU time), "
        f"file {per_hour_mb:.0f} MB per hour"
    )


def test_frame_write_throughput(tmp_path: Path) -> None:
    count = 100_000
    frames = [
        can.Message(timestamp=1.7e9 + k * 1e-4, arbitration_id=0x181, data=k.to_bytes(8, "little"))
        for k in range(count)
    ]
    start = time.perf_counter()
    with RunWriter.create(tmp_path, "identify", 1, []) as run:
        for msg in frames:
            run.add_frame(msg, "rx")
    write_s = time.perf_counter() - start
    size_b = run.path.stat().st_size
    print(
        f"\nframes: write {count / write_s:,.0f} frames/s, {size_b / count:.1f} bytes per frame "
        f"({size_b * 4000 * 3600 / count / 1e6:.0f} MB per hour at 4000 frames/s)"
    )
