"""CiA 301 SDO abort codes and CiA 402 emergency codes, as text a user can act on."""

from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError

#: Our clearer texts where canopen's are terse or name the wrong thing; codes canopen
#: lacks would go here too (it has every CiA 301 v4.2 code this table once held).
_SDO_ABORT_OVERRIDES: dict[int, str] = {
    0x05040000: "SDO protocol timed out",
    0x06020000: "object does not exist in the object dictionary",
    0x06090011: "sub-index does not exist",  # the standard's spelling, as in our messages
    0x06090030: "invalid value for parameter (download only)",
    0x060A0023: "resource not available: SDO connection",
}

#: CiA 301 (v4.2, section 7.2.4.3.17) SDO abort codes and their meaning: canopen's
#: table (:attr:`canopen.sdo.exceptions.SdoAbortedError.CODES`), first letter lower-cased
#: to read inside a sentence, with :data:`_SDO_ABORT_OVERRIDES` on top.
SDO_ABORT_CODES: dict[int, str] = {
    **{code: text[:1].lower() + text[1:] for code, text in SdoAbortedError.CODES.items()},
    **_SDO_ABORT_OVERRIDES,
}


def sdo_abort_text(code: int) -> str:
    """Return ``0xXXXXXXXX (meaning)`` for a CiA 301 SDO abort code."""
    meaning = SDO_ABORT_CODES.get(code, "not a CiA 301 abort code (vendor specific?)")
    return f"0x{code:08X} ({meaning})"


#: CiA 402 / CiA 301 emergency error codes most relevant to a servo axis.
EMCY_CODES: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit / earth leakage",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature device",
    0x5530: "data storage (non-volatile memory) error",
    0x6100: "internal software error",
    0x7300: "sensor error",
    0x7310: "speed sensor (tachometer) error",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8311: "excess torque",
    0x8400: "velocity speed controller: speed deviation or overspeed",
    0x8500: "position controller: following error",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "device specific",
}

_EMCY_CLASSES: tuple[tuple[int, int, str], ...] = (
    (0x2000, 0xF000, "current"),
    (0x3000, 0xF000, "voltage"),
    (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"),
    (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"),
    (0x8000, 0xF000, "monitoring"),
    (0x9000, 0xFF00, "external error"),
    (0xF000, 0xFF00, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)


def emcy_text(code: int) -> str:
    """Return ``0xXXXX (meaning)`` for an emergency error code."""
    meaning = EMCY_CODES.get(code)
    if meaning is None:
        meaning = next((text for base, mask, text in _EMCY_CLASSES if code & mask == base), "")
        meaning = meaning or "unknown"
    return f"0x{code:04X} ({meaning})"
