"""Plants and loop structures shared by the tuning-math tests."""

from __future__ import annotations

import pytest

from identification.twomass import TwoMassParams
from tuner.design.loop import LoopStructure

# The paper's simulated plant (seed notes): omega_p = 990.5 rad/s, 157.6 Hz.
PAPER = TwoMassParams(jm=0.00062, jl=0.00084, ks=350.0, kv=0.004)
# The virtual drive's other shipped plants (drivers/virtual/plants/*.toml, copied
# here: host-side code does not read the plant): a soft belt, 40.0 Hz, Jl/Jm = 4,
# zeta_p 0.020; a stiff coupling, 299.5 Hz, zeta_p 0.0096.
BELT = TwoMassParams(jm=0.002, jl=0.008, ks=101.0, kv=0.016)
STIFF = TwoMassParams(jm=0.00062, jl=0.0005, ks=980.0, kv=0.01)


@pytest.fixture
def paper() -> TwoMassParams:
    return PAPER


@pytest.fixture
def motor_loop() -> LoopStructure:
    return LoopStructure()


@pytest.fixture
def load_loop() -> LoopStructure:
    return LoopStructure(feedback="load")
