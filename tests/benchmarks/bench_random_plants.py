"""Random two-mass plants through ``identify --sim`` at its defaults (issue 10's benchmark).

Each plant is drawn at random, written to a ``--sim-plant`` file in a temporary
directory and identified in this process by the library the CLI calls
(:func:`tuner.commissioning.run.drive_run` + :func:`run_identify`, default
:class:`IdentifyOptions`): inertia ratio Jl/Jm 0.2-10, resonance 5-450 Hz,
damping ratio 0.001-0.3, motor or load sensor, computation delay 0-2 samples,
control period 62.5, 125 or 250 us, speed quantum and noise, and delivered
gains 0.05x-3x the stability limit. The limit is computed here from the
plant's own numbers (the discrete loop's poles, ``tuner.design.margins``),
not by the tool, which learns the axis only over the bus.

Prints: success rate (exit 0), resonance error median and 95th percentile,
95 % interval coverage, answers off by more than three interval widths, quick
stops (and those the plan could have foreseen: a travel window tripped),
failures by message.

Run: ``SERVOTUNE_BENCH_N=20 pytest tests/benchmarks/bench_random_plants.py
-o python_files='bench_*.py' -s`` (default N 200, ``SERVOTUNE_BENCH_SEED``
changes the draw, ``SERVOTUNE_BENCH_ONLY=36,168`` or ``1-100`` runs only those plants
of the draw; one run at a time on a shared machine).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from identification.twomass import TwoMassParams
from tuner.commissioning.identify import run_identify
from tuner.commissioning.options import BusOptions, IdentifyOptions
from tuner.commissioning.run import drive_run
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import max_stable_gain_multiplier

N_PLANTS = int(os.environ.get("SERVOTUNE_BENCH_N", "200"))
SEED = int(os.environ.get("SERVOTUNE_BENCH_SEED", "10"))
#: Plant numbers to run, e.g. "36,168" or "1-100" (default all): every plant is still drawn,
#: so a plant's number names the same plant as in a full run of the same seed.
ONLY = os.environ.get("SERVOTUNE_BENCH_ONLY", "")
#: Control periods drawn, s (each divides the virtual drive's 1 ms SYNC period).
CONTROL_PERIODS_S = (62.5e-6, 125e-6, 250e-6)
#: Ratio Ki/Kp of the delivered gains, 1/s (the shipped plants' 10).
KI_OVER_KP = 10.0
#: Largest delivered Kp, N m s/rad (the virtual drive's 0x2000:1 range ends at 10).
KP_MAX = 8.0


@dataclass(frozen=True)
class Plant:
    jm: float
    jl: float
    ks: float
    kv: float
    feedback: str
    delay_samples: int
    control_period_s: float
    quantum_rad_s: float
    noise_rad_s: float
    rated_nm: float
    kp: float
    ki: float
    gain_over_limit: float
    seed: int

    @property
    def resonance_hz(self) -> float:
        return math.sqrt(self.ks * (1.0 / self.jm + 1.0 / self.jl)) / (2.0 * math.pi)

    def toml(self) -> str:
        return (
            f'description = "random plant {self.seed}"\n\n[plant]\n'
            f"jm = {self.jm!r}\njl = {self.jl!r}\nks = {self.ks!r}\nkv = {self.kv!r}\n\n"
            f'[sensor]\nfeedback = "{self.feedback}"\nquantum_rad_s = {self.quantum_rad_s!r}\n'
            f"noise_rad_s = {self.noise_rad_s!r}\nseed = {self.seed}\n\n"
            f"[drive]\ncontrol_period_s = {self.control_period_s!r}\n"
            "current_loop_pole_rad_s = 2000.0\n"
            f"computation_delay_samples = {self.delay_samples}\n"
            f"torque_limit_nm = {3.0 * self.rated_nm!r}\nrated_torque_nm = {self.rated_nm!r}\n"
            f"speed_kp = {self.kp!r}\nspeed_ki = {self.ki!r}\n"
        )


def stability_limit(model: TwoMassParams, loop: LoopStructure, gains: SpeedGains) -> float:
    """Largest multiplier on ``gains`` with a stable discrete loop (poles inside |z| = 1)."""
    return max_stable_gain_multiplier(model, loop, gains)


def draw(rng: np.random.Generator, seed: int) -> Plant:
    def log_uniform(lo: float, hi: float) -> float:
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))

    jm = log_uniform(2e-4, 2e-2)
    jl = jm * log_uniform(0.2, 10.0)
    f_hz = log_uniform(5.0, 450.0)
    zeta = log_uniform(0.001, 0.3)
    omega = 2.0 * math.pi * f_hz
    ks = omega**2 / (1.0 / jm + 1.0 / jl)
    # The resonance's pole pair: s^2 + kv (1/jm + 1/jl) s + omega^2, so 2 zeta omega = kv (...).
    kv = 2.0 * zeta * omega / (1.0 / jm + 1.0 / jl)
    feedback = "motor" if rng.random() < 0.5 else "load"
    delay = int(rng.integers(0, 3))
    period = float(rng.choice(CONTROL_PERIODS_S))
    loop = LoopStructure(period, 2000.0, delay, feedback)  # type: ignore[arg-type]
    model = TwoMassParams(jm, jl, ks, kv)
    unit = SpeedGains(kp=1.0, ki=KI_OVER_KP)
    limit = stability_limit(model, loop, unit)
    factor = log_uniform(0.05, 3.0)
    # The drive's Kp object holds 0..10 N m s/rad: scale the whole axis (inertias,
    # stiffness, damping alike keep resonance and damping ratio) so that it fits.
    scale = min(1.0, KP_MAX / (factor * limit))
    jm, jl, ks, kv, limit = jm * scale, jl * scale, ks * scale, kv * scale, limit * scale
    kp = factor * limit
    rated = (jm + jl) * log_uniform(2000.0, 6000.0)
    return Plant(
        jm=jm,
        jl=jl,
        ks=ks,
        kv=kv,
        feedback=feedback,
        delay_samples=delay,
        control_period_s=period,
        quantum_rad_s=log_uniform(0.01, 0.15),
        noise_rad_s=float(rng.uniform(0.0, 0.05)),
        rated_nm=rated,
        kp=kp,
        ki=KI_OVER_KP * kp,
        gain_over_limit=kp / limit,
        seed=seed,
    )


@pytest.mark.timeout(0)  # hundreds of plants take tens of minutes
def test_random_plants_identify_at_defaults(tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED)
    errors: list[float] = []
    covered = 0
    far_off = 0
    quick_stops = 0
    foreseeable = 0
    failures: Counter[str] = Counter()
    failed_plants: list[str] = []
    wall: list[float] = []
    selected = _selection(ONLY, N_PLANTS)
    for i in range(N_PLANTS):
        plant = draw(rng, i + 1)
        if i + 1 not in selected:
            continue
        path = tmp_path / f"plant-{i + 1}.toml"
        path.write_text(plant.toml())
        archive = tmp_path / "runs"
        started = time.perf_counter()
        try:
            with drive_run(
                "identify", BusOptions(sim=True, sim_plant=path), archive, ["bench"]
            ) as (drive, run):
                result = run_identify(drive, run, IdentifyOptions())
        except Exception as exc:  # every failure is counted, by its message
            text = " ".join(str(exc).split())
            failures[_category(text)] += 1
            if "quick stop" in text:
                quick_stops += 1
                foreseeable += "travel window" in text
            failed_plants.append(
                f"  #{i + 1}: f {plant.resonance_hz:.1f} Hz, zeta {_zeta(plant):.3g}, "
                f"Jl/Jm {plant.jl / plant.jm:.2g}, {plant.feedback}, delay "
                f"{plant.delay_samples}, T {plant.control_period_s * 1e6:g} us, gains "
                f"{plant.gain_over_limit:.2g} x limit: {text[:150]}"
            )
            continue
        finally:
            wall.append(time.perf_counter() - started)
            print(f"plant {i + 1}/{N_PLANTS}: {time.perf_counter() - started:.1f} s", flush=True)
        if result.experiment is not None:
            for attempt in result.experiment.attempts:
                if attempt.outcome.startswith("stopped"):
                    quick_stops += 1
                    foreseeable += "travel window" in attempt.outcome
        truth = plant.resonance_hz
        errors.append(abs(result.resonance_hz / truth - 1.0))
        lo, hi = result.resonance_ci_hz
        if math.isfinite(lo) and math.isfinite(hi):
            covered += lo <= truth <= hi
            far_off += abs(result.resonance_hz - truth) > 3.0 * (hi - lo)
        else:
            far_off += 1
    n_ok = len(errors)
    n_run = len(selected)
    print(f"\nrandom plants: {n_run} of {N_PLANTS} (seed {SEED}), identify --sim at its defaults")
    print(f"  success (exit 0)          {n_ok}/{n_run} = {100.0 * n_ok / n_run:.1f} %")
    if errors:
        p95 = float(np.percentile(errors, 95))
        print(f"  resonance error median    {100.0 * statistics.median(errors):.3f} %")
        print(f"  resonance error 95th pct  {100.0 * p95:.3f} %")
        print(f"  95 % interval coverage    {covered}/{n_ok} = {100.0 * covered / n_ok:.1f} %")
        print(f"  off by > 3 widths         {far_off}/{n_ok}")
    print(f"  quick stops               {quick_stops} (foreseeable by the plan: {foreseeable})")
    print(f"  wall time per plant       median {statistics.median(wall):.1f} s")
    for message, count in failures.most_common():
        print(f"  failed {count:3d}: {message}")
    for line in failed_plants:
        print(line)
    assert n_ok + sum(failures.values()) == n_run


def _selection(text: str, n_plants: int) -> set[int]:
    """Plant numbers from ``"3,7,10-20"`` (1-based, inclusive ranges); all when empty."""
    if not text.strip():
        return set(range(1, n_plants + 1))
    chosen: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        chosen.update(range(int(lo), int(hi or lo) + 1))
    return {n for n in chosen if 1 <= n <= n_plants}


def _zeta(plant: Plant) -> float:
    omega = 2.0 * math.pi * plant.resonance_hz
    return plant.kv * (1.0 / plant.jm + 1.0 / plant.jl) / (2.0 * omega)


def _category(text: str) -> str:
    """A failure message without its numbers, to count alike failures together."""
    words = [w for w in text.split()[:14] if not any(c.isdigit() for c in w)]
    return " ".join(words)
