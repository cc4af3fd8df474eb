"""A profile skeleton from a device description (``servotune profile new --eds FILE``).

The skeleton loads as it is (it names the identity, keeps the built-in standard
objects, overrides a standard object's data type where the file says another);
what needs a person is written as comments: which standard objects the file
lacks, and vendor objects whose names look like speed-loop gains, torque or
current reference filters or the loop rate, each as a commented
``[parameters.NAME]`` entry to confirm (logical name, unit, scale).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from drivers.eds import DeviceDescription, OdEntry
from drivers.profile import STANDARD_PARAMETERS

#: CiA 402 objects whose presence the skeleton reports (index -> what it is for).
CIA402_OBJECTS: dict[int, str] = {
    0x6040: "controlword",
    0x6041: "statusword",
    0x6060: "modes of operation",
    0x6061: "modes of operation display",
    0x603F: "error code",
    0x6064: "position actual value",
    0x606C: "velocity actual value",
    0x6071: "target torque (cyclic synchronous torque: open-loop identify)",
    0x6072: "max torque (the experiments' torque clamp)",
    0x6074: "torque demand",
    0x6076: "motor rated torque (torque unit)",
    0x6077: "torque actual value",
    0x6080: "max motor speed",
    0x60B2: "torque offset (closed-loop excitation)",
    0x60FF: "target velocity (cyclic synchronous velocity)",
    0x6502: "supported drive modes",
}

_SPEED = re.compile(r"veloc|speed|\bvel\b", re.I)
_GAIN = re.compile(
    r"gain|\bkp\b|\bki\b|\bti\b|proportional|integral|integrator|\bp constant|"
    r"proportional constant|integral constant",
    re.I,
)
_NOT_SPEED_GAIN = re.compile(
    r"observer|feed ?forward|\bff\b|pre-control|prbs|internal|auxiliary|dual loop|"
    r"position control|\bpos\b|torque|current|\bcur\b|antiwindup|anti-windup|limit|"
    r"derivative|\bkd\b|deadband|open loop|max|acceleration|filter",
    re.I,
)
_FILTER = re.compile(r"filter|notch|biquad", re.I)
_TORQUE_PATH = re.compile(
    r"torque|current|\bcur\b|demand|reference|\bref\b|set.?point|\biq\b", re.I
)
_NOT_TORQUE_FILTER = re.compile(
    r"actual|sensor|encoder|feedback|\bfbk\b|glitch|resolver|analog|velocity|position", re.I
)
_LOOP_RATE = re.compile(r"(loop|\bpos.?vel\b).*(rate|frequency)|(rate|frequency).*loop", re.I)


def _words(entry: OdEntry) -> str:
    # XDF ids are SNAKE_CASE: split them so that \b matches their parts.
    return entry.name.replace("_", " ")


def speed_gain_candidates(objects: Iterable[OdEntry]) -> list[OdEntry]:
    """Writable vendor objects whose names look like speed-loop gains."""
    return [
        e
        for e in objects
        if 0x2000 <= e.index < 0x6000
        and e.access == "rw"
        and _SPEED.search(_words(e))
        and _GAIN.search(_words(e))
        and not _NOT_SPEED_GAIN.search(_words(e))
    ]


def torque_filter_candidates(objects: Iterable[OdEntry]) -> list[OdEntry]:
    """Writable vendor objects whose names look like torque/current reference filters."""
    return [
        e
        for e in objects
        if 0x2000 <= e.index < 0x6000
        and e.access == "rw"
        and _FILTER.search(_words(e))
        and _TORQUE_PATH.search(_words(e))
        and not _NOT_TORQUE_FILTER.search(_words(e))
        and "number of entries" not in e.name.lower()
    ]


def loop_rate_candidates(objects: Iterable[OdEntry]) -> list[OdEntry]:
    """Vendor objects whose names look like the rate of the speed loop."""
    return [
        e
        for e in objects
        if 0x2000 <= e.index < 0x6000
        and _LOOP_RATE.search(_words(e))
        and not re.search(r"current|\bcur\b|open loop", _words(e), re.I)
    ]


def _guess_name(entry: OdEntry, kind: str) -> str:
    words = _words(entry).lower()
    if kind == "gain":
        if re.search(r"\bkp\b|proportional|\bp gain|\bp constant", words):
            return "speed_kp"
        if re.search(r"\bti\b|integrator time", words):
            return "speed_ti"
        if re.search(r"\bki\b|integral|\bi gain|\bi constant", words):
            return "speed_ki"
    slug = re.sub(r"[^a-z0-9]+", "_", words).strip("_")[:48]
    return f"vendor_{slug}" if slug else f"vendor_{entry.index:04x}_{entry.subindex:02x}"


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "my-drive"


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _comment_entry(entry: OdEntry, name: str, why: str) -> list[str]:
    lines = [f"# {entry.address} {entry.name!s}: {why}"]
    if entry.type is None:
        lines.append(f"#   (type {entry.raw_type} cannot be mapped by a profile)")
        return lines
    extra = []
    if entry.unit:
        extra.append(f"unit in the file: {entry.unit}")
    if entry.default:
        extra.append(f"default {entry.default}")
    if extra:
        lines.append(f"#   {'; '.join(extra)}")
    lines += [
        f"# [parameters.{name}]",
        f"# index = 0x{entry.index:04X}",
        f"# subindex = {entry.subindex}",
        f'# type = "{entry.type}"',
        '# unit = ""           # the SI unit of the host-side value (N m s/rad, Hz, ...)',
        "# scale = 1.0         # SI value = raw value * scale: from the vendor's manual",
        f"# description = {_toml_string(entry.name)}",
        "",
    ]
    return lines


def render_skeleton(desc: DeviceDescription, name: str | None = None) -> str:
    """The TOML text of a profile skeleton for the drive ``desc`` describes.

    Parameters
    ----------
    desc : DeviceDescription
        From :func:`drivers.eds.read_device_description`.
    name : str, optional
        Profile name (default: from the product name in the file).
    """
    pname = name or _slug(desc.product_name or desc.path.stem)
    out = [
        f"# Profile skeleton written by `servotune profile new` from {desc.path.name}.",
        "# What is not commented out loads as it is (the built-in standard CiA 402 objects);",
        "# every commented entry is a guess from an object's name: confirm it against the",
        "# vendor's manual (unit, scale, range) before uncommenting.",
        "[profile]",
        f"name = {_toml_string(pname)}",
        f"description = {_toml_string(f'{desc.product_name or pname} (skeleton, to confirm)')}",
        "",
    ]
    if desc.vendor_id is not None and desc.product_code is not None:
        out += [
            "[identity]",
            f"# From the file: vendor {desc.vendor_name or '-'}, revision "
            + ("-" if desc.revision is None else f"0x{desc.revision:08X}"),
            f"vendor_id = 0x{desc.vendor_id:08X}",
            f"product_codes = [0x{desc.product_code:08X}]",
        ]
        if desc.device_type is not None:
            out.append(f"device_type = 0x{desc.device_type:08X}")
        out.append("")
    else:
        out += [
            "# The file states no vendor id: read 0x1018 from the drive (servotune scan)",
            "# and fill in the identity:",
            "# [identity]",
            "# vendor_id = 0x........",
        ]
        if desc.product_code is not None:
            out.append(f"# product_codes = [0x{desc.product_code:08X}]")
        out.append("")
    out += ["# Standard CiA 402 objects in the file:"]
    missing = []
    for index, what in CIA402_OBJECTS.items():
        entry = desc.find(index)
        if entry is None:
            missing.append((index, what))
        else:
            out.append(f"#   0x{index:04X} {what}: present ({entry.raw_type}, {entry.access})")
    for index, what in missing:
        out.append(f"#   0x{index:04X} {what}: MISSING in the file")
    out.append("")
    rates = loop_rate_candidates(desc.objects)
    out += [
        "[loop]",
        "# Typical values (no standard object holds them): replace with your drive's.",
        "control_period_s = 125e-6",
        "current_loop_pole_rad_s = 2000.0",
        "computation_delay_samples = 1",
    ]
    for entry in rates:
        out.append(
            f"# loop rate candidate: {entry.address} {entry.name} ({entry.unit or 'no unit'})"
        )
    out += [
        "",
        "[fir]",
        '# No drive found so far has an FIR stage: "whole-rounded" is the safe assumption.',
        'realisation = "whole-rounded"',
        "",
        "[signals]",
        'torque_demand = "torque_demand_nm"',
        'position = "position_rad"',
        "",
    ]
    # A standard object the file types differently: override the type (a wrong size
    # would make every SDO of it fail).
    overrides = []
    for pname_std, entry_std in STANDARD_PARAMETERS.items():
        found = desc.find(entry_std["index"], entry_std["subindex"])
        if found is not None and found.type is not None and found.type != entry_std["type"]:
            overrides += [
                f"# {found.address} {found.name}: {found.type} in the file, "
                f"{entry_std['type']} in the standard",
                f"[parameters.{pname_std}]",
                f'type = "{found.type}"',
                "",
            ]
    out += overrides
    gains = speed_gain_candidates(desc.objects)
    out.append("# Speed-loop gain candidates (servotune needs speed_kp and speed_ki in SI units):")
    if not gains:
        out.append("#   none found by name")
    for entry in gains:
        out += _comment_entry(entry, _guess_name(entry, "gain"), "looks like a speed-loop gain")
    out.append("")
    filters = torque_filter_candidates(desc.objects)
    out.append("# Torque/current reference filter candidates:")
    if not filters:
        out.append("#   none found by name")
    for entry in filters:
        out += _comment_entry(
            entry, _guess_name(entry, "filter"), "looks like a torque/current reference filter"
        )
    return "\n".join(out).rstrip() + "\n"
