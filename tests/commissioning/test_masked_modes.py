"""Issue 10: a lightly damped low mode that the delivered speed loop masks is still found.

At the delivered gains the loop holds the speed so stiffly that the injected torque
hardly reaches the axis at the mode (the open loop is 20-30 dB there), so the record
fit sees the mode (a compliant Rr, its frequency to a few percent) but cannot pin it
down, and a plain Welch H1 of the same capture loses the peak's coherence too. The
identification then runs again at the probe's lower gains, where the torque reaches
the mode. Plants written for this test (``plants/masked-*.toml``), of the kinds that
failed in the benchmark: motor-side sensor, 9-30 Hz, damping ratio 0.0015-0.006 (the
9 Hz one also needs the blind search's J from the plant estimate, see its file).
The truth is computed here from the plant file by the textbook formula.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.commissioning.conftest import CliRunner, identified

PLANTS = Path(__file__).parent / "plants"


@pytest.mark.parametrize("name", ["masked-20hz.toml", "masked-30hz.toml", "masked-9hz.toml"])
def test_a_mode_the_delivered_loop_masks_is_identified_at_lower_gains(
    cli: CliRunner, name: str
) -> None:
    found = identified(cli, PLANTS / name, rel=0.002)
    # The summary's record says why the experiment ran below the delivered gains.
    experiment = found["experiment"]
    assert experiment["loop_gain"] < 0.5
    assert "could not pin down" in experiment["reason"]
    outcomes = [a["outcome"] for a in experiment["attempts"]]
    assert outcomes[-1] == "ok"
    assert any("does not pin down" in o for o in outcomes[:-1])


@pytest.mark.parametrize("name", ["light-load-8hz.toml", "light-load-6hz.toml"])
def test_a_light_loads_weak_low_mode_is_found_from_the_total_inertia(
    cli: CliRunner, name: str
) -> None:
    # Jl/Jm 0.25-0.8, motor side: no Welch peak, and the rigid-body J the blind search
    # starts from is read mostly above the mode (about Jm); from there the scan found
    # only a spurious mode near the band's top, and identify said "no resonance".
    identified(cli, PLANTS / name, rel=0.01)


def test_a_rigid_axis_is_not_excited_again(cli: CliRunner, rigid_plant: Path) -> None:
    # No compliant mode in the band (Rr indistinguishable from 1): one excitation, and
    # the no-resonance message names no lower gains.
    result = cli("identify", "--sim", "--sim-plant", str(rigid_plant))
    assert result.code == 2
    (line,) = [x for x in result.err.splitlines() if x.startswith("error: ")]
    assert line.startswith("error: no resonance between")
    assert "speed-loop gains" not in line
