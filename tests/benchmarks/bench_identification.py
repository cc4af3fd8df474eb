"""Identification benchmarks: the accuracy matrix, error against record length and noise
for each method, and throughput on one hour of 1 kHz data.

Run: pytest tests/benchmarks/bench_identification.py -o python_files='bench_*.py' -s
(set OPENBLAS_NUM_THREADS=1 when the machine is shared: the fits do many tiny matrix
operations).
"""

from __future__ import annotations

import itertools
import resource
import statistics
import time

import numpy as np
from scipy import signal as sps

from identification.errors import IdentificationError
from identification.excitation import prbs, pulse
from identification.frf import closed_loop_frf
from identification.identify import identify
from identification.resonance import find_resonances, fit_ringdown
from identification.twomass import ModalGuess, SpeedLoop, TwoMassParams, fit_two_mass_records
from tests.identification.plant_sim import plant, simulate, speed_loop_gains

DT = 1e-3
LAG = 2000.0


def model_fit(params: TwoMassParams, duration_s: float, seeds: int, noise: float = 0.05):
    """(resonance_hz, zeta, f_ci, zeta_ci) per seed from identify() on closed-loop data."""
    kp, ki, _ = speed_loop_gains(params)
    cap = simulate(
        params, prbs(1.0, DT, duration_s).samples, seeds=seeds, gains=(kp, ki), noise_rad_s=noise
    )
    out = []
    for s in range(seeds):
        try:
            r = identify(
                cap.torque_nm[:, s],
                cap.speed_rad_s[:, s],
                DT,
                injected_nm=cap.injected_nm[:, s],
                speed_loop=SpeedLoop(kp, ki),
                lag_pole_rad_s=LAG,
            )
            out.append((r.resonance_hz, r.zeta_p, r.resonance_ci_hz, r.zeta_p_ci))
        except IdentificationError:
            out.append(None)
    return out, cap


def peak_pick(cap, seeds: int):
    """(resonance_hz, zeta) per seed from the Welch FRF peak and its half-power bandwidth."""
    out = []
    for s in range(seeds):
        try:
            frf = closed_loop_frf(
                cap.injected_nm[:, s], cap.torque_nm[:, s], cap.speed_rad_s[:, s], DT
            ).plant
            mode = find_resonances(frf)[0]
            out.append((mode.frequency_hz, mode.zeta))
        except IdentificationError:
            out.append(None)
    return out


def ringdown(params: TwoMassParams, duration_s: float, seeds: int, noise: float = 0.05):
    """(resonance_hz, zeta) per seed from a torque pulse in torque mode (open loop; a running
    speed loop would move the mode it rings with), measured speed, quantised and noisy."""
    n_pre = 50
    shot = pulse(1.0, DT, duration_s + n_pre * DT, 0.002, delay_s=n_pre * DT)
    cap = simulate(params, shot.samples, seeds=seeds, closed_loop=False, noise_rad_s=noise, seed=5)
    out = []
    for s in range(seeds):
        try:
            r = fit_ringdown(cap.speed_rad_s[:, s], DT, start_index=n_pre + 3)
            out.append((r.frequency_hz, r.zeta))
        except IdentificationError:
            out.append(None)
    return out


def errors(results, params: TwoMassParams) -> tuple[float, float, int]:
    """Median |f err| %, median |zeta err| %, failures."""
    good = [r for r in results if r is not None]
    if not good:
        return float("nan"), float("nan"), len(results)
    f_err = statistics.median(abs(r[0] / params.resonance_hz - 1) * 100 for r in good)
    z_err = statistics.median(abs(r[1] / params.zeta_p - 1) * 100 for r in good)
    return f_err, z_err, len(results) - len(good)


def test_accuracy_matrix() -> None:
    seeds = 3
    print("\nclosed loop, motor side, 4 s PRBS 1 N m, quantum 0.15 rad/s, noise 0.05 rad/s")
    print(" f_Hz   zeta   Rr | f_err%  zeta_err%  f_in_CI  zeta_in_CI  failed")
    f_cov = z_cov = total = 0
    worst_f = worst_z = 0.0
    for f, z, rr in itertools.product((30.0, 100.0, 300.0), (0.003, 0.01, 0.05), (1.1, 1.5, 3.0)):
        p = plant(f, z, rr)
        results, _ = model_fit(p, 4.0, seeds)
        fe, ze, failed = errors(results, p)
        good = [r for r in results if r is not None]
        fc = sum(r[2][0] <= f <= r[2][1] for r in good)
        zc = sum(r[3][0] <= z <= r[3][1] for r in good)
        f_cov, z_cov, total = f_cov + fc, z_cov + zc, total + seeds
        worst_f, worst_z = max(worst_f, fe), max(worst_z, ze)
        print(
            f"{f:5.0f} {z:6.3f} {rr:4.1f} | {fe:6.3f}  {ze:9.1f}  {fc}/{seeds}      {zc}/{seeds}"
            f"        {failed}"
        )
    print(
        f"worst median errors: f {worst_f:.3f}%, zeta {worst_z:.1f}%; "
        f"coverage f {100 * f_cov / total:.0f}%, zeta {100 * z_cov / total:.0f}%"
    )
    assert worst_f < 0.3
    assert worst_z < 25.0
    assert f_cov >= 0.9 * total and z_cov >= 0.9 * total


def test_error_against_length_and_noise() -> None:
    seeds = 3
    p = plant(156.0, 0.0056, 1.41)
    print("\nplant 156 Hz, zeta 0.0056, Rr 1.41; median |error| over 3 seeds, % (f / zeta);")
    print("model fit and FRF peak: closed loop, PRBS 1 N m; ring-down: 1 N m x 2 ms pulse in")
    print("torque mode. nan: every seed refused (too short / too noisy)")
    print(" length_s | model fit      | FRF peak       | ring-down")
    for duration in (0.5, 1.0, 2.0, 4.0, 8.0):
        fits, cap = model_fit(p, duration, seeds)
        rows = [
            errors(fits, p),
            errors(peak_pick(cap, seeds), p),
            errors(ringdown(p, duration, seeds), p),
        ]
        print(f" {duration:8.1f} | " + " | ".join(f"{fe:6.3f} / {ze:5.1f}" for fe, ze, _ in rows))
    print(" noise    | model fit      | FRF peak       | ring-down   (4 s)")
    for noise in (0.02, 0.2, 0.5):
        fits, cap = model_fit(p, 4.0, seeds, noise=noise)
        rows = [
            errors(fits, p),
            errors(peak_pick(cap, seeds), p),
            errors(ringdown(p, 4.0, seeds, noise), p),
        ]
        print(f" {noise:8.2f} | " + " | ".join(f"{fe:6.3f} / {ze:5.1f}" for fe, ze, _ in rows))


def one_hour_open_loop(params: TwoMassParams) -> tuple[np.ndarray, np.ndarray]:
    """One hour at 1 kHz: PRBS torque through the ZOH plant with lag, quantised noisy speed."""
    n = 3_600_000
    torque = prbs(1.0, DT, n * DT, order=22).samples
    j = params.j_total
    num = np.array([params.jl, params.kv, params.ks]) * LAG**2
    den = np.polymul(
        [params.jm * params.jl, params.kv * j, params.ks * j, 0.0], [1, 2 * LAG, LAG**2]
    )
    numd, dend, _ = sps.cont2discrete((num, den), DT, method="zoh")
    rng = np.random.default_rng(0)
    speed = sps.lfilter(np.ravel(numd), dend, torque) + 10.0 + 0.05 * rng.standard_normal(n)
    return torque, np.round(speed / 0.15) * 0.15


def test_throughput_one_hour_of_data() -> None:
    p = plant(156.0, 0.0056, 1.41)
    torque, speed = one_hour_open_loop(p)
    start = time.perf_counter()
    from identification.frf import estimate_frf

    frf = estimate_frf(torque, speed, DT, resolution_hz=0.25)
    mode = find_resonances(frf)[0]
    t_frf = time.perf_counter() - start
    fit = fit_two_mass_records(
        torque,
        speed,
        DT,
        initial=ModalGuess(0.0015, mode.frequency_hz, 0.01, 1.4),
        lag_pole_rad_s=LAG,
    )
    elapsed = time.perf_counter() - start
    # Peak resident size of the whole process (data generation and pytest included).
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        f"\none hour at 1 kHz ({torque.size} samples): FRF + peaks {t_frf:.2f} s, "
        f"FRF + fit {elapsed:.2f} s, peak process RSS {peak / 2**20:.0f} MiB; "
        f"resonance {fit.resonance_hz:.3f} Hz ({fit.resonance_ci_hz[0]:.3f}-"
        f"{fit.resonance_ci_hz[1]:.3f}), zeta {fit.zeta_p:.5f}"
    )
    assert abs(fit.resonance_hz / 156.0 - 1) < 0.003
    assert peak < 2**30
