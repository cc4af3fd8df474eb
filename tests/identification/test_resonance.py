"""Peaks, antiresonances, damping by bandwidth, and ring-down fits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.errors import InsufficientDataError, NoResonanceError
from identification.frf import Frf
from identification.resonance import (
    cross_check,
    find_antiresonances,
    find_resonances,
    fit_ringdown,
    rigid_body_inertia,
)
from tests.identification.plant_sim import plant

DT = 1e-3


def exact_frf(response_fn, df: float = 0.05, coherence: np.ndarray | None = None) -> Frf:
    freq = np.arange(df, 450.0, df)
    h = response_fn(2j * np.pi * freq)
    g2 = np.ones(freq.size) if coherence is None else coherence
    return Frf(freq, h, g2, 10, np.full(freq.size, 0.01), DT)


def test_resonance_antiresonance_and_inertia_of_a_two_mass_frf() -> None:
    p = plant(120.0, 0.01, 1.8)
    frf = exact_frf(p.motor_speed_tf)
    assert rigid_body_inertia(frf) == pytest.approx(p.j_total, rel=0.05)
    mode = find_resonances(frf)[0]
    assert mode.frequency_hz == pytest.approx(p.resonance_hz, rel=1e-3)
    assert mode.damping_resolved
    assert mode.zeta == pytest.approx(p.zeta_p, rel=0.15)
    notch = find_antiresonances(frf)[0]
    assert notch.frequency_hz == pytest.approx(p.antiresonance_hz, rel=1e-3)
    assert notch.gain_db < 0 < mode.gain_db


def test_several_modes_are_ranked_dominant_first() -> None:
    big, small = plant(60.0, 0.005, 2.0), plant(250.0, 0.05, 1.2)

    def two_modes(s: np.ndarray) -> np.ndarray:
        # The second mode as a relative factor on the first.
        return big.motor_speed_tf(s) * small.motor_speed_tf(s) * small.j_total * s

    modes = find_resonances(exact_frf(two_modes))
    # (The broad second mode's peak sits on the first mode's slope: shifted a little.)
    assert modes[0].frequency_hz == pytest.approx(60.0, rel=1e-3)
    assert modes[1].frequency_hz == pytest.approx(250.0, rel=0.02)
    assert modes[0].prominence_db > modes[1].prominence_db


def test_incoherent_bins_cannot_make_a_peak() -> None:
    p = plant(120.0, 0.01, 1.8)
    frf = exact_frf(p.motor_speed_tf)
    coherence = np.where(np.abs(frf.freq_hz - 120.0) < 10.0, 0.2, 1.0)
    masked = Frf(frf.freq_hz, frf.response, coherence, 10, frf.relative_std, DT)
    with pytest.raises(NoResonanceError, match="no resonance between 1 and 200 Hz"):
        find_resonances(masked, band_hz=(1.0, 200.0))


def test_coarse_bins_flag_the_damping_as_unresolved() -> None:
    p = plant(30.0, 0.003, 1.5)  # half-power bandwidth 0.18 Hz
    mode = find_resonances(exact_frf(p.motor_speed_tf, df=1.0))[0]
    assert not mode.damping_resolved
    assert mode.frequency_hz == pytest.approx(30.0, rel=0.02)


def test_a_rigid_body_has_no_resonance() -> None:
    with pytest.raises(NoResonanceError, match="no resonance"):
        find_resonances(exact_frf(lambda s: 1.0 / (0.0015 * s)))


def ringing(f_hz: float, zeta: float, n: int, seed: int, quantum: float = 0.15) -> np.ndarray:
    t = np.arange(n) * DT
    wn = 2 * math.pi * f_hz
    wd = wn * math.sqrt(1 - zeta**2)
    rng = np.random.default_rng(seed)
    x = 5.0 * np.exp(-zeta * wn * t) * np.sin(wd * t + 0.3) + 2.0 + 1.5 * t
    x = x + 0.05 * rng.standard_normal(n)
    return np.round(x / quantum) * quantum


@pytest.mark.parametrize(("f_hz", "zeta"), [(30.0, 0.003), (156.0, 0.0056), (300.0, 0.05)])
def test_ringdown_recovers_frequency_and_damping_with_honest_intervals(
    f_hz: float, zeta: float
) -> None:
    results = [fit_ringdown(ringing(f_hz, zeta, 2000, seed), DT) for seed in range(5)]
    for r in results:
        assert r.frequency_hz == pytest.approx(f_hz, rel=0.003)
        assert r.zeta == pytest.approx(zeta, rel=0.25)
        assert r.t_osc_s == pytest.approx(1.0 / f_hz, rel=0.003)
    covered = sum(r.zeta_ci[0] <= zeta <= r.zeta_ci[1] for r in results)
    assert covered >= 4


def test_ringdown_refuses_too_few_periods() -> None:
    with pytest.raises(InsufficientDataError, match="periods"):
        fit_ringdown(ringing(30.0, 0.01, 80, 0), DT)


def test_cross_check_flags_disjoint_intervals_only() -> None:
    r = fit_ringdown(ringing(156.0, 0.0056, 2000, 1), DT)
    assert cross_check(156.0, (155.9, 156.1), 0.0056, (0.005, 0.0062), r) == []
    notes = cross_check(150.0, (149.9, 150.1), 0.02, (0.018, 0.022), r)
    assert len(notes) == 2 and "resonance disagrees" in notes[0]


#: The speed of a ring-down after a torque pulse, in quanta of 0.05475 rad/s above 10
#: (1 kHz): a 215 Hz mode with damping ratio 0.19 (random plant #36 of the benchmark,
#: seed 10) is damped out within a period, so only the quantiser's flicker remains.
FLAT_RINGDOWN_QUANTA = (
    "032334334333333333443333333334333333344334433333243344343334333333343333343343333333"
    "343443333334333333334333333333333334333323333333333333233333343443433334433333333333"
    "344344333333334333333333333433333434343333333333343333333333333333434333333333343333"
    "333334333334343343333434433333333334344343343433433333333343333433334334333333333433"
    "334333333434333333333333433233333334232334333333343334333333333333343333333334333333"
    "33343343333343333333333334333333343333344333333333333333333333333333433343334333"
)


def test_a_ringdown_that_shows_no_oscillation_is_refused_not_overflowed() -> None:
    # The fit's frequency was free: its log-normal interval overflowed math.exp
    # ("math range error" reached the user). Nothing was seen: NoResonanceError.
    speed = 0.05475 * (10.0 + np.array([int(c) for c in FLAT_RINGDOWN_QUANTA], dtype=float))
    assert speed.size == 500
    with pytest.raises(NoResonanceError, match="undetermined"):
        fit_ringdown(speed, 0.001, band_hz=(150.0, 280.0))
