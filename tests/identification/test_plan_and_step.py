"""The experiment plan (segments inside the travel window) and the step excitation."""

from __future__ import annotations

import numpy as np
import pytest

from identification.errors import ExcitationError
from identification.excitation import (
    MIN_SEGMENT_S,
    TRAVEL_MARGIN,
    doublet_train,
    plan_segments,
)


def travelled(plan_speeds: tuple[float, ...], segment_s: float, settle_s: float) -> float:
    """Largest distance from the start, integrating the speed profile sample by sample."""
    dt = 1e-3
    pos, worst, v = 0.0, 0.0, 0.0
    for target in plan_speeds:
        n_ramp = round(0.5 * settle_s / dt)
        ramp = np.linspace(v, target, n_ramp, endpoint=False)
        hold = np.full(round((0.5 * settle_s + segment_s) / dt), target)
        for speed in np.concatenate([ramp, hold]):
            pos += speed * dt
            worst = max(worst, abs(pos))
        v = target
    return worst


def test_a_run_that_fits_stays_one_segment() -> None:
    plan = plan_segments(5.0, 4.0, 0.3, 62.8)
    assert plan.speeds_rad_s == (5.0,)
    assert plan.segment_s == 4.0


def test_30_s_at_5_rad_s_is_split_into_alternating_segments_inside_the_window() -> None:
    plan = plan_segments(5.0, 30.0, 0.3, 62.8)
    assert plan.segments >= 3
    assert plan.segment_s * plan.segments == pytest.approx(30.0)
    # Alternating, never zero: each segment is held at +-5 rad/s.
    assert all(abs(v) == 5.0 for v in plan.speeds_rad_s)
    assert all(a == -b for a, b in zip(plan.speeds_rad_s, plan.speeds_rad_s[1:], strict=False))
    # The speed profile integrated independently stays inside the window, with margin.
    assert travelled(plan.speeds_rad_s, plan.segment_s, 0.3) <= TRAVEL_MARGIN * 62.8 + 0.1
    assert plan.excursion_rad == pytest.approx(
        travelled(plan.speeds_rad_s, plan.segment_s, 0.3), rel=0.02
    )


def test_no_travel_window_means_one_segment() -> None:
    assert plan_segments(50.0, 600.0, 0.3, None).segments == 1


def test_what_cannot_fit_is_refused_naming_a_speed_that_would() -> None:
    with pytest.raises(ExcitationError, match="travel window") as info:
        plan_segments(50.0, 30.0, 0.3, 20.0)
    assert "--speed" in str(info.value) and "--max-travel" in str(info.value)
    # The speed it names does fit.
    words = str(info.value).split("at most ")[1].split(" rad/s")[0]
    assert plan_segments(float(words), 30.0, 0.3, 20.0).segment_s >= MIN_SEGMENT_S


def test_a_doublet_train_gives_no_net_speed_and_rests_at_zero_torque() -> None:
    sig = doublet_train(1.0, 1e-3, 4.0, width_s=(0.002, 0.02), rest_s=(0.1, 0.3), seed=3)
    x = sig.samples
    assert x.size == 4000
    assert set(np.unique(x)) == {-1.0, 0.0, 1.0}
    # The torque integral (the speed it gives an inertia) returns to zero after each doublet.
    impulse = np.cumsum(x)
    assert np.max(np.abs(impulse)) <= 20  # at most one half-doublet, in samples
    assert impulse[-1] == pytest.approx(0.0)
    assert np.count_nonzero(x == 0.0) > 0.8 * x.size  # mostly rests: free ring-down
    assert np.count_nonzero(np.diff(x)) > 20
