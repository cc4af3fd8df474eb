"""Issue 10: the shared real recordings (../shared/realdata, its README) as tests.

The MATLAB files are converted here to CSV (scipy.io.loadmat) and read with
``identify --from-csv`` and its column options: no data format of our own is
involved, as for any logger's file. Skipped, saying so, when the shared folder is
absent.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from tests.commissioning.conftest import CliRunner

REPO = Path(__file__).resolve().parents[2]
# ../shared relative to the repository root (/work/shared beside /work/main).
SHARED = next(
    (p for p in (REPO.parent / "shared", Path("/work/shared")) if (p / "realdata").is_dir()),
    None,
)
pytestmark = pytest.mark.skipif(
    SHARED is None, reason="the shared real recordings (../shared/realdata) are absent"
)


def _loadmat(path: Path) -> dict:
    scipy_io = pytest.importorskip("scipy.io")
    return dict(scipy_io.loadmat(path))


def _hsm150_csv(name: str, out: Path) -> Path:
    assert SHARED is not None
    data = _loadmat(SHARED / "realdata" / "hsm150" / f"{name}.mat")["data"]
    # Columns per the README: time (s), ..., velocity (rad/s), torque command (N m).
    path = out / f"{name}.csv"
    np.savetxt(path, data[:, [0, 3, 4]], delimiter=",", header="t,w,tq", comments="")
    return path


def _mte360_csv(name: str, out: Path) -> Path:
    assert SHARED is not None
    m = _loadmat(SHARED / "realdata" / "mte360" / f"{name}.mat")
    table = np.hstack([m["t"], m["u"], m["v1"]])
    path = out / f"{name}.csv"
    np.savetxt(path, table, delimiter=",", header="t,u,v1", comments="")
    return path


def test_the_rigid_hsm150_rig_reports_no_resonance_with_one_consistent_message(
    cli: CliRunner, tmp_path: Path
) -> None:
    errors = []
    for name in ("idf_neg_0.04_1", "idf_pos_0.06_1"):
        path = _hsm150_csv(name, tmp_path)
        result = cli(
            "identify", "--from-csv", str(path), "--time-column", "t", "--speed-column", "w",
            "--torque-column", "tq",
        )  # fmt: skip
        assert result.code == 2, result.out
        errors.append(result.err.strip())
    # One message: the same words (the numbers aside) naming what the data lack.
    assert len({re.sub(r"\d+(\.\d+)?", "#", err) for err in errors}) == 1, errors
    for err in errors:
        assert len(err.splitlines()) == 1
        assert err.startswith("error: no resonance between 2 and 450 Hz that the data support")
        assert "the torque reached the axis (coherence >= 0.6) in only" in err
        # Advice for a file: an analysis option, never an experiment's.
        assert err.endswith("a rigid axis there needs no compensator, else search another "
                            "band (--band)")  # fmt: skip
        for live_only in ("--amplitude", "--duration", "--loop-gain", "SYNC"):
            assert live_only not in err


@pytest.mark.parametrize("name", ["velocity_response_1_5", "velocity_response_2"])
def test_the_damped_mte360_cart_reports_its_mode_or_says_the_data_cannot_support_one(
    cli: CliRunner, tmp_path: Path, name: str
) -> None:
    path = _mte360_csv(name, tmp_path)
    result = cli(
        "identify", "--from-csv", str(path), "--time-column", "t", "--torque-column", "u",
        "--speed-column", "v1", "--json",
    )  # fmt: skip
    if result.code == 0:
        found = result.json()
        assert 2.6 <= found["resonance_hz"] <= 3.3
        assert 0.15 <= found["damping"] <= 0.4
    else:
        # The cart is driven by a voltage: its back-EMF holds it to the ground, and the
        # two-mass model (a free rigid body) cannot describe it. Said plainly, once.
        assert result.code == 2
        err = result.err.strip()
        assert len(err.splitlines()) == 1
        assert err.startswith("error: no resonance between 2 and 450 Hz that the data support")
        assert "the speed does not integrate the torque" in err
        assert "a rigid axis" not in err  # it is not rigid: no advice that says so


# Issue 10, honest intervals: two runs of the same experiment must agree. Where a mode
# is found its 95 % intervals overlap (and meet the README's reference range); where
# the data support none, both runs say so in the same words.
REPEATS = {
    "hsm150": (("idf_neg_0.04_1", "idf_pos_0.06_1"), None),
    "mte360": (("velocity_response_1_5", "velocity_response_2"), (2.8, 3.1)),
}


@pytest.mark.parametrize("rig", sorted(REPEATS))
def test_repeat_runs_of_one_experiment_give_overlapping_intervals_or_the_same_refusal(
    cli: CliRunner, tmp_path: Path, rig: str
) -> None:
    names, reference_hz = REPEATS[rig]
    outcomes = []
    for name in names:
        if rig == "hsm150":
            path = _hsm150_csv(name, tmp_path)
            columns = ("--time-column", "t", "--speed-column", "w", "--torque-column", "tq")
        else:
            path = _mte360_csv(name, tmp_path)
            columns = ("--time-column", "t", "--speed-column", "v1", "--torque-column", "u")
        result = cli("identify", "--from-csv", str(path), *columns, "--json")
        assert result.code in (0, 2), result.err
        outcomes.append(result)
    codes = {r.code for r in outcomes}
    assert len(codes) == 1, [r.err for r in outcomes]  # both find a mode, or neither
    if codes == {2}:
        # The same verdict for the same band (the reason's wording may differ per run).
        verdict = re.compile(r"error: (no resonance between \S+ and \S+ Hz)")
        found = [verdict.match(r.err) for r in outcomes]
        assert all(found), [r.err for r in outcomes]
        assert len({m.group(1) for m in found if m is not None}) == 1
        return
    intervals = [r.json()["resonance_ci_hz"] for r in outcomes]
    assert max(lo for lo, _ in intervals) <= min(hi for _, hi in intervals)
    assert reference_hz is not None
    for lo, hi in intervals:
        assert lo <= reference_hz[1] and hi >= reference_hz[0]
    for r in outcomes:
        assert r.json()["interval_basis"] in ("fit", "segments")
