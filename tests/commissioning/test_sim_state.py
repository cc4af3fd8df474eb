"""The in-process virtual drive's "flash": one per node and plant, seen by every command."""

from __future__ import annotations

from tests.commissioning.conftest import PLANTS, CliRunner


def test_status_and_reset_see_what_apply_stored(cli: CliRunner) -> None:
    assert cli("identify", "--sim").code == 0
    applied = cli("apply", "--sim", "--compensator", "notch", "--store", "--json")
    assert applied.code == 0, applied.err
    status = cli("status", "--sim", "--json")
    assert status.code == 0, status.err
    assert status.json()["compensator"]["compensator_type"] == 2  # the stored notch
    assert cli("reset", "--sim").code == 0


def test_a_drive_stored_on_one_plant_does_not_leak_into_another(cli: CliRunner) -> None:
    assert cli("identify", "--sim").code == 0
    assert cli("apply", "--sim", "--compensator", "notch", "--store").code == 0
    other = ["--sim", "--sim-plant", str(PLANTS / "belt.toml")]
    status = cli("status", *other, "--json")
    assert status.code == 0, status.err
    assert status.json()["compensator"]["compensator_type"] == 0  # as the belt drive came
