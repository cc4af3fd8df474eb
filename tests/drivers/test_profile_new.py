"""``servotune profile new --eds FILE``: a skeleton that loads, from real and small files."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.eds import read_device_description
from drivers.errors import ProfileError
from drivers.profile import load_profile, match_profile
from drivers.profile_skeleton import (
    render_skeleton,
    speed_gain_candidates,
    torque_filter_candidates,
)
from tuner.cli import run

REPO = Path(__file__).resolve().parents[2]
SHARED_EDS = next(
    (p for p in (REPO.parent / "shared" / "eds", Path("/work/shared/eds")) if p.is_dir()), None
)
needs_shared = pytest.mark.skipif(
    SHARED_EDS is None, reason="../shared/eds (real drives' object dictionaries) is absent"
)

SMALL_EDS = """\
[FileInfo]
FileName=small.eds
EDSVersion=4.0

[DeviceInfo]
VendorName=Acme Motion
VendorNumber=0x00001234
ProductName=Acme Servo 7
ProductNumber=0x00000042
RevisionNumber=0x00020001

[MandatoryObjects]
SupportedObjects=2
1=0x1000
2=0x1018

[OptionalObjects]
SupportedObjects=3
1=0x6040
2=0x6041
3=0x60B2

[ManufacturerObjects]
SupportedObjects=3
1=0x2010
2=0x2020
3=0x2030

[1000]
ParameterName=Device type
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x00020192

[1018]
ParameterName=Identity object
ObjectType=0x9
SubNumber=3

[1018sub0]
ParameterName=Highest sub-index supported
ObjectType=0x7
DataType=0x0005
AccessType=ro
DefaultValue=2

[1018sub1]
ParameterName=Vendor-ID
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x00001234

[1018sub2]
ParameterName=Product code
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x00000042

[6040]
ParameterName=Controlword
ObjectType=0x7
DataType=0x0006
AccessType=rw

[6041]
ParameterName=Statusword
ObjectType=0x7
DataType=0x0006
AccessType=ro

[60B2]
ParameterName=Torque offset
ObjectType=0x7
DataType=0x0004
AccessType=rw

[2010]
ParameterName=Speed controller
ObjectType=0x9
SubNumber=3

[2010sub0]
ParameterName=Number of entries
ObjectType=0x7
DataType=0x0005
AccessType=ro
DefaultValue=2

[2010sub1]
ParameterName=Proportional gain
ObjectType=0x7
DataType=0x0008
AccessType=rw
DefaultValue=0.5

[2010sub2]
ParameterName=Integral gain
ObjectType=0x7
DataType=0x0008
AccessType=rw
DefaultValue=20

[2020]
ParameterName=Torque reference notch filter frequency
ObjectType=0x7
DataType=0x0006
AccessType=rw
DefaultValue=500

[2030]
ParameterName=Encoder glitch filter
ObjectType=0x7
DataType=0x0005
AccessType=rw
"""


def skeleton_of(source: Path, tmp_path: Path) -> tuple[str, Path]:
    out = tmp_path / f"{source.stem}.toml"
    assert run(["profile", "new", "--eds", str(source), "--out", str(out)]) == 0
    return out.read_text(encoding="utf-8"), out


def test_a_small_eds_gives_identity_standard_objects_and_candidates(tmp_path: Path) -> None:
    eds = tmp_path / "small.eds"
    eds.write_text(SMALL_EDS, encoding="ascii")
    text, out = skeleton_of(eds, tmp_path)
    profile = load_profile(out)
    assert profile.name == "acme-servo-7"
    assert profile.identity is not None
    assert profile.identity.vendor_id == 0x1234 and profile.identity.product_codes == (0x42,)
    assert profile.identity.device_type == 0x00020192
    assert profile.identity.matches(0x1234, 0x42, 0x00020192)
    # The file's INT32 torque offset overrides the standard's INT16.
    assert profile.parameter("torque_offset_nm").type == "I32"
    assert "#   0x6040 controlword: present" in text
    assert "#   0x6072 max torque (the experiments' torque clamp): MISSING" in text
    assert "# [parameters.speed_kp]\n# index = 0x2010\n# subindex = 1" in text
    assert "# [parameters.speed_ki]\n# index = 0x2010\n# subindex = 2" in text
    assert "# 0x2020:00 Torque reference notch filter frequency: looks like a torque" in text
    assert "Encoder glitch filter" not in text  # not on the torque path
    assert not profile.has("speed_kp")  # candidates stay comments until confirmed


@needs_shared
@pytest.mark.parametrize(
    "name",
    sorted(p.name for p in (SHARED_EDS or Path("/nonexistent")).glob("*") if p.suffix != ".md"),
)
def test_every_shared_file_gives_a_skeleton_that_loads(name: str, tmp_path: Path) -> None:
    assert SHARED_EDS is not None
    _, out = skeleton_of(SHARED_EDS / name, tmp_path)
    profile = load_profile(out)
    assert profile.has("controlword") and profile.has("statusword")


@needs_shared
def test_real_files_name_their_gains_and_filters() -> None:
    assert SHARED_EDS is not None

    def addresses(name: str, pick: object) -> set[tuple[int, int]]:
        desc = read_device_description(SHARED_EDS / name)
        return {(e.index, e.subindex) for e in pick(desc.objects)}  # type: ignore[operator]

    epos = read_device_description(SHARED_EDS / "maxon-epos4-50-5.eds")
    assert (epos.vendor_id, epos.product_code) == (0xFB, 0x61500000)
    assert {(0x30A2, 1), (0x30A2, 2)} <= addresses("maxon-epos4-50-5.eds", speed_gain_candidates)
    assert addresses("maxon-epos4-50-5.eds", torque_filter_candidates) == set()
    # The EPOS4 has no 0x6072 (its current limit is 0x3001:02): the skeleton says so.
    assert "#   0x6072 max torque (the experiments' torque clamp): MISSING" in render_skeleton(epos)
    nanotec = addresses("nanotec-c5-e-2-09.eds", speed_gain_candidates)
    assert {(0x321B, 1), (0x321B, 2)} <= nanotec
    xdf = "ingenia-everest-xcr-c-can-1.8.1.xdf"
    assert {(0x250A, 0), (0x250B, 0)} <= addresses(xdf, speed_gain_candidates)
    filters = addresses(xdf, torque_filter_candidates)
    assert {(i, 0) for i in (*range(0x2580, 0x2584), *range(0x2588, 0x258C))} <= filters
    everest = read_device_description(SHARED_EDS / xdf)
    assert everest.product_code == 46342145 and everest.vendor_id is None
    text = render_skeleton(everest)
    assert "# The file states no vendor id" in text and "# loop rate candidate: 0x2520:00" in text


def test_bad_files_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cases = {
        "garbage.eds": b"\x00\xffnot an eds",
        "noheader.eds": b"[x\n",
        "empty.eds": b"",
        "other.xdf": b"<a/>",
        "notxml.xdf": b"<IngeniaDictionary>",
        "drive.txt": b"x",
    }
    for name, data in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        capsys.readouterr()
        assert run(["profile", "new", "--eds", str(path)]) == 2, name
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, (name, err)
        with pytest.raises(ProfileError):
            read_device_description(path)


def test_an_existing_out_file_is_not_overwritten(tmp_path: Path) -> None:
    eds = tmp_path / "small.eds"
    eds.write_text(SMALL_EDS, encoding="ascii")
    out = tmp_path / "mine.toml"
    out.write_text("# my work\n", encoding="utf-8")
    assert run(["profile", "new", "--eds", str(eds), "--out", str(out)]) == 2
    assert out.read_text(encoding="utf-8") == "# my work\n"


def test_the_virtual_profile_is_matched_from_its_identity() -> None:
    assert match_profile(0x00000000, 0x00005354, 0x00020192) == "virtual"
    assert match_profile(0x00000000, 0x00005354, None) == "virtual"
    assert match_profile(0x00000000, 0x00001111, 0x00020192) is None
    assert match_profile(0x000000FB, 0x61500000, 0x00020192) in (None, "maxon-epos4")
