"""The biquad stages as the drive's parameters: the values, the bus order, read back."""

from __future__ import annotations

import pytest

from tuner.commissioning.apply import biquad_names, biquad_ordered_writes
from tuner.design.compensators import (
    OFF_STAGE,
    BiquadCompensator,
    BiquadFilterSpec,
    BiquadStage,
)
from tuner.errors import DesignError

SPEC = BiquadFilterSpec(rate_hz=20000.0, n_stages=2)
PEAK = BiquadStage("peak", 41.0, 5.01, -28.0)


def test_stages_become_parameters_and_back() -> None:
    comp = BiquadCompensator(stages=(PEAK, OFF_STAGE), rate_hz=SPEC.rate_hz)
    values = comp.parameter_values()
    assert values == {
        "filter1_type": 4.0,  # peak in the drive's enum
        "filter1_frequency_hz": 41.0,
        "filter1_q": 5.01,
        "filter1_gain_db": -28.0,
        "filter2_type": 0.0,
    }
    assert set(values) <= set(biquad_names(SPEC))
    assert BiquadCompensator.from_parameter_values(values, SPEC) == comp
    with pytest.raises(DesignError, match="frequency_hz is unknown"):
        BiquadCompensator.from_parameter_values({"filter1_type": 5.0}, SPEC)
    with pytest.raises(DesignError, match="type code 9"):
        BiquadCompensator.from_parameter_values({"filter2_type": 9.0}, SPEC)


def test_a_stage_is_off_while_its_fields_change() -> None:
    comp = BiquadCompensator(stages=(PEAK, OFF_STAGE), rate_hz=SPEC.rate_hz)
    present = {"filter1_type": 5.0, "filter2_type": 0.0}
    order = biquad_ordered_writes(comp.parameter_values(), present)
    assert order == [
        ("filter1_type", 0.0),
        ("filter1_frequency_hz", 41.0),
        ("filter1_q", 5.01),
        ("filter1_gain_db", -28.0),
        ("filter1_type", 4.0),
    ]  # stage 2 is off and stays off: not written
    # A stage switched off is one write; from off, no "off" write first.
    assert biquad_ordered_writes({"filter2_type": 0.0}, {"filter2_type": 4.0}) == [
        ("filter2_type", 0.0)
    ]
    assert biquad_ordered_writes(comp.parameter_values(), {"filter1_type": 0.0})[0] == (
        "filter1_frequency_hz",
        41.0,
    )
