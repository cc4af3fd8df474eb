"""The firmware objects of the virtual drive: codec, value range and effect.

Each writable firmware object (OBJECTS.md) has a :class:`ParamSpec`: how its
bytes decode, which values it accepts (else an SDO abort code) and what it
sets in :class:`~drivers.virtual.firmware.Firmware`. Communication objects
(0x1xxx), the controlword and the modes of operation are handled by the node.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from drivers.virtual.firmware import MAX_FIR_DELAY_S, Firmware

ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_TOO_LONG = 0x06040042
ABORT_CANNOT_STORE = 0x08000020

Check = Callable[[Firmware, float], int | None]
Apply = Callable[[Firmware, float], None]

# CANopen data type code -> struct format (little endian)
TYPE_FORMATS: dict[int, str] = {
    0x01: "<?",
    0x02: "<b",
    0x03: "<h",
    0x04: "<i",
    0x05: "<B",
    0x06: "<H",
    0x07: "<I",
    0x08: "<f",
}


@dataclass(frozen=True)
class ParamSpec:
    """One writable firmware object.

    Attributes
    ----------
    check : callable
        ``check(fw, value)`` returns ``None`` or a CiA 301 abort code.
    apply : callable
        ``apply(fw, value)`` sets the firmware.
    """

    check: Check
    apply: Apply


def in_range(low: float, high: float, high_open: bool = False) -> Check:
    """A check for ``low <= value <= high`` (``< high`` if ``high_open``)."""

    def check(fw: Firmware, value: float) -> int | None:
        if not math.isfinite(value):
            return ABORT_VALUE_RANGE
        if value < low:
            return ABORT_VALUE_TOO_LOW
        if value > high or (high_open and value >= high):
            return ABORT_VALUE_TOO_HIGH
        return None

    return check


def _any(fw: Firmware, value: float) -> int | None:
    return None


def _check_notch_frequency(fw: Firmware, value: float) -> int | None:
    if value <= 0.0:
        return ABORT_VALUE_TOO_LOW
    return in_range(0.0, 0.5 / fw.period_s, high_open=True)(fw, value)


def _set(name: str, scale: float = 1.0, compensator: bool = False) -> Apply:
    def apply(fw: Firmware, value: float) -> None:
        setattr(fw, name, value * scale)
        if compensator:
            fw.compensator_changed()

    return apply


def _per_mille(name: str) -> Apply:
    def apply(fw: Firmware, value: float) -> None:
        setattr(fw, name, value * fw.cfg.rated_torque_nm / 1000.0)

    return apply


def _notch_k(i: int) -> Apply:
    def apply(fw: Firmware, value: float) -> None:
        k = list(fw.notch_k)
        k[i] = value
        fw.notch_k = (k[0], k[1], k[2], k[3], k[4])
        fw.compensator_changed()

    return apply


def _feedback(fw: Firmware, value: float) -> None:
    fw.feedback_load = value == 1
    fw.compensator_changed()


def _comp_type(fw: Firmware, value: float) -> None:
    fw.comp_type = int(value)
    fw.compensator_changed()


FIRMWARE_PARAMS: dict[tuple[int, int], ParamSpec] = {
    (0x6071, 0): ParamSpec(_any, _per_mille("target_torque_nm")),
    (0x60B2, 0): ParamSpec(_any, _per_mille("torque_offset_nm")),
    (0x2202, 0): ParamSpec(_any, _per_mille("load_torque_nm")),
    (0x60FF, 0): ParamSpec(_any, _set("target_velocity_rad_s", 1e-3)),
    (0x6072, 0): ParamSpec(_any, _per_mille("max_torque_nm")),
    (0x6080, 0): ParamSpec(in_range(1, 2**32), _set("max_speed_rad_s", 1e-3)),
    (0x2000, 1): ParamSpec(in_range(0.0, 1000.0), _set("kp")),
    (0x2000, 2): ParamSpec(in_range(0.0, 1e6), _set("ki")),
    (0x2100, 0): ParamSpec(in_range(0, 3), _comp_type),
    (0x2101, 1): ParamSpec(in_range(0.0, MAX_FIR_DELAY_S), _set("fir_delay_s", compensator=True)),
    (0x2101, 2): ParamSpec(in_range(-10.0, 10.0), _set("fir_w0", compensator=True)),
    (0x2101, 3): ParamSpec(in_range(-10.0, 10.0), _set("fir_w1", compensator=True)),
    **{(0x2102, i + 1): ParamSpec(in_range(-1e3, 1e3), _notch_k(i)) for i in range(5)},
    (0x2103, 1): ParamSpec(_check_notch_frequency, _set("notch_frequency_hz", compensator=True)),
    (0x2103, 2): ParamSpec(in_range(0.0, 1.0, True), _set("notch_zeta_z", compensator=True)),
    (0x2103, 3): ParamSpec(in_range(0.0, 1.0, True), _set("notch_zeta_p", compensator=True)),
    (0x2200, 0): ParamSpec(in_range(0, 1), _feedback),
}


def decode(data_type: int | None, raw: bytes) -> float:
    """Decode the bytes of a numeric object."""
    assert data_type is not None
    (value,) = struct.unpack(TYPE_FORMATS[data_type], raw)
    return float(value)


def clamp_int(value: float, data_type: int) -> int:
    """Round to the nearest integer of a CANopen integer type, saturating."""
    bits = {0x02: 8, 0x03: 16, 0x04: 32, 0x05: 8, 0x06: 16, 0x07: 32}[data_type]
    signed = data_type in (0x02, 0x03, 0x04)
    low, high = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)
    n = math.floor(value + 0.5)
    return low if n < low else (high if n > high else n)
