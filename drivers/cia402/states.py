"""The CiA 402 device profile's vocabulary: states, controlwords, modes, identity, faults.

One home for the standard's constants: the host's drive link
(:mod:`drivers.cia402.drive`, :mod:`drivers.cia402.experiment`) and the virtual
drive (:mod:`drivers.virtual.state`) both use these.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

MODES = {"velocity": 9, "torque": 10}
MODE_NAMES = {9: "cyclic synchronous velocity", 10: "cyclic synchronous torque"}

# CiA 402 statusword decoding: (mask, value, state), checked in order.
_STATES: tuple[tuple[int, int, str], ...] = (
    (0x4F, 0x00, "NOT READY TO SWITCH ON"),
    (0x4F, 0x40, "SWITCH ON DISABLED"),
    (0x6F, 0x21, "READY TO SWITCH ON"),
    (0x6F, 0x23, "SWITCHED ON"),
    (0x6F, 0x27, "OPERATION ENABLED"),
    (0x6F, 0x07, "QUICK STOP ACTIVE"),
    (0x4F, 0x0F, "FAULT REACTION ACTIVE"),
    (0x4F, 0x08, "FAULT"),
)
#: States in which the drive applies no torque (what a stop must end in).
POWERLESS_STATES = frozenset(
    {"NOT READY TO SWITCH ON", "SWITCH ON DISABLED", "READY TO SWITCH ON", "FAULT"}
)
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080


def state_from_statusword(statusword: int) -> str:
    """Name of the CiA 402 state a statusword reports (e.g. ``"OPERATION ENABLED"``)."""
    for mask, value, name in _STATES:
        if statusword & mask == value:
            return name
    return "UNKNOWN"


@dataclass(frozen=True)
class Identity:
    """Who the drive is (0x1018 and 0x1000); ``None`` where the drive lacks a sub-index."""

    vendor_id: int | None
    product_code: int | None
    revision: int | None
    serial_number: int | None
    device_type: int

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return asdict(self)


@dataclass(frozen=True)
class Fault:
    """One emergency message from the drive.

    Attributes
    ----------
    code : int
        EMCY error code (0 = fault cleared).
    register : int
        Error register (0x1001) sent with it.
    text : str
        ``0xXXXX (meaning)`` plus any text the drive put into the data bytes.
    timestamp : float
        Reception time, s (bus clock).
    """

    code: int
    register: int
    text: str
    timestamp: float

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return asdict(self)


#: Statusword bits used beyond the state decoding.
SW_FAULT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
SW_INTERNAL_LIMIT = 0x0800
SW_FOLLOWING = 0x1000  # CSV/CST: the drive follows the target value
