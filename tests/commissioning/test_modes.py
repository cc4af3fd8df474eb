"""Issue 10: every mode that matters is reported; the designed-for one is marked.

A three-inertia chain (two torsional modes) recorded open loop and read with
``identify --from-csv``: the two-mass fit takes one mode, the other must be named.
The modes are computed here from the chain's matrices (numpy eigenvalues).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import signal as sps

from identification.excitation import prbs
from tests.commissioning.conftest import CliRunner

DT = 1e-3
J = (3e-4, 6e-4, 6e-4)  # motor, middle, end inertia, kg m^2
K = (150.0, 40.0)  # shaft stiffnesses, N m/rad
C = 0.003  # shaft damping scale, N m s/rad


def _chain() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """State [angles(3), speeds(3)]; input motor torque; output motor speed."""
    j = np.diag(J)
    k = np.array([[K[0], -K[0], 0.0], [-K[0], K[0] + K[1], -K[1]], [0.0, -K[1], K[1]]])
    c = k / np.array(K).mean() * C
    jinv = np.linalg.inv(j)
    a = np.block([[np.zeros((3, 3)), np.eye(3)], [-jinv @ k, -jinv @ c]])
    b = np.zeros((6, 1))
    b[3, 0] = 1.0 / J[0]
    out = np.zeros((1, 6))
    out[0, 3] = 1.0
    return a, b, out


def _modes_hz() -> list[float]:
    j = np.diag(J)
    k = np.array([[K[0], -K[0], 0.0], [-K[0], K[0] + K[1], -K[1]], [0.0, -K[1], K[1]]])
    w2 = np.sort(np.linalg.eigvals(np.linalg.inv(j) @ k).real)
    return [math.sqrt(v) / (2 * math.pi) for v in w2 if v > 1e-6]


@pytest.fixture
def chain_csv(tmp_path: Path) -> Path:
    a, b, out = _chain()
    ad, bd, cd, dd, _ = sps.cont2discrete((a, b, out, np.zeros((1, 1))), DT, method="zoh")
    torque = prbs(0.05, DT, 8.0, seed=5).samples
    _, speed, _ = sps.dlsim((ad, bd, cd, dd, DT), torque)
    rng = np.random.default_rng(1)
    speed = speed[:, 0] + 1e-4 * rng.standard_normal(torque.size)
    path = tmp_path / "chain.csv"
    t = np.arange(torque.size) * DT
    np.savetxt(path, np.column_stack([t, torque, speed]), delimiter=",",
               header="time_s,torque_nm,speed_rad_s", comments="")  # fmt: skip
    return path


def test_a_second_mode_is_reported_and_the_designed_one_marked(
    cli: CliRunner, chain_csv: Path
) -> None:
    first, second = _modes_hz()
    result = cli("identify", "--from-csv", str(chain_csv), "--json")
    assert result.code == 0, result.err
    found = result.json()
    fitted = found["resonance_hz"]
    # The fit takes one of the two modes ...
    assert min(abs(fitted / first - 1), abs(fitted / second - 1)) < 0.02
    # ... marks it among the reported peaks and says why ...
    marked = [m for m in found["modes"] if m["designed_for"]]
    assert len(marked) == 1
    assert marked[0]["hz"] == pytest.approx(fitted, rel=0.05)
    assert f"{fitted:.4g} Hz" in found["design_mode"]
    assert "model-error floor" in found["interval_includes"]


def test_the_mode_not_fitted_is_named_not_hidden(cli: CliRunner, chain_csv: Path) -> None:
    first, second = _modes_hz()
    found = cli("identify", "--from-csv", str(chain_csv), "--json").json()
    fitted = found["resonance_hz"]
    other = second if abs(fitted / first - 1) < abs(fitted / second - 1) else first
    # The fit takes one mode and names the other one, with its strength, instead of hiding it.
    reported = [m["hz"] for m in found["modes"] if not m["designed_for"]]
    # A peak bin of the Welch FRF (1 Hz bins here), not a fit: within two bins.
    assert any(abs(hz - other) <= 2.0 for hz in reported), (other, reported)
    named = [
        float(m.group(1))
        for w in found["warnings"]
        if (m := re.search(r"second resonance at ([0-9.]+) Hz", w))
    ]
    assert any(abs(hz - other) <= 2.0 for hz in named), found["warnings"]
