"""Wall time of the main job and of an offline identification of one hour of data.

Run: pytest tests/benchmarks/bench_commissioning.py -o python_files='bench_*.py' -s
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from drivers.capture import Capture
from drivers.cia402 import open_drive
from drivers.cia402.experiment import SafetyLimits
from identification.excitation import prbs
from tuner.archive import RunWriter
from tuner.commissioning import analysis, drive_state
from tuner.commissioning.identify import capture_arrays

TUNE_TARGET_S = 20.0


def test_tune_sim_wall_time(tmp_path: Path) -> None:
    start = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tuner",
            "tune",
            "--sim",
            "--json",
            "--archive",
            str(tmp_path / "runs"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    wall_s = time.perf_counter() - start
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    print(
        f"\nservotune tune --sim: {wall_s:.1f} s wall (target < {TUNE_TARGET_S:.0f} s); "
        f"resonance {out['identify']['resonance_hz']:.2f} Hz, "
        f"compensator {out['apply']['compensator']}, passed {out['verify']['passed']}"
    )
    assert wall_s < TUNE_TARGET_S


def _hour_capture(tmp_path: Path) -> Path:
    """A one-hour 1 kHz capture from the virtual drive: a periodic PRBS (order 13,
    8191 samples) run for two periods, the second (steady-state) period tiled, so
    the joins are seamless."""
    period_samples = 2**13 - 1
    with open_drive(sim=True) as drive:
        period = drive.sample_period_s
        one = prbs(0.05 * drive.rated_torque_nm, period, order=13, seed=1).samples
        signal = np.tile(one, 2)
        # 16 s in one direction would leave a real axis's travel window; this one has none.
        with drive.experiment("velocity", SafetyLimits(travel_rad=None)) as ex:
            record = ex.run(target_velocity_rad_s=2.0, torque_offset_nm=signal)
        # The loop the capture ran in, recorded as identify does: the fit models it.
        meta = analysis.loop_meta(
            excitation="prbs",
            amplitude_nm=0.05 * drive.rated_torque_nm,
            open_loop=False,
            settle_samples=0,
            feedback="motor",
            gains=drive_state.present_gains(drive),
            loop=drive_state.loop_structure(drive),
            compensator=None,
        )
    arrays = {k: v[period_samples:] for k, v in capture_arrays(record).items()}
    reps = int(np.ceil(3600.0 / (period_samples * period)))
    tiled = {k: np.tile(v, reps) for k, v in arrays.items()}
    tiled["t_s"] = np.arange(tiled["t_s"].size) * period
    with RunWriter.create(tmp_path / "runs", "identify", 1, ["bench"]) as run:
        run.write_capture(
            "identify",
            tiled,
            period,
            meta=meta,
        )
        return run.path


@pytest.mark.timeout(1200)
def test_identify_from_run_on_one_hour_of_data(tmp_path: Path) -> None:
    path = _hour_capture(tmp_path)
    size_mb = path.stat().st_size / 1e6
    start = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tuner",
            "identify",
            "--from-run",
            str(path),
            "--json",
            "--archive",
            str(tmp_path / "runs"),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    wall_s = time.perf_counter() - start
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    print(
        f"\nidentify --from-run, 1 h of 1 kHz data ({size_mb:.0f} MB run file): "
        f"{wall_s:.1f} s wall; resonance {out['resonance_hz']:.3f} Hz"
    )
    # The analysis alone, in this process, with its peak memory.
    from tuner.archive.reader import read_run

    cap = read_run(path).captures["identify"]
    capture = Capture.from_dict(
        {**cap.signals, "sample_period_s": cap.sample_period_s, "mode": "velocity"}
    )
    tracemalloc.start()
    start = time.perf_counter()
    analysis.identify_records([capture], **analysis.loop_from_meta(cap.meta))
    analysis_s = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"identification of 1 h in-process: {analysis_s:.1f} s, peak {peak / 1e6:.0f} MB")
