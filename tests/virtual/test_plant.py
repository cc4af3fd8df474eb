"""Plant files and the exact discretisation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import PlantFileError
from drivers.virtual.plant import (
    DiscretePlant,
    default_plant,
    load_plant,
    shipped_plant_names,
    shipped_plant_path,
)

GOOD = """
[plant]
jm = 0.00062
jl = 0.00084
ks = 350.0
kv = 0.004
[sensor]
feedback = "motor"
[drive]
control_period_s = 125e-6
"""


def test_shipped_plants() -> None:
    assert {"paper", "paper-load", "belt", "stiff"} <= set(shipped_plant_names())
    paper = default_plant()
    assert (paper.jm, paper.jl, paper.ks, paper.kv) == (0.00062, 0.00084, 350.0, 0.004)
    assert paper.omega_p_rad_s == pytest.approx(990.5, abs=0.1)
    assert paper.resonance_hz == pytest.approx(157.6, abs=0.1)
    assert paper.zeta_p == pytest.approx(0.0057, abs=0.00005)
    assert (paper.quantum_rad_s, paper.noise_rad_s) == (0.15, 0.05)
    assert load_plant(shipped_plant_path("paper-load")).feedback == "load"
    belt = load_plant(shipped_plant_path("belt"))
    assert belt.resonance_hz == pytest.approx(40.0, rel=0.05)
    assert belt.jl / belt.jm == pytest.approx(4.0, rel=0.1)
    stiff = load_plant(shipped_plant_path("stiff"))
    assert stiff.resonance_hz == pytest.approx(300.0, rel=0.05)


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (("kv = 0.004", "kv = 0.004\nmass = 3.0"), "plant.mass"),
        (("jm = 0.00062", "jm = -0.00062"), "plant.jm"),
        (("ks = 350.0", "ks = 0.0"), "plant.ks"),
        (("ks = 350.0", 'ks = "stiff"'), "plant.ks"),
        (("jl = 0.00084\n", ""), "plant.jl"),
        (('feedback = "motor"', 'feedback = "belt"'), "sensor.feedback"),
        (("control_period_s = 125e-6", "control_period_s = 125e-6\nfoo = 1"), "drive.foo"),
        (("[sensor]", "[sensors]"), "sensors"),
    ],
)
def test_bad_plant_files_name_the_key(tmp_path: Path, change: tuple[str, str], named: str) -> None:
    path = tmp_path / "plant.toml"
    path.write_text(GOOD.replace(*change), encoding="utf-8")
    with pytest.raises(PlantFileError, match=named.replace(".", r"\.")):
        load_plant(path)


def test_unreadable_plant_files(tmp_path: Path) -> None:
    with pytest.raises(PlantFileError, match="cannot read"):
        load_plant(tmp_path / "missing.toml")
    path = tmp_path / "broken.toml"
    path.write_text("[plant\njm = 1", encoding="utf-8")
    with pytest.raises(PlantFileError, match="not valid TOML"):
        load_plant(path)


def test_good_file_fills_defaults(tmp_path: Path) -> None:
    path = tmp_path / "plant.toml"
    path.write_text(GOOD, encoding="utf-8")
    cfg = load_plant(path)
    assert cfg.torque_limit_nm == 24.0 and cfg.current_loop_pole_rad_s == 2000.0


def test_float_update_equals_the_matrix_exponential() -> None:
    plant = DiscretePlant(default_plant())
    rng = np.random.default_rng(0)
    x = rng.normal(size=6)
    u = rng.normal(size=2)
    plant.x = [float(v) for v in x]
    plant.step(float(u[0]), float(u[1]))
    np.testing.assert_allclose(plant.x, plant.ad @ x + plant.bd @ u, rtol=1e-12, atol=1e-15)


def test_current_loop_is_a_double_pole() -> None:
    cfg = default_plant()
    plant = DiscretePlant(cfg)
    eig = np.sort(np.abs(np.linalg.eigvals(plant.ad)))
    pole = math.exp(-cfg.current_loop_pole_rad_s * cfg.control_period_s)
    assert np.sum(np.isclose(eig, pole, rtol=1e-6)) == 2
