"""``servotune status`` against the in-process virtual drive."""

from __future__ import annotations

import json

import pytest

from tuner.cli import run


def test_status_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["status", "--sim", "--node", "4"]) == 0
    out = capsys.readouterr().out
    assert "node               4 on the in-process virtual bus (profile virtual)" in out
    assert "SWITCH ON DISABLED" in out
    assert "speed_kp" in out and "fir_delay_s" in out
    assert "error code  none" in out


def test_status_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["status", "--sim", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["identity"]["device_type"] & 0xFFFF == 402
    assert status["cia402_state"] == "SWITCH ON DISABLED"
    assert status["loop"]["control_period_s"] == pytest.approx(125e-6)
    assert status["compensator"]["compensator_type"] == 0
    assert status["faults"] == []


def test_status_generic_profile_says_it_has_no_compensator(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert run(["status", "--sim", "--profile", "generic-cia402"]) == 0
    assert "has no torque-reference filter" in capsys.readouterr().out


def test_status_errors_exit_codes(
    capsys: pytest.CaptureFixture[str], monkeypatch, tmp_path
) -> None:
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    assert run(["status"]) == 3
    assert "--sim" in capsys.readouterr().err
    assert run(["status", "--sim", "--profile", "nosuch"]) == 2
    assert "error: no profile 'nosuch'" in capsys.readouterr().err
