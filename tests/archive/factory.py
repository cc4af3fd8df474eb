"""Run files for the archive tests, made with the public RunWriter API."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from identification.twomass import TwoMassParams
from tuner.archive import RunWriter

SAMPLE_PERIOD_S = 1e-3
PAPER = TwoMassParams(jm=0.00062, jl=0.00084, ks=350.0, kv=0.004)


def frf_obj(freq_hz: np.ndarray, value: np.ndarray, coherence: np.ndarray | None = None) -> dict:
    obj = {"freq_hz": freq_hz, "re": value.real, "im": value.imag}
    if coherence is not None:
        obj["coherence"] = coherence
    return obj


def write_tune_run(archive: Path, node: int = 1, seed: int = 0) -> Path:
    """A run shaped like `servotune tune`: identify, apply and verify results and a step."""
    rng = np.random.default_rng(seed)
    freq = np.geomspace(5.0, 450.0, 300)
    s = 2j * np.pi * freq
    plant = PAPER.motor_speed_tf(s)
    noisy = plant * (1.0 + 0.03 * rng.standard_normal(freq.size))
    coherence = np.clip(1.0 - 0.05 * rng.random(freq.size), 0.0, 1.0)
    delay_s = PAPER.t_osc_s / 2.0
    fir = 0.5 + 0.5 * np.exp(-s * delay_s)
    kp = 0.25
    lag = 1.0 / (1.0 + s / 2000.0) ** 2
    loop = kp * (1.0 + 40.0 / s) * plant * fir * lag
    loop_unc = kp * (1.0 + 40.0 / s) * plant * lag
    t = np.arange(400) * SAMPLE_PERIOD_S
    speed = 10.0 * (1.0 - np.exp(-t / 0.01) * np.cos(2 * np.pi * 157.6 * t))
    with RunWriter.create(archive, "tune", node, ["servotune", "tune", "--sim"]) as run:
        run.write_identity({"vendor_id": 0x53455256, "product_code": 1, "name": "virtual"})
        run.write_parameters("before", {"speed_kp": kp, "fir_enable": 0})
        run.write_result(
            "identify",
            {
                "node": node,
                "frf": frf_obj(freq, noisy, coherence),
                "model": {"jm": PAPER.jm, "jl": PAPER.jl, "ks": PAPER.ks, "kv": PAPER.kv},
                "resonance_hz": PAPER.resonance_hz,
                "antiresonance_hz": PAPER.antiresonance_hz,
                "resonance_ci_hz": [PAPER.resonance_hz - 0.3, PAPER.resonance_hz + 0.3],
                "damping": PAPER.zeta_p,
                "t_osc_s": PAPER.t_osc_s,
            },
        )
        run.write_result("apply", {"compensator": "fir", "fir_delay_s": delay_s, "stored": False})
        run.write_parameters("after", {"speed_kp": kp, "fir_enable": 1})
        run.write_result(
            "verify",
            {
                "passed": True,
                "gain_margin_db": 11.0,
                "phase_margin_deg": 60.0,
                "open_loop": frf_obj(freq, loop, coherence),
                "model_open_loop": frf_obj(freq, loop),
                "model_open_loop_uncompensated": frf_obj(freq, loop_unc),
                "step": {"overshoot": 0.1, "residual_oscillation": 0.01},
            },
        )
        run.write_capture(
            "step",
            {
                "t_s": t,
                "speed_reference_rad_s": np.full(t.size, 10.0),
                "speed_rad_s": speed,
                "torque_demand_nm": np.gradient(speed, t) * PAPER.j_total,
            },
            SAMPLE_PERIOD_S,
            {"kind": "speed step", "step_rad_s": 10.0},
        )
    return run.path
