"""The record fit on merged bins against the same fit on every bin (issue 14).

Long records are fitted on merged DFT bins (single bins at the mode, wider groups
away from it). Here both fits run on the same simulated closed-loop records of a
few random plants. The merged fit must find the resonance and the damping the
full-resolution fit finds, within the full fit's 95 % intervals, with intervals of
about the same width. Where the two differ by more, the cost on every bin decides:
this test computes it itself (DFT per block, model, transient solved per block by
least squares), and the merged fit's answer must be at least as good there.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from identification._models import lifted_response, plant_tf
from identification.excitation import prbs
from identification.twomass import (
    ModalGuess,
    SpeedLoop,
    TwoMassFit,
    TwoMassParams,
    fit_two_mass_records,
)
from tests.identification.plant_sim import plant, simulate, speed_loop_gains

DT = 1e-3
BLOCK_SAMPLES = 4096


@dataclass(frozen=True)
class _Case:
    full: TwoMassFit
    reduced: TwoMassFit
    truth_hz: float
    injected_nm: np.ndarray
    speed_rad_s: np.ndarray
    loop: SpeedLoop


def _full_resolution_cost(case: _Case, fit: TwoMassFit) -> float:
    """Sum over every bin of every block of |Y - T X - transient|^2, by brute force."""
    blocks = case.injected_nm.size // BLOCK_SAMPLES
    shape = (blocks, BLOCK_SAMPLES)
    x = case.injected_nm[: blocks * BLOCK_SAMPLES] - case.injected_nm.mean()
    y = case.speed_rad_s[: blocks * BLOCK_SAMPLES] - case.speed_rad_s.mean()
    freq = np.fft.rfftfreq(BLOCK_SAMPLES, DT)
    keep = (freq > 0.0) & (freq <= 0.45 / DT)
    xf = np.fft.rfft(x.reshape(shape), axis=1)[:, keep]
    yf = np.fft.rfft(y.reshape(shape), axis=1)[:, keep]
    p = fit.params
    num, den = plant_tf(p.jm, p.jl, p.ks, p.kv, "motor", 2000.0, abs(fit.delay_s))
    t_dy, den_cl = lifted_response(num, den, case.loop, freq[keep], DT)
    z_inv = np.exp(-2j * np.pi * freq[keep] * DT)
    basis = z_inv[:, None] ** np.arange(den_cl.size) / np.polyval(den_cl[::-1], z_inv)[:, None]
    real_basis = np.concatenate([basis.real, basis.imag])
    total = 0.0
    for b in range(blocks):
        err = yf[b] - t_dy * xf[b]
        e = np.concatenate([err.real, err.imag])
        coef = np.linalg.lstsq(real_basis, e, rcond=None)[0]
        total += float(np.sum((e - real_basis @ coef) ** 2))
    return total


@functools.cache
def _both_fits(seed: int) -> _Case:
    rng = np.random.default_rng(seed)
    resonance_hz = float(rng.uniform(60.0, 300.0))
    zeta = float(np.exp(rng.uniform(math.log(0.003), math.log(0.03))))
    truth = plant(resonance_hz, zeta, float(rng.uniform(1.2, 2.2)))
    kp, ki, _ = speed_loop_gains(truth)
    # Six blocks: the long-record path (start searched on four of them).
    excitation = prbs(1.0, DT, 6 * BLOCK_SAMPLES * DT, seed=seed)
    cap = simulate(truth, excitation.samples, gains=(kp, ki), seed=seed)
    # The start identify would give: a search range around a loop-shifted peak.
    peak_hz = resonance_hz * float(rng.uniform(0.9, 1.1))
    guess = ModalGuess(
        j_total=truth.j_total * float(rng.uniform(0.8, 1.25)),
        resonance_hz=peak_hz,
        zeta_p=0.01,
        search_hz=(0.7 * peak_hz, 1.3 * peak_hz),
    )
    common = {
        "initial": guess,
        "injected_nm": cap.injected_nm[:, 0],
        "speed_loop": SpeedLoop(kp, ki),
        "lag_pole_rad_s": 2000.0,
        "band_hz": (0.0, 0.45 / DT),
        "block_samples": BLOCK_SAMPLES,
    }
    u, y = cap.torque_nm[:, 0], cap.speed_rad_s[:, 0]
    full = fit_two_mass_records(u, y, DT, reduce=False, **common)  # type: ignore[arg-type]
    reduced = fit_two_mass_records(u, y, DT, reduce=True, **common)  # type: ignore[arg-type]
    return _Case(full, reduced, resonance_hz, cap.injected_nm[:, 0], y, SpeedLoop(kp, ki))


@pytest.mark.parametrize("seed", [11, 14, 15, 17])
def test_merged_bins_find_what_every_bin_finds(seed: int) -> None:
    case = _both_fits(seed)
    full, reduced = case.full, case.reduced
    assert full.resonance_hz == pytest.approx(case.truth_hz, rel=0.01)  # a sane reference
    lo, hi = full.resonance_ci_hz
    z_lo, z_hi = full.zeta_p_ci
    inside = lo <= reduced.resonance_hz <= hi and z_lo <= reduced.zeta_p <= z_hi
    if not inside:
        # The cost is rippled at this level: then the merged fit must have found an
        # optimum of the full-resolution cost at least as deep, not far away.
        assert abs(reduced.resonance_hz - full.resonance_hz) <= hi - lo
        assert _full_resolution_cost(case, reduced) <= _full_resolution_cost(case, full)
    for a, b in (
        (full.resonance_ci_hz, reduced.resonance_ci_hz),
        (full.zeta_p_ci, reduced.zeta_p_ci),
    ):
        assert 0.67 <= (b[1] - b[0]) / (a[1] - a[0]) <= 1.5
    assert reduced.j_total == pytest.approx(full.j_total, rel=0.01)
    assert reduced.resonance_ratio == pytest.approx(full.resonance_ratio, rel=0.01)


def test_the_brute_force_cost_tells_a_good_fit_from_a_detuned_one() -> None:
    # The arbiter above must be able to fail: a model 1 % off the resonance costs more.
    case = _both_fits(11)
    p = case.full.params
    detuned = TwoMassParams.from_modal(
        p.j_total, 1.01 * p.resonance_hz, p.resonance_ratio, p.zeta_p
    )
    worse = replace(case.full, params=detuned)
    assert _full_resolution_cost(case, worse) > 1.5 * _full_resolution_cost(case, case.full)


def test_the_start_search_scores_a_grid_in_one_batch_as_one_by_one() -> None:
    # The start search ranks hundreds of grid points with the batched costs: they must be
    # the costs of the residual itself (to rounding), and a point the model cannot take
    # (here an inertia ratio that is not a number) must score inf, not break the batch.
    from identification import twomass as tm

    truth = plant(150.0, 0.01, 1.5)
    kp, ki, _ = speed_loop_gains(truth)
    loop = SpeedLoop(kp, ki)
    cap = simulate(truth, prbs(0.5, DT, 4.0).samples, gains=(kp, ki), seed=2)
    x, y = cap.injected_nm[:, 0], cap.speed_rad_s[:, 0]
    model = tm._Model("motor", DT, 2000.0, math.sqrt(2.0), loop)
    freq = np.fft.rfftfreq(x.size, DT)
    keep = (freq > 2.0) & (freq <= 0.45 / DT)
    xf = np.fft.rfft(x - x.mean())[keep][:, None]
    yf = np.fft.rfft(y - y.mean())[keep][:, None]
    guess = ModalGuess(0.0015, 140.0, 0.01, 1.4, search_hz=(100.0, 200.0))
    scan = tm._scan_residual(model, guess, freq[keep], xf, yf, DT)
    assert isinstance(scan, tm._Grouped)
    thetas = [
        model.start(ModalGuess(0.0015, f, zeta, ratio), 0.0)
        for f in np.linspace(100.0, 200.0, 40)
        for zeta in (0.004, 0.05)
        for ratio in (1.15, 2.5)
    ]
    thetas.append(np.array([math.log(0.0015), math.log(150.0), math.nan, math.log(0.01), 0.0]))
    batched = scan.costs(thetas)
    single = np.array([tm._cost(scan, theta) for theta in thetas])
    assert single[-1] == math.inf and batched[-1] == math.inf
    np.testing.assert_allclose(batched[:-1], single[:-1], rtol=1e-8)
    assert np.argmin(batched) == np.argmin(single)
