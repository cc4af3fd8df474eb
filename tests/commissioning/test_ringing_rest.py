"""Issue 10: an axis whose low, lightly damped mode rings on after an attempt is braked
to rest (judged on a window, not one read) and identified, not refused "not at rest"."""

from __future__ import annotations

import math
from pathlib import Path

from drivers.virtual.plant import load_plant
from tests.commissioning.conftest import CliRunner

PLANT = Path(__file__).parent / "plants" / "ringing-load.toml"


def test_a_ringing_load_side_mode_is_braked_to_rest_and_identified(cli: CliRunner) -> None:
    result = cli("identify", "--sim", "--sim-plant", str(PLANT), "--json")
    assert result.code == 0, result.err
    found = result.json()
    # The test may read the plant: the host does not.
    p = load_plant(PLANT)
    truth_hz = math.sqrt(p.ks * (1.0 / p.jm + 1.0 / p.jl)) / (2.0 * math.pi)
    assert abs(found["resonance_hz"] / truth_hz - 1.0) < 0.01
    lo, hi = found["resonance_ci_hz"]
    assert lo <= truth_hz <= hi
