"""``apply --revert`` reverts the newest apply of the node, also one that was killed."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tuner.archive import list_runs, read_run
from tuner.commissioning.apply import newest_apply_run
from tuner.errors import InputError

from .conftest import CliRunner

# An apply killed right after its durable backup, before it wrote its result.
KILLED_APPLY = """
import sys, time
from tuner.archive import RunWriter

run = RunWriter.create(sys.argv[1], "apply", 1, ["servotune", "apply", "--sim"])
run.write_parameters("backup", {
    "speed_kp": 0.5, "speed_ki": 5.0, "compensator_type": 0.0,
    "fir_delay_s": 0.0, "fir_w0": 0.5, "fir_w1": 0.5, "cycle_period_s": 0.001,
}, durable=True)
print("backed up", flush=True)
time.sleep(60)
"""


def kill_an_apply(archive: Path) -> Path:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    child = subprocess.Popen(
        [sys.executable, "-c", KILLED_APPLY, str(archive)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "backed up"
        time.sleep(0.2)
    finally:
        child.kill()
        child.wait()
    (summary,) = [s for s in list_runs(archive) if s.result != "ok"]
    return summary.path


def test_revert_takes_the_killed_apply_not_the_older_one(cli: CliRunner, archive: Path) -> None:
    ident = cli("identify", "--sim", "--duration", "2")
    assert ident.code == 0, ident.err
    first = cli("apply", "--sim", "--compensator", "fir", "--json")
    assert first.code == 0, first.err
    older = first.json()["run"]
    killed = kill_an_apply(archive)
    assert newest_apply_run(archive, 1).name == killed.stem
    reverted = cli("apply", "--sim", "--revert", "--json")
    assert reverted.code == 0, reverted.err
    out = reverted.json()
    assert out["reverted"] == killed.stem != older
    # What the killed run backed up, compensator and gains, not the rest of the snapshot.
    assert out["restored"] == {
        "speed_kp": 0.5,
        "speed_ki": 5.0,
        "compensator_type": 0.0,
        "fir_delay_s": 0.0,
        "fir_w0": 0.5,
        "fir_w1": 0.5,
    }
    # The drive runs no compensator again (the FIR of the older apply is off).
    after = read_run(list_runs(archive)[-1].path).parameters["after"]
    assert after["compensator_type"] == 0 and after["speed_kp"] == pytest.approx(0.5)


def test_a_dry_run_is_not_what_revert_takes(cli: CliRunner, archive: Path) -> None:
    assert cli("identify", "--sim", "--duration", "2").code == 0
    real = cli("apply", "--sim", "--compensator", "fir", "--json")
    assert real.code == 0, real.err
    dry = cli("apply", "--sim", "--compensator", "notch", "--dry-run", "--json")
    assert dry.code == 0, dry.err
    assert newest_apply_run(archive, 1).name == real.json()["run"]


def test_no_apply_run_is_a_clear_refusal(archive: Path) -> None:
    archive.mkdir(parents=True)
    with pytest.raises(InputError, match="no apply run of node 1"):
        newest_apply_run(archive, 1)
