"""Drive profiles: shipped files, user files, schema errors, scaling and ranges."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.errors import ProfileError
from drivers.profile import COMPENSATOR_PARAMETERS, load_profile, shipped_profiles


def test_shipped_profiles_load() -> None:
    assert {"virtual", "generic-cia402"} <= set(shipped_profiles())
    virtual = load_profile("virtual")
    virtual.require(COMPENSATOR_PARAMETERS)  # the virtual drive has every compensator object
    assert virtual.fir_realisation == "interpolated"
    assert virtual.signals["load_speed"] == "load_speed_rad_s"
    generic = load_profile(None)
    assert generic.name == "generic-cia402"
    assert not any(generic.has(n) for n in COMPENSATOR_PARAMETERS)
    assert generic.loop["control_period_s"] == pytest.approx(125e-6)


def test_generic_profile_names_every_missing_object() -> None:
    with pytest.raises(ProfileError) as info:
        load_profile("generic-cia402").require(["speed_rad_s", "fir_delay_s", "notch_k1"])
    assert "lacks the objects for fir_delay_s, notch_k1" in str(info.value)


def test_scaling_and_range_checks() -> None:
    virtual = load_profile("virtual")
    offset = virtual.parameter("torque_offset_nm")
    assert offset.to_raw(0.57, rated_torque_nm=5.7) == 100  # per mille of rated torque
    assert offset.from_raw(-100, rated_torque_nm=5.7) == pytest.approx(-0.57)
    assert virtual.parameter("control_period_s").from_raw(125000) == pytest.approx(125e-6)
    assert virtual.parameter("speed_rad_s").from_raw(1500) == pytest.approx(1.5)
    with pytest.raises(ProfileError, match=r"outside the allowed range \[0, 0.1\] s"):
        virtual.parameter("fir_delay_s").to_raw(0.2)
    with pytest.raises(ProfileError, match="rated torque, which is unknown"):
        offset.to_raw(0.1)
    with pytest.raises(ProfileError, match="not a finite number"):
        virtual.parameter("speed_kp").to_raw(float("nan"))


def test_user_profile_by_path_overrides_a_standard_object(tmp_path: Path) -> None:
    path = tmp_path / "mydrive.toml"
    path.write_text(
        '[profile]\nname = "mydrive"\n'
        "[parameters.speed_rad_s]\nscale = 0.10471975511965977  # 1 r/min\n"
        '[parameters.speed_kp]\nindex = 0x60F9\nsubindex = 1\ntype = "U16"\nscale = 0.001\n'
        "max = 10.0\n"
    )
    prof = load_profile(str(path))
    assert prof.name == "mydrive" and prof.path == path
    assert prof.parameter("speed_rad_s").index == 0x606C  # standard entry kept
    assert prof.parameter("speed_rad_s").from_raw(3000) == pytest.approx(314.159, rel=1e-5)
    assert prof.parameter("speed_kp").to_raw(2.5) == 2500


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ("[profil]\n", "profil", "unknown section"),
        ("[parameters.x]\nindex = 0x2000\n", "parameters.x.type", "missing"),
        ('[parameters.x]\nindex = 0x2000\ntype = "FLOAT"\n', "parameters.x.type", "must be one of"),
        ('[parameters.x]\nindex = 5\ntype = "U8"\n', "parameters.x.index", "0x1000..0xFFFF"),
        (
            '[parameters.x]\nindex = 0x2000\ntype = "U8"\nunits = "s"\n',
            "parameters.x.units",
            "unknown key",
        ),
        (
            '[parameters.x]\nindex = 0x2000\ntype = "U8"\nmin = 3\nmax = 1\n',
            "parameters.x",
            "min is greater than max",
        ),
        ('[fir]\nrealisation = "magic"\n', "fir.realisation", "must be one of"),
        ('[loop]\ncontrol_period_s = "nope"\n', "loop.control_period_s", "names parameter 'nope'"),
        ("[loop]\ncontrol_period_s = -1.0\n", "loop.control_period_s", "non-negative"),
        ('[signals]\nload_speed = "nope"\n', "signals.load_speed", "must name a parameter"),
        ("[profile\n", "", "not valid TOML"),
    ],
)
def test_schema_errors_name_file_key_and_problem(
    tmp_path: Path, text: str, key: str, problem: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    message = str(info.value)
    assert message.startswith(str(path)) and key in message and problem in message


def test_unknown_names_and_files() -> None:
    with pytest.raises(ProfileError, match="no profile 'nosuch': give a TOML file or one of"):
        load_profile("nosuch")
    with pytest.raises(ProfileError, match="cannot read profile"):
        load_profile("/nonexistent/drive.toml")
