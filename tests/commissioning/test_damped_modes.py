"""Issue 10: a heavily damped load-side mode (zeta 0.15-0.3) is reported as such.

Hand-made plants of the kind the benchmark drew as bench plants 20, 56, 113 and 129
of seed 10 (load-side sensor, zeta 0.15-0.28), each of which ended in "no two-mass
model with damping below 0.7 fits them": the fit's scan of starting points looked
at light damping only, where such a mode shows no valley, and from the rigid-body
J it read below the mode (15-25 % low: the mode already lifts the response there)
the local search sank into a wrong valley.

Each answer is checked against the plant file's own numbers and against an
independent estimate from the run file's capture: a plain Welch H1 of the plant
(S_dy / S_du) with a least-squares fit of the continuous load-side model.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import optimize, signal

from tests.commissioning.conftest import CliRunner
from tuner.archive.reader import list_runs, read_run

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PLANTS = Path(__file__).parent / "plants"


def _truth(path: Path) -> tuple[float, float]:
    """Resonance, Hz, and damping ratio of a plant file's two-mass axis."""
    p = tomllib.loads(path.read_text())["plant"]
    inv = 1.0 / p["jm"] + 1.0 / p["jl"]
    omega = math.sqrt(p["ks"] * inv)
    return omega / (2.0 * math.pi), p["kv"] * inv / (2.0 * omega)


def _welch_fit(archive: Path, start_hz: float, j_total: float) -> tuple[float, float]:
    """Resonance, Hz, and damping of a plain H1 estimate of the capture, fitted by hand.

    The injected offset d is independent of the noise: S_dy / S_du is the plant.
    Model: (1 + 2 zeta s / w) / (J s (s^2 / w^2 + 2 zeta s / w + 1)) e^(-s tau), the
    load speed per torque of a two-mass axis, fitted in log magnitude and phase.
    """
    (summary,) = list_runs(archive)
    capture = read_run(summary.path).captures["identify"]
    skip = int(capture.meta["settle_samples"])
    rate_hz = 1.0 / capture.sample_period_s
    d = capture.signals["torque_offset_nm"][skip:]
    u = capture.signals["torque_demand_nm"][skip:]
    y = capture.signals["speed_rad_s"][skip:]
    freq, s_du = signal.csd(d, u, fs=rate_hz, nperseg=1000)
    _, s_dy = signal.csd(d, y, fs=rate_hz, nperseg=1000)
    _, coherence = signal.coherence(d, y, fs=rate_hz, nperseg=1000)
    keep = (freq >= 0.3 * start_hz) & (freq <= 3.0 * start_hz) & (coherence > 0.6)
    h, s = (s_dy / s_du)[keep], 2j * math.pi * freq[keep]

    def residual(theta: np.ndarray) -> np.ndarray:
        j, w, zeta, tau = math.exp(theta[0]), 2 * math.pi * math.exp(theta[1]), *theta[2:]
        model = (1 + 2 * zeta * s / w) / (j * s * (s**2 / w**2 + 2 * zeta * s / w + 1))
        e = np.log(model * np.exp(-s * tau) / h)
        return np.concatenate([e.real, np.angle(np.exp(1j * e.imag))])

    fits = [
        optimize.least_squares(
            residual, [math.log(j_total), math.log(k * start_hz), zeta, 1e-3], method="lm"
        )
        for k in (0.9, 1.1)
        for zeta in (0.1, 0.3)
    ]
    best = min(fits, key=lambda fit: fit.cost)
    return math.exp(best.x[1]), float(best.x[2])


@pytest.mark.parametrize(
    "name", ["damped-light-load.toml", "damped-heavy-load.toml", "damped-slow-loop.toml"]
)
def test_a_heavily_damped_load_side_mode_is_identified(
    cli: CliRunner, archive: Path, name: str
) -> None:
    plant = PLANTS / name
    truth_hz, truth_zeta = _truth(plant)
    result = cli("identify", "--sim", "--sim-plant", str(plant), "--json")
    assert result.code == 0, result.err
    found = result.json()
    assert found["resonance_hz"] == pytest.approx(truth_hz, rel=0.003)
    lo, hi = found["resonance_ci_hz"]
    assert lo <= truth_hz <= hi
    assert found["damping"] == pytest.approx(truth_zeta, rel=0.05)
    z_lo, z_hi = found["damping_ci"]
    assert z_lo <= truth_zeta <= z_hi
    # An estimate that shares nothing with the tool's fit sees the same mode.
    welch_hz, welch_zeta = _welch_fit(archive, found["resonance_hz"], found["j_total"])
    assert welch_hz == pytest.approx(found["resonance_hz"], rel=0.03)
    assert welch_zeta == pytest.approx(found["damping"], rel=0.2)
