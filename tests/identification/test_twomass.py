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
