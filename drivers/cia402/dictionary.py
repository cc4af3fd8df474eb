"""The host's object dictionary of a drive, built from its profile.

canopen's PDO classes configure a mapping through the object dictionary, so
the host builds one from the profile: every profile parameter plus the PDO
communication and mapping records (0x1400-0x1403, 0x1600-0x1603,
0x1800-0x1803, 0x1A00-0x1A03).
"""

from __future__ import annotations

from canopen import ObjectDictionary
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

from drivers.profile import DATA_TYPES, Profile

N_PDOS = 4


def _var(name: str, index: int, sub: int, data_type: int, access: str = "rw") -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type = data_type
    var.access_type = access
    return var


def _pdo_records(od: ObjectDictionary) -> None:
    for base, kind in ((0x1400, "RPDO"), (0x1800, "TPDO")):
        for n in range(N_PDOS):
            com = ODRecord(f"{kind}{n + 1} communication parameter", base + n)
            com.add_member(_var("highest sub-index supported", base + n, 0, dt.UNSIGNED8, "ro"))
            com.add_member(_var("COB-ID", base + n, 1, dt.UNSIGNED32))
            com.add_member(_var("transmission type", base + n, 2, dt.UNSIGNED8))
            com.add_member(_var("inhibit time", base + n, 3, dt.UNSIGNED16))
            com.add_member(_var("event timer", base + n, 5, dt.UNSIGNED16))
            od.add_object(com)
            map_index = base + 0x200 + n
            mapping = ODRecord(f"{kind}{n + 1} mapping parameter", map_index)
            mapping.add_member(_var("number of mapped objects", map_index, 0, dt.UNSIGNED8))
            for sub in range(1, 9):
                mapping.add_member(_var(f"mapped object {sub}", map_index, sub, dt.UNSIGNED32))
            od.add_object(mapping)


def build_object_dictionary(profile: Profile) -> ObjectDictionary:
    """An object dictionary with the profile's parameters and the PDO records."""
    od = ObjectDictionary()
    _pdo_records(od)
    by_index: dict[int, list[ODVariable]] = {}
    for param in profile.parameters.values():
        var = _var(
            param.name,
            param.index,
            param.subindex,
            DATA_TYPES[param.type][1],
            "rw" if param.writable else "ro",
        )
        by_index.setdefault(param.index, []).append(var)
    for index, variables in sorted(by_index.items()):
        if index in od:
            continue
        if len(variables) == 1 and variables[0].subindex == 0:
            od.add_object(variables[0])
            continue
        record = ODRecord(variables[0].name, index)
        if all(v.subindex != 0 for v in variables):
            record.add_member(_var("highest sub-index supported", index, 0, dt.UNSIGNED8, "ro"))
        for var in variables:
            record.add_member(var)
        od.add_object(record)
    return od
