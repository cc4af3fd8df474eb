"""Issue 10, honest intervals: 95 % intervals that cover the truth under stress.

Open-loop two-mass captures (tests/identification/plant_sim.py) with (a) white
sensor noise, (b) coloured (AR(1)) sensor noise and (c) a current-loop lag that
the fitted model lacks. The fit's own interval assumes white residuals and a
right model; in (c) it misses the truth. The final interval is the hull of the
fit's interval and the Student-t interval of the resonance over K segments of
the record (identification.uncertainty), so it covers the truth at least as
often as the segments' interval does: that is counted over 40 seeds per case,
each against the whole-record fit of one seed (its shape and start; re-fitting
every seed would take a minute). End to end, identify() and the command line
must carry the final interval and say what set it.
"""

from __future__ import annotations

import functools
import json
import statistics
from pathlib import Path

import numpy as np
import pytest
from scipy import signal as sps

from identification.excitation import prbs
from identification.identify import Identification, identify
from identification.uncertainty import combine, segment_spread
from tests.identification.plant_sim import plant, simulate

DT = 1e-3
SEEDS = 40
DURATION_S = 2.0
TRUTH = plant(150.0, 0.01, 1.5)
#: The simulator's current-loop lag, rad/s, and the slower one of case (c).
LAG_RAD_S = 2000.0
UNMODELLED_LAG_RAD_S = 900.0
CASES = ("white", "coloured", "model_error")


@functools.cache
def _captures(case: str) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Torque and measured speed, shape (n, SEEDS), and the lag the fit is told of."""
    excitation = prbs(0.5, DT, DURATION_S, seed=1).samples
    if case == "white":
        cap = simulate(TRUTH, excitation, seeds=SEEDS, seed=3, closed_loop=False, noise_rad_s=0.3)
        return cap.torque_nm, cap.speed_rad_s, LAG_RAD_S
    if case == "coloured":
        cap = simulate(TRUTH, excitation, seeds=SEEDS, seed=3, closed_loop=False, noise_rad_s=0.0)
        # AR(1) with pole 0.95: most of the noise power below 10 Hz, some at the mode.
        white = np.random.default_rng(5).standard_normal(cap.speed_rad_s.shape) * 0.3
        coloured = sps.lfilter([1.0], [1.0, -0.95], white, axis=0)
        return cap.torque_nm, cap.speed_rad_s + coloured, LAG_RAD_S
    cap = simulate(
        TRUTH,
        excitation,
        seeds=SEEDS,
        seed=3,
        closed_loop=False,
        noise_rad_s=0.3,
        lag_pole_rad_s=UNMODELLED_LAG_RAD_S,
    )
    return cap.torque_nm, cap.speed_rad_s, None  # the fit knows of no lag


@functools.cache
def _identified(case: str, seed: int) -> Identification:
    torque, speed, lag = _captures(case)
    return identify(torque[:, seed], speed[:, seed], DT, lag_pole_rad_s=lag)


def _covers(ci: tuple[float, float], truth: float) -> bool:
    return ci[0] <= truth <= ci[1]


@pytest.mark.parametrize("case", CASES)
def test_the_interval_covers_the_true_resonance_in_at_least_90_percent_of_seeds(
    case: str,
) -> None:
    torque, speed, _ = _captures(case)
    fit = _identified(case, 0).model
    truth = TRUTH.resonance_hz
    spreads = [segment_spread(torque[:, s], speed[:, s], DT, fit) for s in range(SEEDS)]
    assert all(sp is not None and sp.segments >= 5 for sp in spreads)
    finals = [combine(fit, sp).resonance_ci_hz for sp in spreads]
    covered = sum(_covers(ci, truth) for ci in finals)
    assert covered >= 0.9 * SEEDS, f"{case}: {covered}/{SEEDS}"
    # Honest, not merely wide: the median half-width stays below 0.2 % of the mode.
    half = statistics.median((hi - lo) / 2.0 for lo, hi in finals)
    assert half < 0.002 * truth
    # Damping too: its segment interval covers the truth in most seeds.
    zeta_cov = sum(_covers(combine(fit, sp).zeta_ci, TRUTH.zeta_p) for sp in spreads)
    assert zeta_cov >= 0.8 * SEEDS, f"{case}: damping {zeta_cov}/{SEEDS}"


def test_a_lag_the_model_lacks_widens_the_interval_by_the_segments() -> None:
    found = _identified("model_error", 0)
    truth = TRUTH.resonance_hz
    assert found.interval is not None
    # The fit alone claims a precision it does not have ...
    assert not _covers(found.interval.fit_resonance_ci_hz, truth)
    # ... the final interval (the one on the result) covers the truth, and says why.
    assert _covers(found.resonance_ci_hz, truth)
    assert found.interval.basis == "segments"
    assert found.interval.segments >= 5
    assert found.model.t_osc_ci_s[0] < 1.0 / truth < found.model.t_osc_ci_s[1]


def test_two_runs_of_the_same_experiment_give_overlapping_intervals() -> None:
    # Repeat runs: another noise realisation of the same coloured, mis-modelled capture.
    first, second = _identified("model_error", 0), _identified("model_error", 1)
    (lo1, hi1), (lo2, hi2) = first.resonance_ci_hz, second.resonance_ci_hz
    assert max(lo1, lo2) <= min(hi1, hi2)
    assert _covers(first.resonance_ci_hz, TRUTH.resonance_hz)
    assert _covers(second.resonance_ci_hz, TRUTH.resonance_hz)


def test_a_record_too_short_to_cut_keeps_the_fit_interval_and_says_so() -> None:
    torque, speed, lag = _captures("white")
    n = 600  # 0.6 s: two segments at most resolve a 150 Hz mode in their local band
    found = identify(torque[:n, 0], speed[:n, 0], DT, lag_pole_rad_s=lag)
    assert found.interval is not None
    assert found.interval.segments == 0
    assert found.interval.basis == "fit"
    assert found.resonance_ci_hz == found.interval.fit_resonance_ci_hz
    assert "too short" in found.interval.describe()


def test_identify_from_csv_shows_what_set_the_interval(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tuner.cli import run

    torque, speed, _ = _captures("model_error")
    path = tmp_path / "capture.csv"
    t = np.arange(torque.shape[0]) * DT
    np.savetxt(
        path, np.column_stack([t, torque[:, 0], speed[:, 0]]), delimiter=",",
        header="t,tq,w", comments="",
    )  # fmt: skip
    args = ["identify", "--from-csv", str(path), "--time-column", "t", "--torque-column", "tq",
            "--speed-column", "w", "--archive", str(tmp_path / "runs")]  # fmt: skip
    assert run([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["interval_basis"] == "segments"
    assert out["interval_segments"] >= 5
    lo, hi = out["resonance_ci_hz"]
    f_lo, f_hi = out["fit_resonance_ci_hz"]
    assert lo <= f_lo and hi >= f_hi and (lo, hi) != (f_lo, f_hi)
    assert lo <= TRUTH.resonance_hz <= hi
    assert "spread between" in out["interval_includes"]
    assert run(args) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "resonance" in x)
    assert f"widened by the spread of {out['interval_segments']} segments" in line
