"""The emulated families' objects against the drives' own public dictionaries
(../shared/eds: EDS files, and Ingenia's XDF): index, sub-index, data type, access.

Skips, saying so, when the shared folder is absent. The family profiles must name the
same objects the emulation presents (same address, type and access)."""

from __future__ import annotations

import uuid
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from canopen.objectdictionary import ODRecord, ODVariable

from drivers.profile import DATA_TYPES, load_profile
from drivers.virtual.families import FAMILIES
from drivers.virtual.node import VirtualDrive

REPO = Path(__file__).resolve().parents[2]
#: ../shared from the repository root; /work/shared is the same place.
SHARED_CANDIDATES = (REPO.parent / "shared" / "eds", Path("/work/shared/eds"))
FILES = {
    "ingenia-everest": "ingenia-everest-xcr-c-can-1.8.1.xdf",
    "maxon-epos4": "maxon-epos4-50-5.eds",
    "nanotec-c5e": "nanotec-c5-e-2-09.eds",
}
_XDF_TYPES = {"u8": 0x5, "u16": 0x6, "u32": 0x7, "s8": 0x2, "s16": 0x3, "s32": 0x4, "float": 0x8}

Entry = tuple[int, str]  # data type code, "ro" | "rw"


def _eds_dir() -> Path:
    for folder in SHARED_CANDIDATES:
        if folder.is_dir():
            return folder
    pytest.skip(f"no drive dictionaries: {SHARED_CANDIDATES[0]} (or /work/shared/eds) is absent")


def _access(text: str) -> str:
    return "ro" if text.lower() in ("ro", "r", "const") else "rw"


def _dictionary(path: Path) -> dict[tuple[int, int], Entry]:
    """(index, sub) -> (data type, access) of an EDS or an Ingenia XDF."""
    out: dict[tuple[int, int], Entry] = {}
    if path.suffix == ".xdf":
        for reg in ET.parse(path).getroot().iter("Register"):
            address = int(reg.attrib["address"], 16)
            dtype = _XDF_TYPES.get(reg.attrib.get("dtype", ""))
            if dtype is not None:
                out[(address >> 8, address & 0xFF)] = (
                    dtype,
                    _access(reg.attrib.get("access", "r")),
                )
        return out
    od = canopen.import_od(str(path))
    for obj in od.values():
        for var in [obj] if isinstance(obj, ODVariable) else list(obj.values()):
            if var.data_type is not None:
                out[(var.index, var.subindex)] = (var.data_type, _access(var.access_type))
    return out


@pytest.fixture(params=sorted(FAMILIES))
def emulated(request: pytest.FixtureRequest) -> Iterator[tuple[str, VirtualDrive]]:
    bus = can.Bus(interface="virtual", channel=f"eds-{uuid.uuid4().hex}")
    try:
        yield request.param, VirtualDrive(bus, node_id=1, emulate=request.param)
    finally:
        bus.shutdown()


def _presented(drive: VirtualDrive) -> dict[tuple[int, int], Entry]:
    out: dict[tuple[int, int], Entry] = {}
    for obj in drive.od.values():
        members = [obj] if isinstance(obj, ODVariable) else list(obj.values())
        for var in members:
            if isinstance(obj, ODRecord) and var.subindex == 0:
                continue  # "highest sub-index": structure, not a setting
            assert var.data_type is not None
            out[(var.index, var.subindex)] = (var.data_type, _access(var.access_type))
    return out


def test_emulated_objects_are_the_families_objects(emulated: tuple[str, VirtualDrive]) -> None:
    name, drive = emulated
    real = _dictionary(_eds_dir() / FILES[name])
    family = FAMILIES[name]
    presented = _presented(drive)
    # Communication records (PDOs, SDO server) are the virtual drive's; the settings and
    # identity are compared: vendor objects exactly, standard ones where the file has them.
    compared = {k: v for k, v in presented.items() if k[0] >= 0x2000 or k[0] in (0x1000, 0x1018)}
    vendor = {(o.index, o.subindex) for o in family.objects}
    assert vendor == {k for k in compared if 0x2000 <= k[0] < 0x6000} | {
        k for k in vendor if k[0] >= 0x6000
    }
    assert vendor <= compared.keys()
    assert not {k for k in compared if k[0] in family.removed_standard}
    missing = {k for k in compared if k not in real}
    assert missing == family.kept_standard, f"{name}: not in {FILES[name]}: {sorted(missing)}"
    assert not missing & vendor
    wrong = {
        f"0x{k[0]:04X}:{k[1]:02X} emulated {compared[k]}, file {real[k]}"
        for k in compared
        if k in real and compared[k][0] != real[k][0]
    }
    assert wrong == set()
    for key in vendor:  # access too: what the host may write
        assert compared[key][1] == real[key][1], f"0x{key[0]:04X}:{key[1]:02X} access"


def test_family_profiles_name_the_emulated_objects(emulated: tuple[str, VirtualDrive]) -> None:
    name, drive = emulated
    profile = load_profile(name)
    presented = _presented(drive)
    family = FAMILIES[name]
    identity = profile.identity
    assert identity is not None and identity.matches(
        family.vendor_id, family.product_code, family.device_type
    )
    vendor = [p for p in profile.parameters.values() if 0x2000 <= p.index < 0x6000]
    assert vendor
    for param in vendor:
        key = (param.index, param.subindex)
        assert key in presented, f"{name}: {param.name} {param.address} is not emulated"
        data_type, access = presented[key]
        assert DATA_TYPES[param.type][1] == data_type, f"{param.name} type"
        # A profile may keep the host from writing an object (motor data), never the reverse.
        assert param.access == "ro" or access == "rw", f"{param.name} access"
