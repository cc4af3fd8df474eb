"""Two-mass model fits: on an FRF, on records (open and closed loop), and the shared type."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.excitation import multisine, prbs
from identification.frf import Frf
from identification.twomass import (
    ModalGuess,
    SpeedLoop,
    TwoMassParams,
    fit_two_mass,
    fit_two_mass_records,
)
from tests.identification.plant_sim import PAPER, plant, simulate, speed_loop_gains

DT = 1e-3


def test_the_shared_model_type_keeps_its_paper_figures() -> None:
    p = TwoMassParams(jm=0.00073, jl=0.00073, ks=350.0, kv=0.004)
    assert p.resonance_hz == pytest.approx(155.9, abs=0.1)
    assert p.resonance_ratio == pytest.approx(math.sqrt(2.0))
    again = TwoMassParams.from_modal(p.j_total, p.resonance_hz, p.resonance_ratio, p.zeta_p)
    assert again.ks == pytest.approx(p.ks) and again.kv == pytest.approx(p.kv)


def test_fit_on_an_exact_frf_recovers_the_plant_and_the_delay() -> None:
    truth = plant(120.0, 0.01, 1.8)
    from identification._models import direct_response, plant_tf

    freq = np.arange(0.5, 450.0, 0.5)
    num, den = plant_tf(truth.jm, truth.jl, truth.ks, truth.kv, "motor", 2000.0)
    h = direct_response(num, den, freq, DT, 0.4e-3)[0]
    rng = np.random.default_rng(0)
    noisy = h * (1.0 + 0.01 * (rng.standard_normal(h.size) + 1j * rng.standard_normal(h.size)))
    frf = Frf(freq, noisy, np.full(freq.size, 0.99), 20, np.full(freq.size, 0.01), DT)
    fit = fit_two_mass(frf, initial=ModalGuess(0.0013, 118.0, 0.02, 1.5), lag_pole_rad_s=2000.0)
    assert fit.resonance_hz == pytest.approx(120.0, rel=1e-3)
    assert fit.zeta_p == pytest.approx(0.01, rel=0.05)
    assert fit.resonance_ratio == pytest.approx(1.8, rel=0.01)
    assert fit.delay_s == pytest.approx(0.4e-3, abs=0.05e-3)
    assert fit.resonance_ci_hz[0] <= 120.0 <= fit.resonance_ci_hz[1]
    np.testing.assert_allclose(np.abs(fit.response(freq)), np.abs(h), rtol=0.05)


def test_record_fit_resolves_a_mode_that_outlasts_the_record() -> None:
    # zeta 0.003 at 30 Hz rings for 1.8 s: a 4 s window cannot resolve it; the transient
    # term in the fit can.
    truth = plant(30.0, 0.003, 1.5)
    excitation = multisine(0.5, DT, (2.0, 400.0), period_s=1.0, periods=4)
    cap = simulate(truth, excitation.samples, seeds=3, closed_loop=False, seed=4)
    for s in range(3):
        fit = fit_two_mass_records(
            cap.torque_nm[:, s],
            cap.speed_rad_s[:, s],
            DT,
            initial=ModalGuess(0.0015, 30.3, 0.01, 1.4),
            lag_pole_rad_s=2000.0,
        )
        assert fit.resonance_hz == pytest.approx(30.0, rel=0.003)
        assert fit.zeta_p == pytest.approx(0.003, rel=0.25)


def test_closed_loop_fit_through_the_injected_offset_beats_the_direct_one() -> None:
    kp, ki, _ = speed_loop_gains(PAPER)
    cap = simulate(PAPER, prbs(1.0, DT, 4.0).samples, gains=(kp, ki), seed=9)
    guess = ModalGuess(0.0015, 155.0, 0.01, 1.4)
    common = {"initial": guess, "injected_nm": cap.injected_nm[:, 0], "lag_pole_rad_s": 2000.0}
    lifted = fit_two_mass_records(
        cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT, speed_loop=SpeedLoop(kp, ki), **common
    )
    direct = fit_two_mass_records(cap.torque_nm[:, 0], cap.speed_rad_s[:, 0], DT, **common)
    z_err_lifted = abs(lifted.zeta_p / PAPER.zeta_p - 1.0)
    z_err_direct = abs(direct.zeta_p / PAPER.zeta_p - 1.0)
    assert z_err_lifted < 0.1
    assert z_err_direct > 2 * z_err_lifted
    assert any("speed-loop gains" in w for w in direct.warnings)
    assert lifted.speed_loop == SpeedLoop(kp, ki)


def test_speed_loop_rejects_nonsense_gains() -> None:
    with pytest.raises(ValueError, match="kp"):
        SpeedLoop(-1.0, 0.0)


@pytest.mark.parametrize(("resonance_hz", "zeta"), [(26.0, 0.22), (24.0, 0.28), (50.0, 0.15)])
def test_a_heavily_damped_load_side_mode_is_fitted_from_a_low_inertia_start(
    resonance_hz: float, zeta: float
) -> None:
    """Issue 10, bench plants 20, 113, 56 of seed 10: below such a mode the response is
    already lifted, so the rigid-body J the fit starts from is 15-25 % low, and the
    light-damping scan of the start shows no valley at the mode."""
    params = plant(resonance_hz, zeta, math.sqrt(1.5))
    kp, ki, _ = speed_loop_gains(params, feedback="load")
    injected = prbs(0.3, 1e-3, 4.0, seed=2).samples
    cap = simulate(
        params,
        injected,
        seed=4,
        feedback="load",
        gains=(kp, ki),
        quantum_rad_s=0.02,
        noise_rad_s=0.01,
    )
    guess = ModalGuess(
        j_total=0.8 * params.j_total,
        resonance_hz=resonance_hz,
        zeta_p=0.01,
        search_hz=(0.7 * resonance_hz, 1.3 * resonance_hz),
    )
    fit = fit_two_mass_records(
        cap.torque_nm[:, 0],
        cap.speed_rad_s[:, 0],
        1e-3,
        initial=guess,
        feedback="load",
        injected_nm=cap.injected_nm[:, 0],
        speed_loop=SpeedLoop(kp, ki),
        band_hz=(2.0, 450.0),
        lag_pole_rad_s=2000.0,
    )
    assert fit.resonance_hz == pytest.approx(resonance_hz, rel=0.003)
    lo, hi = fit.resonance_ci_hz
    assert lo <= resonance_hz <= hi
    assert fit.zeta_p == pytest.approx(zeta, rel=0.05)
    assert fit.j_total == pytest.approx(params.j_total, rel=0.03)
