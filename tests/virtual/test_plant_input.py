"""Hostile plant files are refused at load, naming the key and its range (issue 16)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from drivers.errors import PlantFileError
from drivers.virtual.firmware import COMP_NOTCH_K, ERR_PARAMETER, MODE_CSV, Firmware
from drivers.virtual.plant import (
    DiscretePlant,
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

[drive]
control_period_s = 125e-6
current_loop_pole_rad_s = 2000.0
"""


def _with(key: str, value: str) -> str:
    lines = [line for line in GOOD.splitlines() if not line.startswith(f"{key} =")]
    section = "[drive]" if key in ("control_period_s", "current_loop_pole_rad_s") else "[plant]"
    if key in ("quantum_rad_s", "noise_rad_s"):
        lines += ["[sensor]"]
        section = "[sensor]"
    out = []
    for line in lines:
        out.append(line)
        if line == section:
            out.append(f"{key} = {value}")
    return "\n".join(out) + "\n"


def test_the_good_file_and_every_shipped_plant_load() -> None:
    for name in shipped_plant_names():
        cfg = load_plant(shipped_plant_path(name))
        assert math.isfinite(cfg.resonance_hz)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("control_period_s", "1e-12", r"drive.control_period_s = 1e-12 .* range 1e-05..0.01 s"),
        ("control_period_s", "0.5", r"drive.control_period_s = 0.5 .* range 1e-05..0.01 s"),
        ("jm", "1e-300", r"plant.jm = 1e-300 .* range 1e-07..1000 kg m\^2"),
        ("jl", "1e300", r"plant.jl = 1e\+300 .* range 1e-07..1000 kg m\^2"),
        ("ks", "1e300", r"plant.ks = 1e\+300 .* range 0.001..1e\+08 N m/rad"),
        ("kv", "-1.0", r"plant.kv = -1.0 .* range 0..10000 N m s/rad"),
        ("current_loop_pole_rad_s", "1e300", r"current_loop_pole_rad_s = 1e\+300 .* 1..1e\+06"),
        ("jm", "nan", r"plant.jm = nan is outside"),
        ("ks", "inf", r"plant.ks = inf is outside"),
        ("kv", "-inf", r"plant.kv = -inf is outside"),
        ("noise_rad_s", "nan", r"sensor.noise_rad_s = nan is outside"),
        ("current_loop_pole_rad_s", "nan", r"current_loop_pole_rad_s = nan is outside"),
    ],
)
def test_non_physical_values_are_refused_naming_key_and_range(
    tmp_path: Path, key: str, value: str, message: str
) -> None:
    path = tmp_path / "plant.toml"
    path.write_text(_with(key, value))
    with pytest.raises(PlantFileError, match=message) as info:
        load_plant(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"[plant]\njm = 0.0006\n# \xff\xfe latin-1 comment \xe9\n", r"is not UTF-8 text \(byte"),
        (b"x = " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested too deeply"),
        (b"[plant]\n" + b"a" * (2 << 20), "is larger than"),
        (b"[plant\njm = 1", "is not valid TOML"),
    ],
)
def test_malformed_files_are_refused(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "plant.toml"
    path.write_bytes(content)
    with pytest.raises(PlantFileError, match=message):
        load_plant(path)


def test_accepted_extremes_discretise_to_finite_matrices(tmp_path: Path) -> None:
    text = GOOD.replace("jm = 0.00062", "jm = 1e-7").replace("ks = 350.0", "ks = 1e-3")
    text = text.replace("current_loop_pole_rad_s = 2000.0", "current_loop_pole_rad_s = 1e6")
    path = tmp_path / "plant.toml"
    path.write_text(text)
    plant = DiscretePlant(load_plant(path))
    assert all(math.isfinite(v) for v in plant.ad.ravel())
    assert all(math.isfinite(v) for v in plant.bd.ravel())


def test_an_unstable_notch_trips_instead_of_producing_nan() -> None:
    fw = Firmware(load_plant(shipped_plant_path("paper")))
    fw.comp_type = COMP_NOTCH_K
    fw.notch_k = (2.5, 1.0, 1.0, 0.0, 0.0)  # poles at z = 2 and 0.5: diverges
    fw.compensator_changed()
    fw.mode = MODE_CSV
    fw.target_velocity_rad_s = 1.0
    fw.set_operation(1)
    for _ in range(5000):
        fw.begin_cycle()
        fw.finish_cycle(8)
        assert math.isfinite(fw.demand_nm) and math.isfinite(fw.speed_meas_rad_s)
        assert all(math.isfinite(v) for v in fw.plant.x)
    assert fw.trip_code == ERR_PARAMETER
    assert fw.operation == 0
