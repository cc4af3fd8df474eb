"""The signals an identification analyses, from a capture's columns (``identify --from-run``)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.capture import Capture
from tuner.commissioning import analysis
from tuner.commissioning.identify import _centred


def _capture(n: int, seed: int, speed_offset: float, mode: str = "velocity") -> Capture:
    rng = np.random.default_rng(seed)
    speed = speed_offset + rng.normal(size=n)
    torque = 0.3 + rng.normal(size=n)
    offset = rng.normal(size=n)
    target = rng.normal(size=n)
    for a in (speed, torque, offset, target):
        a[rng.integers(0, n, 5)] = np.nan  # lost cycles
    speed[0] = np.nan  # a segment that starts with a lost cycle
    return Capture(
        sample_period_s=1e-3,
        mode=mode,
        t_s=np.arange(n) * 1e-3,
        torque_offset_nm=offset,
        target_velocity_rad_s=np.full(n, speed_offset),
        target_torque_nm=target,
        torque_demand_nm=torque,
        speed_rad_s=speed,
        statusword=np.zeros(n, dtype=np.uint16),
        lost=np.zeros(n, dtype=bool),
    )


@pytest.mark.parametrize("mode", ["velocity", "torque"])
def test_the_columns_of_a_segmented_capture_give_the_signals_of_its_segments(mode: str) -> None:
    # Two segments held at opposite speeds, as a long identification runs them.
    lengths, skip = [700, 900], 40
    parts = [_capture(lengths[0], 1, 5.0, mode), _capture(lengths[1], 2, -5.0, mode)]
    # The live path: each segment centred, then joined.
    live = analysis._records([_centred(c, skip) for c in parts], skip)
    joined = {k: np.concatenate([getattr(c, k) for c in parts]) for k in analysis.IDENTIFY_COLUMNS}
    got = analysis.record_signals(joined, mode, 1e-3, skip=skip, segments=lengths, centred=True)
    assert got.sample_period_s == 1e-3
    for name in ("injected_nm", "torque_nm", "speed_rad_s"):
        want = getattr(live, name)
        np.testing.assert_allclose(getattr(got, name), want, rtol=0, atol=1e-12, err_msg=name)
        assert np.isfinite(getattr(got, name)).all()
    assert got.speed_rad_s.size == sum(lengths) - 2 * skip
    # The joins are no jumps of twice the speed: each segment's mean is gone.
    first = got.speed_rad_s[: lengths[0] - skip]
    assert abs(float(np.mean(first))) < 0.1
    # Uncentred, the speed keeps its offsets.
    plain = analysis.record_signals(joined, mode, 1e-3, skip=skip, segments=lengths)
    assert float(np.mean(plain.speed_rad_s[: lengths[0] - skip])) == pytest.approx(5.0, abs=0.2)


@pytest.mark.parametrize("skip", [0, 40])
def test_in_place_the_columns_become_the_signals(skip: int) -> None:
    lengths = [700, 900]
    parts = [_capture(lengths[0], 4, 3.0), _capture(lengths[1], 5, -3.0)]

    def joined() -> dict[str, np.ndarray]:
        return {
            k: np.concatenate([getattr(c, k) for c in parts]) for k in analysis.IDENTIFY_COLUMNS
        }

    want = analysis.record_signals(
        joined(), "velocity", 1e-3, skip=skip, segments=lengths, centred=True
    )
    columns = joined()
    got = analysis.record_signals(
        columns, "velocity", 1e-3, skip=skip, segments=lengths, centred=True, in_place=True
    )
    for name, column in (("torque_nm", "torque_demand_nm"), ("speed_rad_s", "speed_rad_s")):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        assert np.shares_memory(getattr(got, name), columns[column])  # no second copy
    np.testing.assert_array_equal(got.injected_nm, want.injected_nm)
    # Columns of another dtype are not overwritten: the signals are new arrays.
    as_float32 = {k: v.astype(np.float32) for k, v in joined().items()}
    other = analysis.record_signals(as_float32, "velocity", 1e-3, skip=skip, in_place=True)
    assert not np.shares_memory(other.speed_rad_s, as_float32["speed_rad_s"])


def test_segment_lengths_that_do_not_add_up_are_one_record() -> None:
    cap = _capture(500, 3, 1.0)
    columns = cap.to_dict()
    whole = analysis.record_signals(columns, "velocity", 1e-3, skip=10, segments=[100, 100])
    assert whole.speed_rad_s.size == 490
