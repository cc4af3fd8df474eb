"""Issue 10: a fit search that wanders to a degenerate two-mass model (Jl/Jm -> 0) is a
failed fit, said as one, not an internal error reaching the user.

Benchmark plant #67 of seed 10 (a heavy load behind a light motor, low delivered gains)
ended in "resonance_ratio must exceed 1, got 1.0": the local refit's fallback and its
covariance Jacobian evaluated the model unguarded where exp() had underflowed.
"""

from __future__ import annotations

from pathlib import Path

from tests.commissioning.conftest import CliRunner

PLANT = Path(__file__).parent / "plants" / "heavy-load-low-gain.toml"


def test_a_degenerate_fit_is_not_an_internal_error(cli: CliRunner) -> None:
    result = cli("identify", "--sim", "--sim-plant", str(PLANT), "--json")
    assert result.code in (0, 2), result.err
    assert "resonance_ratio" not in result.err
    assert "Traceback" not in result.err
    if result.code == 2:
        (line,) = [x for x in result.err.splitlines() if x.startswith("error: ")]
        assert "no resonance" in line
