"""The shipped EDS agrees with the table in drivers/virtual/OBJECTS.md (the host's contract)."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ODVariable

from drivers.virtual.node import EDS_PATH

OBJECTS_MD = Path(__file__).resolve().parents[2] / "drivers" / "virtual" / "OBJECTS.md"
TYPES = {"U8": 0x05, "U16": 0x06, "U32": 0x07, "I8": 0x02, "I16": 0x03, "I32": 0x04, "REAL32": 0x08}
ROW = re.compile(
    r"^\| (0x[0-9A-F]{4})(?::(\d+)(?:\.\.(\d+))?)? \| [^|]+ \| (\w+) \| (ro|rw) \|", re.MULTILINE
)


def contract_rows() -> list[tuple[int, int, str, str]]:
    rows = []
    for index, first, last, type_name, access in ROW.findall(OBJECTS_MD.read_text("utf-8")):
        subs = range(int(first), int(last or first) + 1) if first else [0]
        rows += [(int(index, 16), sub, type_name, access) for sub in subs]
    return rows


@functools.cache
def eds() -> canopen.ObjectDictionary:
    return canopen.import_od(str(EDS_PATH), 1)


def test_the_table_was_parsed() -> None:
    assert len(contract_rows()) > 40


@pytest.mark.parametrize(("index", "sub", "type_name", "access"), contract_rows())
def test_eds_object_matches_the_contract(index: int, sub: int, type_name: str, access: str) -> None:
    obj = eds()[index]
    var = obj if isinstance(obj, ODVariable) else obj[sub]
    assert var.data_type == TYPES[type_name]
    assert var.writable == (access == "rw")
    assert var.readable
