"""Issue 10: a motor-side mode under a heavy load is found though no Welch peak shows it.

With Jl/Jm 4-8 the motor-side response has a deep antiresonance and a tall peak, but
in closed loop the torque demand hardly moves at either (the coherence of the plant
estimate drops there), so the Welch FRF shows neither and the record fit searches the
whole band blind. The rigid-body J read over the low band then comes out as the
motor's inertia alone (most of that band lies above the mode, where the motor side
moves by itself; a 6 Hz mode's antiresonance lies below the band altogether): a search
started at that J as the total found no model at all ("no two-mass model with damping
below 0.7 fits them"). Plants written for this test (``plants/heavy-*.toml``), of the
kinds that failed in the benchmark: motor-side sensor, 6-15 Hz, 2 samples of delay.
The truth is computed here from the plant file by the textbook formula.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.virtual.plant import load_plant
from tests.commissioning.conftest import CliRunner, identified

PLANTS = Path(__file__).parent / "plants"


@pytest.mark.parametrize("name", ["heavy-15hz.toml", "heavy-6hz.toml"])
def test_a_heavy_load_mode_without_a_welch_peak_is_identified(cli: CliRunner, name: str) -> None:
    plant = PLANTS / name
    found = identified(cli, plant, rel=0.003)
    # The heavy load: the fitted inertia ratio Rr^2 - 1 is that of the plant.
    c = load_plant(plant)
    assert found["resonance_ratio"] ** 2 - 1.0 == pytest.approx(c.jl / c.jm, rel=0.1)
