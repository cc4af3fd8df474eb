"""CiA 301 SDO abort codes and CiA 402 emergency codes, as text a user can act on."""

from __future__ import annotations

#: CiA 301 (v4.2, section 7.2.4.3.17) SDO abort codes and their meaning.
SDO_ABORT_CODES: dict[int, str] = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "client/server command specifier not valid or unknown",
    0x05040002: "invalid block size",
    0x05040003: "invalid sequence number",
    0x05040004: "CRC error",
    0x05040005: "out of memory",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write only object",
    0x06010002: "attempt to write a read only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed PDO length",
    0x06040043: "general parameter incompatibility reason",
    0x06040047: "general internal incompatibility in the device",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06070012: "data type does not match, length of service parameter too high",
    0x06070013: "data type does not match, length of service parameter too low",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter (download only)",
    0x06090031: "value of parameter written too high (download only)",
    0x06090032: "value of parameter written too low (download only)",
    0x06090036: "maximum value is less than minimum value",
    0x060A0023: "resource not available: SDO connection",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred or stored to the application because of local control",
    0x08000022: (
        "data cannot be transferred or stored to the application because of the present "
        "device state"
    ),
    0x08000023: "object dictionary dynamic generation fails or no object dictionary is present",
    0x08000024: "no data available",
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
