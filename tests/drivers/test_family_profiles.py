"""Profiles of real drive families: identity, the torque-filter description, match_profile
and the unit conversions of their speed-loop gains (raw -> SI -> raw and SI -> raw -> SI)."""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path

import pytest

from drivers.errors import ProfileError
from drivers.profile import load_profile, match_profile, parse_profile

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

FAMILIES = ("ingenia-everest", "maxon-epos4", "nanotec-c5e")


def test_every_shipped_profile_but_generic_names_its_identity() -> None:
    # The identities of the public dictionaries (../shared/eds) and of the virtual drive.
    assert match_profile(0x29C, 46342145, 0x00020192) == "ingenia-everest"
    assert match_profile(0xFB, 0x61500000, None) == "maxon-epos4"
    assert match_profile(0x26C, 0x11, 0x00060192) == "nanotec-c5e"
    assert match_profile(0x26C, 0xE, None) == "nanotec-c5e"  # the CL3-E
    assert match_profile(0, 0x5354, 0x00020192) == "virtual"
    # The virtual profile asks for its device type; unknown drives match nothing.
    assert match_profile(0, 0x5354, 0x00040192) is None
    assert match_profile(0x29C, 25, None) is None  # the legacy Everest dictionary
    assert match_profile(0x1234, 1, None) is None
    assert load_profile("generic-cia402").identity is None


def test_torque_filter_descriptions() -> None:
    ingenia = load_profile("ingenia-everest").torque_filter
    assert ingenia is not None and ingenia.kind == "biquad"
    assert ingenia.formula.startswith("assumed standard biquad")
    assert ingenia.rate_hz == "current_loop_rate_hz"
    assert ingenia.frequency_resolution_hz == 1.0 and ingenia.q_resolution is None
    assert [s.type for s in ingenia.stages] == ["filter1_type", "filter2_type"]
    profile = load_profile("ingenia-everest")
    first = ingenia.stages[0]
    addresses = [profile.parameter(n).address for n in (first.type, first.frequency_hz)]
    assert addresses == ["0x2580:00", "0x2581:00"]
    assert first.type_codes["notch"] == 5 and first.type_name(4) == "peak"
    virtual = load_profile("virtual").torque_filter
    assert virtual is not None and virtual.kind == "fir-notch" and virtual.stages == ()
    assert load_profile("maxon-epos4").torque_filter is None
    assert load_profile("nanotec-c5e").torque_filter is None
    assert load_profile("generic-cia402").torque_filter is None


#: (family, raw gain objects, constants of the conversion, expected SI Kp, Ki)
CASES = [
    # Ingenia: Kp 1.0 A/(rev/s) with Kt = 1.9 N m / 1 A -> 1.9/(2 pi); Ki = Kp * 12 Hz.
    (
        "ingenia-everest",
        {"speed_kp": 1.0, "speed_integral_rate_hz": 12.0},
        1.9,
        1.9 / (2 * math.pi),
        1.9 / (2 * math.pi) * 12.0,
    ),
    # EPOS4: 20000 uA s/rad, 500000 uA/rad with Kt 0.25 N m/A.
    ("maxon-epos4", {"speed_kp": 20000, "speed_ki": 500000}, 0.25, 0.005, 0.125),
    # Nanotec: 384 mA/Hz (Hz = rev/s), Ti 100000 us, Kt 1.0 N m/A.
    (
        "nanotec-c5e",
        {"speed_kp": 384, "speed_integral_time_s": 100000},
        1.0,
        0.384 / (2 * math.pi),
        0.384 / (2 * math.pi) / 0.1,
    ),
]


@pytest.mark.parametrize(("name", "raw", "kt", "kp", "ki"), CASES)
def test_gain_conversions_both_ways(
    name: str, raw: dict[str, float], kt: float, kp: float, ki: float
) -> None:
    profile = load_profile(name)
    assert profile.has_speed_gains
    assert set(profile.speed_gain_objects) == set(raw)
    si = profile.speed_gains_from_raw(raw, torque_constant_nm_per_a=kt)
    assert si == pytest.approx((kp, ki), rel=1e-12)
    back = profile.speed_gains_to_raw(*si, torque_constant_nm_per_a=kt)
    assert back == pytest.approx(raw, rel=1e-6)
    # SI -> raw -> SI within the objects' resolution (integers for EPOS4 and Nanotec).
    raw2 = profile.speed_gains_to_raw(0.3, 4.0, torque_constant_nm_per_a=kt)
    kp2, ki2 = profile.speed_gains_from_raw(raw2, torque_constant_nm_per_a=kt)
    assert kp2 == pytest.approx(0.3, rel=2e-3) and ki2 == pytest.approx(4.0, rel=2e-3)


def test_conversion_needs_the_torque_constant() -> None:
    profile = load_profile("maxon-epos4")
    with pytest.raises(ProfileError, match="motor torque constant is unknown"):
        profile.speed_gains_from_raw({"speed_kp": 1, "speed_ki": 1})
    assert profile.torque_constant == "motor_torque_constant_nm_per_a"
    assert load_profile("nanotec-c5e").torque_constant == 1.0
    assert load_profile("ingenia-everest").torque_constant == (
        "motor_rated_torque_nm",
        "motor_rated_current_a",
    )


def test_integrator_time_form_refuses_what_it_cannot_hold() -> None:
    profile = load_profile("nanotec-c5e")
    with pytest.raises(ProfileError, match="Ki must be positive"):
        profile.speed_gains_to_raw(0.3, 0.0, torque_constant_nm_per_a=1.0)
    with pytest.raises(ProfileError, match="Kp must be positive"):
        profile.speed_gains_to_raw(0.0, 1.0, torque_constant_nm_per_a=1.0)
    # Ti = 0 on the drive is "no integral action".
    assert (
        profile.speed_gains_from_raw(
            {"speed_kp": 100, "speed_integral_time_s": 0}, torque_constant_nm_per_a=1.0
        )[1]
        == 0.0
    )


def _profile(extra: str, tmp_path: Path) -> None:
    text = '[profile]\nname = "x"\n' + extra
    parse_profile(tomllib.loads(text), tmp_path / "x.toml")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("[identity]\nvendor_id = -1\nproduct_codes = [1]\n", "identity.vendor_id"),
        ("[identity]\nvendor_id = 1\nproduct_codes = []\n", "identity.product_codes"),
        ('[torque_filter]\nkind = "iir"\n', "torque_filter.kind: must be one of"),
        (
            '[torque_filter]\nkind = "biquad"\nformula = "x"\nrate_hz = 8000\n',
            "a biquad filter needs at least one stage",
        ),
        (
            '[torque_filter]\nkind = "biquad"\nformula = "x"\nrate_hz = 8000\n'
            '[[torque_filter.stages]]\ntype = "nosuch"\nfrequency_hz = "nosuch"\n'
            'q = "nosuch"\ngain_db = "nosuch"\ntype_codes = { off = 0 }\n',
            "torque_filter.stages[1].type: must name a parameter",
        ),
        (
            '[parameters.speed_kp]\nindex = 0x2000\ntype = "REAL32"\n'
            'relative_to = "torque_constant"\n',
            "motor.torque_constant_nm_per_a: missing",
        ),
        ('[speed_loop]\nintegral = "time"\n', "needs [parameters.speed_integral_time_s]"),
        ("[motor]\ntorque_constant_nm_per_a = -1.0\n", "must be a positive number (N m/A)"),
        (
            '[motor]\ntorque_constant_nm_per_a = 1.0\ntorque_base = "rated_current"\n',
            "'rated_current' needs [parameters.motor_rated_current_a]",
        ),
    ],
)
def test_schema_errors_name_the_key(extra: str, message: str, tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match=re.escape(message)):
        _profile(extra, tmp_path)


@pytest.mark.parametrize("name", FAMILIES)
def test_family_profiles_cite_their_source_for_every_object(name: str) -> None:
    # Each vendor object of the file has a comment naming where it comes from.
    text = (Path(load_profile(name).path or "")).read_text(encoding="utf-8")
    blocks = text.split("[parameters.")[1:]
    assert blocks
    before = text.split("[parameters.")
    for i, _ in enumerate(blocks):
        comment = before[i].rstrip().splitlines()[-1]
        assert comment.startswith("# "), f"{name}: parameter {i + 1} has no source comment"
