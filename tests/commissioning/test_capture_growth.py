"""The growth check of a capture: a stable mode building up is no unstable loop.

Issue 10: a lightly damped low mode seen by a load-side sensor rings up from rest
for seconds under a stationary excitation (its time constant 1 / (zeta omega) is
longer than the record), so the loop's torque grows over the record although the
loop is stable. Such a capture must be accepted; one of a loop above its stability
limit must still be refused. The plants here are simulated by the test-only drive
model (two-mass plant, PI at the control period, quantised sensor), and where each
sits against its stability limit comes from the discrete loop's poles
(``tuner.design.margins``), independently of the check under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.capture import Capture
from identification.excitation import prbs
from tests.identification.plant_sim import Capture as SimCapture
from tests.identification.plant_sim import plant, simulate
from tuner.commissioning import analysis
from tuner.design.loop import LoopStructure, SpeedGains
from tuner.design.margins import max_stable_gain_multiplier

SYNC_S = 1e-3
SETTLE = 300
SETPOINT_RAD_S = 10.0


def run(
    resonance_hz: float,
    zeta: float,
    jl_over_jm: float,
    fraction_of_limit: float,
    duration_s: float,
    feedback: str = "load",
) -> Capture:
    """A settle then a PRBS, at ``fraction_of_limit`` of the loop's stability limit."""
    params = plant(resonance_hz, zeta, math.sqrt(1.0 + jl_over_jm))
    j = params.jm + params.jl
    base = SpeedGains(kp=j * 2 * math.pi * 5.0, ki=j * 2 * math.pi * 5.0 * 2 * math.pi * 0.5)
    limit = max_stable_gain_multiplier(params, LoopStructure(125e-6, 2000.0, 0, feedback), base)
    gains = base.scaled(fraction_of_limit * limit)
    amplitude_nm = 0.3 * j / 0.00146
    injected = np.concatenate(
        [np.zeros(SETTLE), prbs(amplitude_nm, SYNC_S, duration_s, seed=2).samples]
    )
    sim = simulate(
        params,
        injected,
        gains=(gains.kp, gains.ki),
        seed=4,
        feedback=feedback,
        speed_setpoint_rad_s=SETPOINT_RAD_S,
        quantum_rad_s=0.01,
        noise_rad_s=0.005,
        sync_period_s=SYNC_S,
    )
    return as_capture(sim)


def as_capture(sim: SimCapture) -> Capture:
    """The simulated samples as the drive layer's velocity-mode capture."""
    n = sim.torque_nm.shape[0]
    return Capture(
        sample_period_s=SYNC_S,
        mode="velocity",
        t_s=np.arange(n) * SYNC_S,
        torque_offset_nm=sim.injected_nm[:, 0],
        target_velocity_rad_s=np.full(n, SETPOINT_RAD_S),
        target_torque_nm=np.zeros(n),
        torque_demand_nm=sim.torque_nm[:, 0],
        speed_rad_s=sim.speed_rad_s[:, 0],
        statusword=np.zeros(n, dtype=np.uint16),
        lost=np.zeros(n, dtype=bool),
    )


def problem(cap: Capture) -> str | None:
    return analysis.capture_problem(
        cap, skip=SETTLE, clamp_nm=1e9, open_loop=False, stationary=True
    )


@pytest.mark.parametrize(
    ("resonance_hz", "zeta", "jl_over_jm", "fraction", "duration_s"),
    [
        (22.0, 0.003, 2.5, 0.1, 1.0),  # a one-second probe at a tenth of the limit
        (21.0, 0.003, 2.8, 0.5, 1.0),
        (8.0, 0.001, 8.0, 0.3, 1.0),  # low mode, big inertia ratio
        (6.0, 0.002, 9.0, 0.8, 1.0),
        (22.0, 0.003, 2.7, 0.5, 4.0),  # a whole excitation of 4 s
    ],
)
def test_a_stable_lightly_damped_mode_ringing_up_is_accepted(
    resonance_hz: float,
    zeta: float,
    jl_over_jm: float,
    fraction: float,
    duration_s: float,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cap = run(resonance_hz, zeta, jl_over_jm, fraction, duration_s)
    assert problem(cap) is None
    # The kind of capture that fooled the check: judged by the growth ratios alone
    # (no bound on how fast it grows), it is refused.
    monkeypatch.setattr(analysis, "GROWTH_POWER_MAX", -math.inf)
    assert "grew over the record" in (problem(cap) or "")


@pytest.mark.parametrize(
    ("resonance_hz", "zeta", "jl_over_jm", "fraction", "duration_s", "feedback"),
    [
        (22.0, 0.003, 2.7, 1.5, 4.0, "load"),  # a slow runaway
        (35.0, 0.02, 0.44, 1.01, 2.0, "motor"),  # just past the limit
    ],
)
def test_a_loop_above_its_limit_is_still_refused(
    resonance_hz: float,
    zeta: float,
    jl_over_jm: float,
    fraction: float,
    duration_s: float,
    feedback: str,
) -> None:
    cap = run(resonance_hz, zeta, jl_over_jm, fraction, duration_s, feedback)
    found = problem(cap)
    assert found is not None and "grew over the record" in found
