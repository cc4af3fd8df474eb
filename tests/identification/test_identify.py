"""identify(): resonance, damping and intervals from synthetic drive captures."""

from __future__ import annotations

import statistics

import numpy as np
import pytest
from scipy import signal as sps

from identification.errors import (
    GroundedAxisError,
    InsufficientDataError,
    InvalidSignalError,
    NoResonanceError,
    NyquistLimitError,
)
from identification.excitation import multisine, prbs
from identification.identify import identify
from identification.twomass import SpeedLoop, TwoMassParams
from tests.identification.plant_sim import plant, simulate, speed_loop_gains

DT = 1e-3
LAG = 2000.0


def closed_loop_results(params: TwoMassParams, seeds: int, seed: int = 0, duration_s: float = 4.0):
    kp, ki, _ = speed_loop_gains(params)
    excitation = prbs(1.0, DT, duration_s, seed=1 + seed)
    cap = simulate(params, excitation.samples, seeds=seeds, seed=seed, gains=(kp, ki))
    return [
        identify(
            cap.torque_nm[:, s],
            cap.speed_rad_s[:, s],
            DT,
            injected_nm=cap.injected_nm[:, s],
            speed_loop=SpeedLoop(kp, ki),
            lag_pole_rad_s=LAG,
        )
        for s in range(seeds)
    ]


# A representative corner subset of the accuracy matrix (the benchmark runs all of it).
CASES = [(30.0, 0.003, 3.0), (156.0, 0.0056, 1.41), (300.0, 0.05, 1.1), (100.0, 0.01, 2.0)]


@pytest.mark.parametrize(("resonance_hz", "zeta", "ratio"), CASES)
def test_closed_loop_motor_side_meets_the_accuracy_target(
    resonance_hz: float, zeta: float, ratio: float
) -> None:
    results = closed_loop_results(plant(resonance_hz, zeta, ratio), seeds=3)
    f_err = [abs(r.resonance_hz / resonance_hz - 1.0) for r in results]
    z_err = [abs(r.zeta_p / zeta - 1.0) for r in results]
    assert statistics.median(f_err) < 0.003
    assert statistics.median(z_err) < 0.25
    covered = sum(r.resonance_ci_hz[0] <= resonance_hz <= r.resonance_ci_hz[1] for r in results)
    assert covered >= 2
    for r in results:
        assert r.t_osc_ci_s[0] < r.t_osc_s < r.t_osc_ci_s[1]
        assert r.model.resonance_ratio == pytest.approx(ratio, rel=0.05)
        assert r.closed_loop and r.open_loop_frf is not None


def test_intervals_cover_the_truth_in_most_seeds() -> None:
    truth = plant(156.0, 0.0056, 1.41)
    results = closed_loop_results(truth, seeds=8, seed=11)
    f_cov = sum(r.resonance_ci_hz[0] <= truth.resonance_hz <= r.resonance_ci_hz[1] for r in results)
    z_cov = sum(r.zeta_p_ci[0] <= truth.zeta_p <= r.zeta_p_ci[1] for r in results)
    assert f_cov >= 7
    assert z_cov >= 7
    assert not any("periodic" in w for r in results for w in r.warnings)


def test_closed_loop_without_the_gains_warns_about_damping() -> None:
    params = plant(156.0, 0.0056, 1.41)
    kp, ki, _ = speed_loop_gains(params)
    cap = simulate(params, prbs(1.0, DT, 4.0).samples, gains=(kp, ki))
    result = identify(
        cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT, injected_nm=cap.injected_nm[:, 0]
    )
    assert any("speed-loop gains" in w for w in result.warnings)
    assert result.resonance_hz == pytest.approx(156.0, rel=0.02)


def test_open_loop_load_side_finds_the_mode_and_says_rr_is_assumed() -> None:
    params = plant(80.0, 0.01, 1.6)
    cap = simulate(params, prbs(0.3, DT, 4.0).samples, closed_loop=False, feedback="load")
    result = identify(
        cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT, feedback="load", lag_pole_rad_s=LAG
    )
    assert result.resonance_hz == pytest.approx(80.0, rel=0.003)
    assert result.zeta_p == pytest.approx(0.01, rel=0.25)
    assert any("load-side" in w for w in result.warnings)
    assert np.isnan(result.model.resonance_ratio_ci[0])


def test_a_rigid_axis_reports_no_resonance() -> None:
    # Shaft so stiff that the mode sits far above the band (and is not excited).
    params = TwoMassParams.from_modal(0.00146, 20_000.0, 1.05, 0.05)
    cap = simulate(params, prbs(1.0, DT, 4.0).samples, closed_loop=False)
    with pytest.raises(NoResonanceError, match="no resonance between"):
        identify(cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT, lag_pole_rad_s=LAG)


def test_an_axis_held_to_the_ground_is_said_to_be_beyond_the_model() -> None:
    # A 10 Hz two-mass axis whose motor has viscous friction to the ground (0.2 N m s/rad,
    # a voltage drive's back-EMF): below 30 Hz the speed follows the torque, it does not
    # integrate it. The two-mass model has no such term: one plain message, no mode.
    jm = jl = 5e-4
    omega = 2.0 * np.pi * 10.0
    ks, kv = omega**2 / (1 / jm + 1 / jl), 2 * 0.05 * omega / (1 / jm + 1 / jl)
    b = 0.2
    a = np.array(
        [[0.0, 1.0, -1.0], [-ks / jm, -(kv + b) / jm, kv / jm], [ks / jl, kv / jl, -kv / jl]]
    )
    ad, bd, cd, dd, _ = sps.cont2discrete(
        (a, np.array([[0.0], [1 / jm], [0.0]]), np.array([[0.0, 1.0, 0.0]]), np.zeros((1, 1))),
        DT,
        method="zoh",
    )
    u = prbs(0.1, DT, 4.0).samples
    _, y, _ = sps.dlsim((ad, bd, cd, dd, DT), u)
    y = y[:, 0] + np.random.default_rng(1).normal(0.0, 0.01, u.size)
    with pytest.raises(GroundedAxisError, match="the speed does not integrate the torque"):
        identify(u, y, DT)


def test_a_resonance_near_nyquist_is_refused() -> None:
    params = plant(440.0, 0.01, 2.0)
    cap = simulate(params, prbs(1.0, DT, 4.0).samples, closed_loop=False, lag_pole_rad_s=None)
    with pytest.raises(NyquistLimitError, match="sample rate"):
        identify(cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT)


def test_bad_signals_are_refused_with_a_clear_error() -> None:
    torque = prbs(1.0, DT, 1.0).samples
    speed = np.cumsum(torque) * 0.01
    with pytest.raises(InvalidSignalError, match="NaN"):
        identify(torque, np.where(np.arange(speed.size) == 7, np.nan, speed), DT)
    with pytest.raises(InvalidSignalError, match="different lengths"):
        identify(torque, speed[:-1], DT)
    with pytest.raises(InvalidSignalError, match="constant"):
        identify(torque, np.zeros_like(speed), DT)
    clipped = np.clip(np.random.default_rng(0).normal(size=torque.size), -1.0, 1.0)
    with pytest.raises(InvalidSignalError, match="saturated"):
        identify(clipped, speed, DT)
    with pytest.raises(InsufficientDataError):
        identify(torque[:10], speed[:10], DT)


def test_a_periodic_excitation_is_flagged_for_its_damping_interval() -> None:
    params = plant(100.0, 0.01, 2.0)
    kp, ki, _ = speed_loop_gains(params)
    periodic = multisine(1.0, DT, (1.0, 450.0), period_s=1.0, periods=2)
    cap = simulate(params, periodic.samples, gains=(kp, ki), seed=3)
    result = identify(
        cap.torque_nm[:, 0],
        cap.speed_rad_s[:, 0],
        DT,
        injected_nm=cap.injected_nm[:, 0],
        speed_loop=SpeedLoop(kp, ki),
        lag_pole_rad_s=LAG,
    )
    assert result.resonance_hz == pytest.approx(100.0, rel=0.003)
    assert any("periodic excitation" in w for w in result.warnings)


def test_a_long_record_is_checked_for_repeats_without_the_whole_autocorrelation() -> None:
    from identification.excitation import prbs
    from identification.identify import LINE_SPECTRUM_WINDOW, _line_spectrum, _repeats_exact

    rng = np.random.default_rng(5)
    # Longer than four windows: the windowed check. A period longer than the window,
    # one shorter, and records that never repeat.
    long_period = np.tile(prbs(1.0, DT, order=17, seed=1).samples, 3)
    short_period = np.tile(prbs(1.0, DT, order=13, seed=1).samples, 40)
    one_and_a_bit = prbs(1.0, DT, order=18, seed=2).samples
    partial = np.concatenate([one_and_a_bit, one_and_a_bit[:100_000]])  # repeat at lag > n/2
    noise = rng.normal(size=300_000)
    for x in (long_period, short_period, partial, noise):
        assert x.size > 4 * LINE_SPECTRUM_WINDOW
    assert _line_spectrum(long_period) and _line_spectrum(short_period)
    assert not _line_spectrum(partial) and not _line_spectrum(noise)
    # The same answers as the whole autocorrelation.
    for x in (long_period, short_period, partial, noise):
        assert _line_spectrum(x) == _repeats_exact(x)
