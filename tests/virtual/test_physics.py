"""The mechanics behind the bus: resonance, rigid body, compensators, gain limit.

All measured through the bus (canopen SDO for settings, TPDOs in lockstep),
with the sensor made ideal so that the numbers can be compared tightly.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from drivers.virtual.plant import load_plant, shipped_plant_names, shipped_plant_path
from tests.virtual.conftest import Bench, ideal

SYNC_PERIOD_S = 1e-3


def damped_pole(x: np.ndarray, period_s: float) -> tuple[float, float]:
    """Natural frequency (rad/s) and damping of a sampled free oscillation.

    A sampled damped sinusoid obeys x[n] = c1 x[n-1] + c2 x[n-2]; the roots of
    z^2 - c1 z - c2 are exp(s T) of the continuous poles.
    """
    a = np.column_stack([x[1:-1], x[:-2]])
    (c1, c2), *_ = np.linalg.lstsq(a, x[2:], rcond=None)
    s = np.log(np.roots([1.0, -c1, -c2])[0].astype(complex)) / period_s
    return float(abs(s)), float(-s.real / abs(s))


def torque_per_mille(bench: Bench, torque_nm: float) -> int:
    return round(torque_nm / bench.drive.plant.rated_torque_nm * 1000.0)


@pytest.mark.parametrize("name", shipped_plant_names())
def test_free_oscillation_matches_omega_p_and_zeta_p(
    make_bench: Callable[..., Bench], name: str
) -> None:
    plant = ideal(load_plant(shipped_plant_path(name)))
    bench = make_bench(plant)
    host, sdo = bench.host, bench.host.node.sdo
    # Motor speed whatever the feedback side (paper-load feeds back the load).
    host.map_tpdo(1, [(0x6041, 0), (0x2203, 0)])
    host.operational()
    host.enable(mode=10)
    pulse = torque_per_mille(bench, 2.0)

    def each(k: int) -> None:
        if k in (2, 3):
            sdo[0x6071].raw = pulse if k == 2 else 0

    data = host.run(450, each)
    differential = data["speed"] - data["load_speed"]
    # From 20 ms on the current loop's own modes (2000 rad/s) have died out.
    omega, zeta = damped_pole(differential[25:], SYNC_PERIOD_S)
    assert np.max(np.abs(differential[25:])) > 0.5  # the pulse did excite the mode
    assert omega == pytest.approx(plant.omega_p_rad_s, rel=1e-3)
    assert zeta == pytest.approx(plant.zeta_p, rel=0.02)


@pytest.mark.parametrize("name", shipped_plant_names())
def test_rigid_body_acceleration_is_torque_over_total_inertia(
    make_bench: Callable[..., Bench], name: str
) -> None:
    plant = ideal(load_plant(shipped_plant_path(name)))
    bench = make_bench(plant)
    bench.host.enable(mode=10)
    bench.host.operational()
    torque_nm = 0.5
    bench.host.node.sdo[0x6071].raw = torque_per_mille(bench, torque_nm)
    data = bench.host.run(120)
    applied_nm = torque_per_mille(bench, torque_nm) * plant.rated_torque_nm / 1000.0
    centre = (plant.jm * data["speed"] + plant.jl * data["load_speed"]) / plant.j_total
    t = np.arange(centre.size) * SYNC_PERIOD_S
    slope = np.polyfit(t[20:], centre[20:], 1)[0]
    assert slope == pytest.approx(applied_nm / plant.j_total, rel=1e-3)


def residual_after_torque_step(bench: Bench, setup: Callable[[], None]) -> float:
    """Peak differential-speed oscillation after a torque step (CST)."""
    host, sdo = bench.host, bench.host.node.sdo
    setup()
    host.enable(mode=10)
    host.operational()
    host.run(5)
    sdo[0x6071].raw = torque_per_mille(bench, 1.0)
    data = host.run(150)
    differential = (data["speed"] - data["load_speed"])[20:]
    return float(np.max(np.abs(differential - differential.mean())))


def test_fir_with_half_period_delay_and_matched_notch_suppress_the_ringing(
    make_bench: Callable[..., Bench],
) -> None:
    plant = ideal(load_plant(shipped_plant_path("paper")))
    t_osc_s = 2.0 * math.pi / plant.omega_p_rad_s
    settings = {
        "none": [],
        "fir": [((0x2101, 1), t_osc_s / 2.0), ((0x2100, 0), 1)],
        "notch": [
            ((0x2103, 1), plant.resonance_hz),
            ((0x2103, 2), plant.zeta_p),  # the notch's zeros on the plant's poles
            ((0x2103, 3), 0.5),
            ((0x2100, 0), 3),
        ],
    }
    results = {}
    for label, writes in settings.items():
        bench = make_bench(plant)

        def setup(bench: Bench = bench, writes: list = writes) -> None:
            for (index, sub), value in writes:
                obj = bench.host.node.sdo[index]
                (obj[sub] if sub else obj).raw = value

        results[label] = residual_after_torque_step(bench, setup)
    assert results["none"] > 1.0
    assert results["fir"] < 0.03 * results["none"]
    assert results["notch"] < 0.15 * results["none"]


@pytest.mark.parametrize(("gain", "grows"), [(1.20, True), (1.05, False)])
def test_p_gain_stability_limit_of_the_paper_plant(
    make_bench: Callable[..., Bench], gain: float, grows: bool
) -> None:
    plant = ideal(load_plant(shipped_plant_path("paper")))
    assert plant.feedback == "motor" and plant.control_period_s == 125e-6
    bench = make_bench(plant)
    host, sdo = bench.host, bench.host.node.sdo
    sdo[0x2000][1].raw = gain * plant.j_total * plant.omega_p_rad_s
    sdo[0x2000][2].raw = 0.0
    sdo[0x2100].raw = 0
    host.enable(mode=9)
    host.operational()
    sdo[0x60FF].raw = 1000  # a 1 rad/s speed step
    data = host.run(250)
    error = data["speed"] - 1.0
    early = np.max(np.abs(error[40:90]))
    late = np.max(np.abs(error[200:250]))
    assert early > 0.01
    if grows:
        assert late > 3.0 * early
    else:
        assert late < 0.3 * early


def test_load_side_feedback_puts_the_resonance_inside_the_loop(
    make_bench: Callable[..., Bench],
) -> None:
    """A gain that is well damped with the motor sensor goes unstable with the load sensor."""
    outcomes = {}
    for name in ("paper", "paper-load"):
        plant = ideal(load_plant(shipped_plant_path(name)))
        bench = make_bench(plant)
        host, sdo = bench.host, bench.host.node.sdo
        sdo[0x2000][1].raw = 0.4 * plant.j_total * plant.omega_p_rad_s
        sdo[0x2000][2].raw = 0.0
        host.enable(mode=9)
        host.operational()
        sdo[0x60FF].raw = 1000
        data = host.run(200)
        error = np.abs(data["speed"] - 1.0)
        faulted = bool(data["status"][-1] & 0x08)
        outcomes[name] = faulted or error[150:].max() > 3.0 * error[30:60].max()
    assert outcomes == {"paper": False, "paper-load": True}
