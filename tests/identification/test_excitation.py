"""Excitation signals: levels, periods, bands, crest factors and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from identification.errors import ExcitationError
from identification.excitation import MAX_SAMPLES, log_chirp, multisine, prbs, pulse, step

DT = 1e-3


def band_power_fraction(freq: np.ndarray, amp: np.ndarray, low: float, high: float) -> float:
    power = amp**2
    inside = (freq >= low) & (freq <= high)
    return float(power[inside].sum() / power.sum())


def test_prbs_is_a_repeating_two_level_maximum_length_sequence() -> None:
    e = prbs(0.5, DT, order=7, duration_s=0.381)
    assert set(np.unique(e.samples)) == {-0.5, 0.5}
    assert e.period_samples == 127
    np.testing.assert_array_equal(e.samples[:127], e.samples[127:254])
    # A maximum-length sequence has one more +1 than -1 per period.
    assert np.sum(e.samples[:127] > 0) == 64
    assert e.crest_factor == pytest.approx(1.0)


def test_prbs_spectrum_is_flat_up_to_the_clock_and_the_divider_narrows_it() -> None:
    plain = prbs(1.0, DT, order=10)
    freq, amp = plain.spectrum()
    low_band = amp[(freq > 5) & (freq < 100)]
    assert low_band.std() / low_band.mean() < 0.6
    divided = prbs(1.0, DT, order=10, clock_divider=4)
    assert divided.band_hz[1] == pytest.approx(0.443 / (4 * DT))
    freq_d, amp_d = divided.spectrum()
    assert band_power_fraction(freq_d, amp_d, 0, 250) > 0.9
    assert band_power_fraction(freq, amp, 0, 250) < 0.6


def test_prbs_seeds_differ_and_duration_picks_an_order_that_covers_it() -> None:
    a, b = prbs(1.0, DT, 4.0, seed=1), prbs(1.0, DT, 4.0, seed=5)
    assert a.samples.size == 4000 and a.period_samples is not None
    assert a.period_samples >= 4000
    assert not np.array_equal(a.samples, b.samples)


def test_multisine_excites_exactly_the_lines_of_its_band_with_low_crest() -> None:
    e = multisine(2.0, DT, (10.0, 200.0), period_s=0.5, periods=3)
    assert e.samples.size == 1500
    assert np.max(np.abs(e.samples)) == pytest.approx(2.0)
    np.testing.assert_allclose(e.samples[:500], e.samples[500:1000])
    freq, amp = e.spectrum()
    excited = freq[amp > 1e-6 * amp.max()]
    assert excited.min() == pytest.approx(10.0) and excited.max() == pytest.approx(200.0)
    assert np.allclose(np.diff(excited), 2.0)
    # Schroeder phases: far below the sqrt(2 * lines) of aligned cosines.
    assert e.crest_factor < 2.2


def test_log_chirp_puts_its_energy_in_the_swept_band() -> None:
    e = log_chirp(1.0, DT, 4.0, 10.0, 300.0)
    freq, amp = e.spectrum()
    assert band_power_fraction(freq, amp, 8.0, 320.0) > 0.95
    assert e.crest_factor == pytest.approx(np.sqrt(2.0), rel=0.01)
    assert e.band_hz == (10.0, 300.0)


def test_step_and_pulse_have_the_asked_shape() -> None:
    s = step(3.0, DT, 1.0, delay_s=0.1)
    assert np.all(s.samples[:100] == 0.0) and np.all(s.samples[100:] == 3.0)
    p = pulse(2.0, DT, 1.0, 0.005, delay_s=0.2)
    assert np.flatnonzero(p.samples).tolist() == list(range(200, 205))
    assert p.band_hz[1] == pytest.approx(200.0)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: multisine(1.0, DT, (10.0, 600.0)), "Nyquist"),
        (lambda: log_chirp(1.0, DT, 4.0, 10.0, 500.0), "Nyquist"),
        (lambda: prbs(1.0, DT, duration_s=(MAX_SAMPLES + 1) * DT), "limit"),
        (lambda: multisine(1.0, DT, (10.0, 100.0), period_s=10.0, periods=2000), "limit"),
        (lambda: prbs(0.0, DT, 1.0), "amplitude"),
        (lambda: prbs(1.0, DT), "duration"),
        (lambda: multisine(1.0, DT, (10.2, 10.8), period_s=1.0), "no line"),
        (lambda: pulse(1.0, DT, 1.0, 0.0), "width"),
        (lambda: log_chirp(1.0, DT, 1.0, 0.1, 100.0), "1/duration"),
    ],
)
def test_impossible_requests_raise_excitation_errors(make, message: str) -> None:
    with pytest.raises(ExcitationError, match=message):
        make()
