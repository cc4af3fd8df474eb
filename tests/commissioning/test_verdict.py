"""The verdict of verify: it passes only on numbers it has, and says why it fails."""

from __future__ import annotations

import math

import pytest

from tuner.commissioning.options import VerifyOptions
from tuner.commissioning.results import Margins as Measured
from tuner.commissioning.verify import drift_text, verdict
from tuner.design.margins import DriftRange, Margins

GOOD_MODEL = Margins(
    gain_margin_db=11.0,
    gm_freq_hz=600.0,
    phase_margin_deg=50.0,
    pm_freq_hz=70.0,
    phase_crossings=(),
    gain_crossings=(),
    closed_loop_stable=True,
)
GOOD_MEASURED = Measured(
    gain_margin_db=11.2, gain_margin_hz=600.0, phase_margin_deg=51.0, phase_margin_hz=70.0
)
WIDE = DriftRange(
    stable=(-0.08, 0.3), margins=(-0.06, 0.13), min_gm_db=8.0, min_pm_deg=45.0, limit=0.3
)


def judge(
    model: Margins = GOOD_MODEL,
    measured: Measured = GOOD_MEASURED,
    drift: DriftRange = WIDE,
    **opts: object,
) -> tuple[list[str], list[str], list[str]]:
    checks, reasons, notes = verdict(model, measured, drift, True, 0.003, VerifyOptions(**opts))  # type: ignore[arg-type]
    return checks.failed, reasons, notes


def test_a_loop_with_every_number_in_range_passes() -> None:
    assert judge() == ([], [], [])


@pytest.mark.parametrize("missing", [math.nan, math.inf])
def test_a_margin_that_was_not_measured_fails_unless_model_only(missing: float) -> None:
    measured = Measured(
        gain_margin_db=11.2,
        gain_margin_hz=600.0,
        phase_margin_deg=missing,
        phase_margin_hz=math.nan,
    )
    failed, reasons, notes = judge(measured=measured)
    assert failed == ["phase_margin"]
    assert reasons == [
        "phase margin not measured (the open loop shows no crossing with enough coherence); "
        "--model-only accepts the model's 50.0 deg"
    ]
    failed, reasons, notes = judge(measured=measured, model_only=True)
    assert failed == [] and reasons == []
    assert notes and "rests on the model alone (--model-only)" in notes[0]


def test_model_only_does_not_excuse_a_measured_margin_below_the_limit() -> None:
    low = Measured(
        gain_margin_db=6.0, gain_margin_hz=600.0, phase_margin_deg=51.0, phase_margin_hz=70.0
    )
    failed, reasons, _ = judge(measured=low, model_only=True)
    assert failed == ["gain_margin"]
    assert reasons == ["gain margin: measured 6.0 dB < 8 dB"]


def test_an_unstable_model_fails_and_reports_no_positive_margin() -> None:
    unstable = Margins(
        gain_margin_db=-2.4,
        gm_freq_hz=math.nan,
        phase_margin_deg=math.nan,
        pm_freq_hz=math.nan,
        phase_crossings=(),
        gain_crossings=(),
        closed_loop_stable=False,
    )
    nan_drift = DriftRange(
        stable=(math.nan, math.nan),
        margins=(math.nan, math.nan),
        min_gm_db=8.0,
        min_pm_deg=45.0,
        limit=0.3,
    )
    failed, reasons, _ = judge(model=unstable, drift=nan_drift, model_only=True)
    assert failed == ["gain_margin", "phase_margin", "closed_loop_stable", "drift"]
    assert reasons[0].startswith(
        "the model's closed loop is unstable at the present gains (they must fall by 2.4 dB"
    )
    assert "the model does not describe it" in reasons[0]  # the axis ran, measured 11.2 dB
    assert "gain margin: model -2.4 dB < 8 dB" in reasons
    assert "phase margin: the model has none (closed loop unstable)" in reasons
    assert reasons[-1].startswith("margins hold only for resonance drift none")


def test_a_drift_range_narrower_than_min_drift_fails_with_the_range() -> None:
    narrow = DriftRange(
        stable=(-0.11, 0.3), margins=(-0.047, 0.3), min_gm_db=8.0, min_pm_deg=45.0, limit=0.3
    )
    failed, reasons, _ = judge(drift=narrow)
    assert failed == ["drift"]
    assert reasons == [
        "margins hold only for resonance drift -4.7 % .. +30.0 % (searched limit), "
        "narrower than --min-drift +-5 %"
    ]
    assert judge(drift=narrow, min_drift=0.04)[0] == []
    assert judge(drift=WIDE, min_drift=0.1)[0] == ["drift"]


def test_drift_text_reads_as_percentages() -> None:
    assert drift_text(WIDE) == "-6.0 % .. +13.0 %"
