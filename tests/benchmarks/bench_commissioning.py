"""Wall time of the main job and of an offline identification of one hour of data.

Run: pytest tests/benchmarks/bench_commissioning.py -o python_files='bench_*.py' -s
"""

from __future__ import annotations

import json
import resource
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


def _tune(tmp_path: Path, json_option: str) -> tuple[float, str]:
    start = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tuner",
            "tune",
            "--sim",
            json_option,
            "--archive",
            str(tmp_path / "runs"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    wall_s = time.perf_counter() - start
    assert proc.returncode == 0, proc.stderr
    return wall_s, proc.stdout


def test_tune_sim_wall_time(tmp_path: Path) -> None:
    from tuner.archive.reader import list_runs, read_run

    wall_s, stdout = _tune(tmp_path, "--json")
    out = json.loads(stdout)
    # The axis time simulated: one SYNC per sample period, counted in the run file.
    (summary,) = list_runs(tmp_path / "runs")
    run = read_run(summary.path, frames=True)
    syncs = sum(1 for f in run.frames if f.arbitration_id == 0x80 and not f.is_rx)
    axis_s = syncs * out["identify"]["sample_period_s"]
    print(
        f"\nservotune tune --sim: {wall_s:.1f} s wall for {axis_s:.1f} s of axis time "
        f"({axis_s / wall_s:.2f}x real time; target < {TUNE_TARGET_S:.0f} s); "
        f"resonance {out['identify']['resonance_hz']:.2f} Hz, "
        f"compensator {out['apply']['compensator']}, passed {out['verify']['passed']}"
    )
    assert wall_s < TUNE_TARGET_S


def test_tune_sim_json_size(tmp_path: Path) -> None:
    _, summary = _tune(tmp_path, "--json")
    _, full = _tune(tmp_path, "--json-full")
    print(
        f"\ntune --sim --json: {len(summary.encode()):,} bytes, {summary.count(chr(10)):,} "
        f"lines; --json-full {len(full.encode()):,} bytes, {full.count(chr(10)):,} lines "
        f"(the summary is {len(full) / len(summary):.0f}x smaller)"
    )
    assert len(summary) < 20_000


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


def _plain_welch_peak_hz(signals: dict[str, np.ndarray], sample_period_s: float) -> float:
    """Resonance as a user would find it: H1 = S_du,y / S_du of scipy's Welch, its peak."""
    from scipy import signal as sps

    fs = 1.0 / sample_period_s
    d, y = signals["torque_offset_nm"], signals["speed_rad_s"]
    u = signals["torque_demand_nm"]
    f, s_dy = sps.csd(d, y, fs=fs, nperseg=1000)
    _, s_du = sps.csd(d, u, fs=fs, nperseg=1000)
    h = np.abs(s_dy / s_du)
    band = (f > 20.0) & (f < 0.45 * fs)
    return float(f[band][np.argmax(h[band])])


@pytest.mark.timeout(1200)
def test_identify_from_run_on_one_hour_of_data(tmp_path: Path) -> None:
    path = _hour_capture(tmp_path)
    size_mb = path.stat().st_size / 1e6
    from tuner.archive.reader import read_run

    # The baseline of issue 14: what a user would write, a plain Welch H1 + peak of
    # the same hour with scipy (on the arrays already in memory).
    start = time.perf_counter()
    cap = read_run(path).captures["identify"]
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    cpu_start = time.process_time()
    welch_hz = _plain_welch_peak_hz(cap.signals, cap.sample_period_s)
    welch_s = time.perf_counter() - start
    welch_cpu_s = time.process_time() - cpu_start
    # CPU time (user + sys) of the command: on a shared machine its wall time is the load's.
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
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
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    peak_rss_mb = after.ru_maxrss / 1e3
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    print(
        f"\nidentify --from-run, 1 h of 1 kHz data ({size_mb:.0f} MB run file): "
        f"{cpu_s:.1f} s CPU, {wall_s:.1f} s wall, {peak_rss_mb:.0f} MB peak RSS (largest "
        f"child so far); resonance {out['resonance_hz']:.3f} Hz, 95 % "
        f"{out['resonance_ci_hz'][0]:.2f}-{out['resonance_ci_hz'][1]:.2f} Hz. Baseline, a "
        f"plain scipy Welch H1 + peak: {welch_cpu_s:.2f} s CPU, {welch_s:.2f} s wall "
        f"({welch_hz:.2f} Hz): {cpu_s / welch_cpu_s:.1f}x of it on CPU (issue 14: within "
        f"2x); reading the run file in-process {read_s:.2f} s"
    )
    # The analysis alone, in this process, with its peak memory.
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
