"""Reading a drive's object dictionary file: CiA 306 EDS/DCF or an Ingenia XDF (XML).

Only what a profile skeleton needs: the identity the file states and every
object (index, sub-index, name, data type, access, unit, default).
"""

from __future__ import annotations

import configparser
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from drivers.errors import ProfileError

#: CiA 301 data type code -> profile type name (the types a profile can map).
EDS_TYPES = {0x1: "BOOLEAN", 0x2: "I8", 0x3: "I16", 0x4: "I32", 0x5: "U8", 0x6: "U16"}
EDS_TYPES |= {0x7: "U32", 0x8: "REAL32"}
#: Ingenia XDF ``dtype`` -> profile type name.
XDF_TYPES = {"s8": "I8", "s16": "I16", "s32": "I32", "u8": "U8", "u16": "U16", "u32": "U32"}
XDF_TYPES |= {"float": "REAL32", "bool": "BOOLEAN"}
#: Largest file read, bytes (the Ingenia XDF is about 1 MB).
MAX_FILE_BYTES = 32 << 20


@dataclass(frozen=True)
class OdEntry:
    """One object (or sub-object) of the file.

    Attributes
    ----------
    index, subindex : int
        Address.
    name : str
        Its name (``Record / Sub`` for a sub-object), with the XDF register id.
    type : str or None
        Profile type name, ``None`` for a type a profile cannot map (strings, 64 bit).
    raw_type : str
        The file's own type (``0x0007``, ``u32``), for comments.
    access : str
        ``"ro"``, ``"rw"`` or ``"wo"``.
    unit : str
        The unit the file states ("" if none).
    default : str
        The default value as written in the file ("" if none).
    """

    index: int
    subindex: int
    name: str
    type: str | None
    raw_type: str
    access: str
    unit: str = ""
    default: str = ""

    @property
    def address(self) -> str:
        """``0xIIII:SS``."""
        return f"0x{self.index:04X}:{self.subindex:02X}"


@dataclass(frozen=True)
class DeviceDescription:
    """What a device description file says about the drive.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    product_name, vendor_name : str
        As the file names them ("" if not).
    vendor_id, product_code, revision, device_type : int or None
        0x1018:1..3 and 0x1000 as the file states them (``None`` where it does not).
    objects : tuple of OdEntry
        Every object, by address.
    """

    path: Path
    product_name: str
    vendor_name: str
    vendor_id: int | None
    product_code: int | None
    revision: int | None
    device_type: int | None
    objects: tuple[OdEntry, ...]

    def find(self, index: int, subindex: int = 0) -> OdEntry | None:
        """The object at an address, ``None`` if the file lacks it."""
        for entry in self.objects:
            if (entry.index, entry.subindex) == (index, subindex):
                return entry
        return None


def _int(text: str | int | None) -> int | None:
    if text is None or isinstance(text, int):
        return text
    text = text.strip()
    if not text or "$" in text:  # $NODEID+... is no fixed value
        return None
    try:
        return int(text, 0) if text.lower().startswith("0x") else int(text)
    except ValueError:
        return None


def _access(text: str) -> str:
    text = text.lower()
    if text in ("ro", "r", "const"):
        return "ro"
    if text in ("wo", "w"):
        return "wo"
    return "rw"


def read_device_description(path: str | Path) -> DeviceDescription:
    """Read an EDS/DCF (CiA 306, through canopen) or an Ingenia XDF (XML) file.

    Raises
    ------
    ProfileError
        Unreadable file, an unknown suffix or content that is not such a file.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ProfileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if size > MAX_FILE_BYTES:
        raise ProfileError(f"{path}: larger than {MAX_FILE_BYTES} bytes")
    suffix = path.suffix.lower()
    if suffix in (".eds", ".dcf"):
        desc = _read_eds(path)
    elif suffix in (".xdf", ".xml"):
        desc = _read_xdf(path)
    else:
        raise ProfileError(f"{path}: expected an .eds, .dcf or .xdf file")
    if not desc.objects:
        raise ProfileError(f"{path}: holds no objects, not a drive's object dictionary")
    return desc


def _read_eds(path: Path) -> DeviceDescription:
    from canopen.objectdictionary import ODArray, ODRecord, ODVariable, import_od

    try:
        od = import_od(str(path))
    except (configparser.Error, UnicodeDecodeError, ValueError, KeyError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ProfileError(f"{path}: not a readable EDS file ({reason})") from None
    except OSError as exc:
        raise ProfileError(f"cannot read {path}: {exc.strerror or exc}") from None
    entries: list[OdEntry] = []
    for obj in od.values():
        if isinstance(obj, ODVariable):
            variables = [(obj, obj.name)]
        elif isinstance(obj, (ODRecord, ODArray)):
            variables = [(v, f"{obj.name} / {v.name}") for v in obj.values()]
        else:  # pragma: no cover - canopen has no other kind
            continue
        for var, name in variables:
            code = var.data_type
            entries.append(
                OdEntry(
                    index=var.index,
                    subindex=var.subindex,
                    name=name,
                    type=EDS_TYPES.get(code) if code is not None else None,
                    raw_type=f"0x{code:04X}" if code is not None else "?",
                    access=_access(var.access_type or "rw"),
                    unit=var.unit or "",
                    default="" if var.default is None else str(var.default),
                )
            )
    info = od.device_information
    device = od.get(0x1000)
    device_type = None
    if isinstance(device, ODVariable):
        device_type = device.default if isinstance(device.default, int) else None
    return DeviceDescription(
        path=path,
        product_name=str(info.product_name or ""),
        vendor_name=str(info.vendor_name or ""),
        vendor_id=_int(info.vendor_number),
        product_code=_int(info.product_number),
        revision=_int(info.revision_number),
        device_type=device_type,
        objects=tuple(sorted(entries, key=lambda e: (e.index, e.subindex))),
    )


def _read_xdf(path: Path) -> DeviceDescription:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ProfileError(f"{path}: not valid XML ({exc})") from None
    except OSError as exc:
        raise ProfileError(f"cannot read {path}: {exc.strerror or exc}") from None
    device = root.find("./Body/Device")
    if root.tag != "IngeniaDictionary" or device is None:
        raise ProfileError(f"{path}: not an Ingenia dictionary (no IngeniaDictionary/Body/Device)")
    entries: dict[tuple[int, int], OdEntry] = {}
    for reg in device.iter("Register"):
        address = _int(reg.get("address"))
        if address is None:
            continue
        # A CANopen XDF register address is 0xIIIISS: index and sub-index.
        index, sub = address >> 8, address & 0xFF
        label = reg.findtext("./Labels/Label") or ""
        ident = reg.get("id", "")
        dtype = reg.get("dtype", "")
        units = reg.get("units", "")
        entries.setdefault(
            (index, sub),
            OdEntry(
                index=index,
                subindex=sub,
                name=f"{label} ({ident})" if label else ident,
                type=XDF_TYPES.get(dtype),
                raw_type=dtype,
                access=_access(reg.get("access", "rw")),
                unit="" if units in ("-", "none") else units,
                default=reg.get("default", ""),
            ),
        )
    return DeviceDescription(
        path=path,
        product_name=device.get("PartNumber", "") or device.get("name", ""),
        vendor_name="",
        # The XDF states no vendor id (0x1018:1 is read from the drive).
        vendor_id=None,
        product_code=_int(device.get("ProductCode")),
        revision=_int(device.get("RevisionNumber")),
        device_type=None,
        objects=tuple(sorted(entries.values(), key=lambda e: (e.index, e.subindex))),
    )
