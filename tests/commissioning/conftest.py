"""Fixtures of the end-to-end tests: the CLI in-process, an archive per test."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from tuner.cli import run

PLANTS = Path(__file__).resolve().parents[2] / "drivers" / "virtual" / "plants"


@dataclass
class Result:
    code: int
    out: str
    err: str

    def json(self) -> dict:
        return json.loads(self.out)


CliRunner = Callable[..., Result]


def true_resonance_hz(plant: Path) -> float:
    """The two-mass resonance of a plant file, Hz (what identify must find)."""
    from drivers.virtual.plant import load_plant  # the test knows the truth, the host never

    c = load_plant(plant)
    return math.sqrt(c.ks * (1.0 / c.jm + 1.0 / c.jl)) / (2.0 * math.pi)


def identified(cli: CliRunner, plant: Path, rel: float) -> dict:
    """``identify --sim --sim-plant PLANT --json`` at its defaults: exit 0, the resonance
    within ``rel`` of the truth and inside its 95 % interval; returns the JSON."""
    truth = true_resonance_hz(plant)
    result = cli("identify", "--sim", "--sim-plant", str(plant), "--json")
    assert result.code == 0, result.err
    found: dict = result.json()
    assert found["resonance_hz"] == pytest.approx(truth, rel=rel)
    lo, hi = found["resonance_ci_hz"]
    assert lo <= truth <= hi
    return found


@pytest.fixture
def rigid_plant(tmp_path: Path) -> Path:
    """The paper's inertias on a shaft 5,700 times stiffer: no compliant mode in the band."""
    plant = tmp_path / "rigid.toml"
    plant.write_text(
        "[plant]\njm = 0.00062\njl = 0.00084\nks = 2.0e6\nkv = 0.004\n"
        '[sensor]\nfeedback = "motor"\nquantum_rad_s = 0.15\nnoise_rad_s = 0.05\n'
    )
    return plant


@pytest.fixture
def archive(tmp_path: Path) -> Path:
    return tmp_path / "runs"


@pytest.fixture
def cli(archive: Path, capsys: pytest.CaptureFixture[str]) -> CliRunner:
    """Run ``servotune ARGS --archive <tmp>`` in this process; return code and output."""

    def invoke(*args: str, with_archive: bool = True) -> Result:
        argv = list(args)
        if with_archive:
            argv += ["--archive", str(archive)]
        capsys.readouterr()
        code = run(argv)
        captured = capsys.readouterr()
        return Result(code, captured.out, captured.err)

    return invoke
