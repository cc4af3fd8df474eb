"""SERVOTUNE_TIME_SCALE: the host's real-time slack, for emulated machines."""

from __future__ import annotations

import os
import subprocess

import pytest

from drivers.cia402.experiment import LATE_AFTER_MIN_S, _SyncSlots
from drivers.errors import LimitsError
from drivers.timing import time_scale

from .test_scripted_frames import scripted


def test_the_drive_is_told_to_watch_the_host_for_longer(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SERVOTUNE_TIME_SCALE", "4")
    with scripted() as (drive, fake):
        assert fake.written(0x1016, 1) == [(127 << 16) | 2000]  # 4 x 500 ms
        assert pytest.approx(4 * 0.3) == drive.node.sdo.RESPONSE_TIMEOUT


def test_a_late_tpdo_is_waited_for_scaled_times(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SERVOTUNE_TIME_SCALE", "3")
    slots = _SyncSlots(
        first_cob=0x181, period_s=0.001, by_sync=True, put=lambda _: None, send_next=lambda _: None
    )
    assert slots.late_s == pytest.approx(3 * LATE_AFTER_MIN_S)


@pytest.mark.parametrize("text", ["0.5", "fast", "nan", "11"])
def test_a_bad_factor_is_refused(monkeypatch: pytest.MonkeyPatch, text: str) -> None:
    monkeypatch.setenv("SERVOTUNE_TIME_SCALE", text)
    with pytest.raises(LimitsError, match="SERVOTUNE_TIME_SCALE must be a number from 1 to 10"):
        time_scale()


def test_the_cli_says_so_in_one_line(tmp_path: object) -> None:
    env = {"SERVOTUNE_TIME_SCALE": "slow", "SERVOTUNE_ARCHIVE": str(tmp_path)}
    proc = subprocess.run(
        ["servotune", "status", "--sim"],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: SERVOTUNE_TIME_SCALE must be a number from 1 to 10, got 'slow'"
    ]
