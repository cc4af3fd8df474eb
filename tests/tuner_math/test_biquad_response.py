"""The drive's parametric biquads against scipy's own filter designs and freqz.

RBJ cookbook coefficients (:func:`rbj_biquad`) are checked against designs scipy
derives its own way (Butterworth, iirnotch, iirpeak) and against the cookbook's
defining properties (peak and shelf gains); the compensator's response and its
state space (the one the closed-loop poles come from) against freqz of the same
coefficients, and the current-loop-rate filter against a time-domain run.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from tuner.design.compensators import (
    BIQUAD_TYPES,
    OFF_STAGE,
    BiquadCompensator,
    BiquadFilterSpec,
    BiquadStage,
    check_runnable,
    rbj_biquad,
)
from tuner.errors import DesignError

RATE_HZ = 8000.0
F = np.logspace(0.0, math.log10(0.499 * RATE_HZ), 400)


def _freqz(b: tuple[float, ...], a: tuple[float, ...], rate_hz: float) -> np.ndarray:
    return scipy.signal.freqz(b, a, worN=F, fs=rate_hz)[1]


def _response_of_state_space(comp: BiquadCompensator, period_s: float) -> np.ndarray:
    A, B, C, D = comp.state_space(period_s)
    z = np.exp(2j * np.pi * F * period_s)
    return (
        np.array([(C @ np.linalg.solve(zi * np.eye(A.shape[0]) - A, B))[0, 0] for zi in z])
        + D[0, 0]
    )


@pytest.mark.parametrize("kind", ["low_pass", "high_pass"])
def test_butterworth_q_gives_scipys_bilinear_butterworth(kind: str) -> None:
    # Q = 1/sqrt(2) and the pre-warped bilinear map: scipy's butter exactly.
    b, a = rbj_biquad(kind, 300.0, 1.0 / math.sqrt(2.0), 0.0, RATE_HZ)
    bs, as_ = scipy.signal.butter(2, 300.0, btype=kind.split("_")[0], fs=RATE_HZ)
    np.testing.assert_allclose(b, bs, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(a, as_, rtol=1e-10, atol=1e-14)


def _iir_q(f0_hz: float, q: float, rate_hz: float) -> float:
    # iirnotch/iirpeak put tan(w0 / (2 Q')) where the cookbook has sin(w0) / (2 Q).
    w0 = 2.0 * math.pi * f0_hz / rate_hz
    return w0 / (2.0 * math.atan(math.sin(w0) / (2.0 * q)))


@pytest.mark.parametrize(("f0_hz", "q"), [(40.0, 0.7), (157.0, 3.0), (1500.0, 1.2)])
def test_notch_is_scipys_iirnotch(f0_hz: float, q: float) -> None:
    b, a = rbj_biquad("notch", f0_hz, q, 0.0, RATE_HZ)
    bs, as_ = scipy.signal.iirnotch(f0_hz, _iir_q(f0_hz, q, RATE_HZ), fs=RATE_HZ)
    np.testing.assert_allclose(_freqz(b, a, RATE_HZ), _freqz(bs, as_, RATE_HZ), atol=1e-12)
    # With the same Q the two bandwidth conventions differ only by sin(w0) vs tan:
    # at a low frequency the responses are all but equal.
    bl, al = scipy.signal.iirnotch(f0_hz, q, fs=RATE_HZ)
    tol = 0.01 if f0_hz < 200 else 0.2
    assert np.max(np.abs(_freqz(b, a, RATE_HZ) - _freqz(bl, al, RATE_HZ))) < tol


def test_band_pass_is_scipys_iirpeak() -> None:
    b, a = rbj_biquad("band_pass", 400.0, 2.0, 0.0, RATE_HZ)
    bs, as_ = scipy.signal.iirpeak(400.0, _iir_q(400.0, 2.0, RATE_HZ), fs=RATE_HZ)
    np.testing.assert_allclose(_freqz(b, a, RATE_HZ), _freqz(bs, as_, RATE_HZ), atol=1e-12)


@pytest.mark.parametrize("gain_db", [-30.0, -6.0, 9.0])
def test_peak_and_shelf_gains_are_the_written_gain(gain_db: float) -> None:
    b, a = rbj_biquad("peak", 600.0, 2.0, gain_db, RATE_HZ)
    h = scipy.signal.freqz(b, a, worN=[0.0, 600.0, 0.5 * RATE_HZ], fs=RATE_HZ)[1]
    assert 20.0 * np.log10(np.abs(h)) == pytest.approx([0.0, gain_db, 0.0], abs=1e-9)
    b, a = rbj_biquad("low_shelf", 200.0, 0.707, gain_db, RATE_HZ)
    h = scipy.signal.freqz(b, a, worN=[0.0, 0.5 * RATE_HZ], fs=RATE_HZ)[1]
    assert 20.0 * np.log10(np.abs(h)) == pytest.approx([gain_db, 0.0], abs=1e-9)
    b, a = rbj_biquad("high_shelf", 200.0, 0.707, gain_db, RATE_HZ)
    h = scipy.signal.freqz(b, a, worN=[0.0, 0.5 * RATE_HZ], fs=RATE_HZ)[1]
    assert 20.0 * np.log10(np.abs(h)) == pytest.approx([0.0, gain_db], abs=1e-9)


def test_every_type_is_stable_for_any_positive_q() -> None:
    rng = np.random.default_rng(3)
    for kind in BIQUAD_TYPES[1:]:
        for _ in range(20):
            f0 = float(rng.uniform(5.0, 3900.0))
            q = float(rng.uniform(0.05, 30.0))
            _, a = rbj_biquad(kind, f0, q, float(rng.uniform(-40.0, 20.0)), RATE_HZ)
            assert np.max(np.abs(np.roots(a))) < 1.0, (kind, f0, q)


def test_bad_parameters_are_refused_in_one_line() -> None:
    for args in (("peak", 4000.0, 1.0), ("peak", 40.0, 0.0), ("wobble", 40.0, 1.0)):
        with pytest.raises(DesignError) as err:
            rbj_biquad(args[0], args[1], args[2], 0.0, RATE_HZ)
        assert "\n" not in str(err.value)


def two_stages(rate_hz: float) -> BiquadCompensator:
    return BiquadCompensator(
        stages=(BiquadStage("peak", 40.0, 5.0, -28.0), BiquadStage("low_pass", 900.0, 0.8)),
        rate_hz=rate_hz,
    )


def test_compensator_response_and_state_space_are_freqz_of_the_stages() -> None:
    comp = two_stages(RATE_HZ)
    expected = np.ones(F.shape, dtype=complex)
    for s in comp.stages:
        expected *= _freqz(
            *rbj_biquad(s.type_name, s.frequency_hz, s.q, s.gain_db, RATE_HZ), RATE_HZ
        )
    np.testing.assert_allclose(comp.frequency_response(F, 1.0 / RATE_HZ), expected, atol=1e-10)
    np.testing.assert_allclose(_response_of_state_space(comp, 1.0 / RATE_HZ), expected, atol=1e-9)
    # Off stages are pass-throughs.
    padded = BiquadCompensator(stages=(*comp.stages, OFF_STAGE), rate_hz=RATE_HZ)
    np.testing.assert_allclose(padded.filter_response(F), expected, atol=1e-10)


def test_filter_at_twice_the_speed_loop_rate_matches_a_time_domain_run() -> None:
    # The drive runs the filter at 16 kHz on a speed-loop output held for two steps;
    # the model: the two outputs averaged, at 8 kHz.
    comp = two_stages(2.0 * RATE_HZ)
    period = 1.0 / RATE_HZ
    rng = np.random.default_rng(7)
    u = rng.standard_normal(400)
    fast = np.repeat(u, 2)
    y = fast
    for b, a in comp.coefficients():
        y = scipy.signal.lfilter(b, a, y)
    averaged = y.reshape(-1, 2).mean(axis=1)
    A, B, C, D = comp.state_space(period)
    x = np.zeros((A.shape[0], 1))
    out = []
    for uk in u:
        out.append(float((C @ x)[0, 0] + D[0, 0] * uk))
        x = A @ x + B * uk
    np.testing.assert_allclose(out, averaged, atol=1e-10)
    # Its frequency response is that of the same state space.
    np.testing.assert_allclose(
        comp.frequency_response(F[F < 0.5 * RATE_HZ], period),
        _response_of_state_space(comp, period)[F < 0.5 * RATE_HZ],
        atol=1e-9,
    )
    # Both stages pass DC unchanged, and so does the lifted filter.
    assert abs(comp.frequency_response([0.0], period)[0] - 1.0) < 1e-12


def test_a_filter_rate_that_is_no_multiple_of_the_loop_rate_is_refused() -> None:
    with pytest.raises(DesignError, match="whole multiple"):
        two_stages(12000.0).state_space(1.0 / RATE_HZ)


def test_a_drive_runs_only_what_it_has() -> None:
    spec = BiquadFilterSpec(rate_hz=RATE_HZ)
    check_runnable("notch", spec)
    check_runnable("auto", spec)
    with pytest.raises(DesignError) as err:
        check_runnable("fir", spec)
    assert str(err.value) == (
        "--compensator fir: this drive has no FIR stage (it offers 2 parametric biquad "
        "filters at 8000 Hz); use --compensator auto, notch, none"
    )
