"""Capture round trips and the bus opening errors a user sees."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.bus import open_bus
from drivers.capture import Capture
from drivers.errors import BusError, ExperimentError


def _capture(n: int = 5, **overrides: object) -> Capture:
    rng = np.random.default_rng(0)
    values: dict[str, object] = {
        "sample_period_s": 1e-3,
        "mode": "velocity",
        "t_s": np.arange(n) * 1e-3,
        "torque_offset_nm": rng.normal(size=n),
        "target_velocity_rad_s": np.full(n, 2.0),
        "target_torque_nm": np.zeros(n),
        "torque_demand_nm": rng.normal(size=n),
        "speed_rad_s": rng.normal(size=n),
        "statusword": np.full(n, 0x1237, dtype=np.uint16),
        "lost": np.array([False, True, False, False, True][:n]),
        "load_speed_rad_s": rng.normal(size=n),
    }
    values.update(overrides)
    return Capture(**values)  # type: ignore[arg-type]


def test_capture_round_trips_through_a_dict() -> None:
    cap = _capture()
    data = cap.to_dict()
    assert "position_rad" not in data  # not mapped: left out
    back = Capture.from_dict(
        {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in data.items()}
    )
    assert back.lost_count == 2 and back.lost_fraction == pytest.approx(0.4)
    np.testing.assert_array_equal(back.speed_rad_s, cap.speed_rad_s)
    assert back.load_speed_rad_s is not None and back.position_rad is None
    assert back.statusword.dtype == np.uint16


def test_capture_refuses_mismatched_arrays() -> None:
    with pytest.raises(ExperimentError, match=r"speed_rad_s has shape \(4,\), not \(5,\)"):
        _capture(speed_rad_s=np.zeros(4))
    with pytest.raises(ExperimentError, match="lacks speed_rad_s"):
        Capture.from_dict({k: v for k, v in _capture().to_dict().items() if k != "speed_rad_s"})


def test_no_bus_configured_names_both_ways(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc
    monkeypatch.chdir(tmp_path)  # no ./can.ini
    with pytest.raises(BusError, match=r"pass --interface and --channel .* or use --sim"):
        open_bus(None, None, None)


def test_config_fills_what_is_not_given(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    bus = open_bus(None, None, None)
    try:
        assert "from-env" in bus.channel_info
    finally:
        bus.shutdown()


def test_bad_interface_and_dead_bus_are_one_line_errors() -> None:
    with pytest.raises(BusError, match="cannot use CAN interface 'nosuchcan'"):
        open_bus("nosuchcan", "x", None)
    with pytest.raises(BusError) as info:
        open_bus("remote", "ws://127.0.0.1:9/", None)
    assert "interface=remote channel=ws://127.0.0.1:9/" in str(info.value)
    assert "\n" not in str(info.value)
    with pytest.raises(BusError, match="no CAN channel for interface 'socketcan'"):
        open_bus("socketcan", None, None)
