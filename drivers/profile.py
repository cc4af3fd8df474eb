"""Drive profiles: logical parameter -> object index, sub-index, data type, scale, range.

A profile is a TOML file (shipped ones in ``drivers/profiles/``). The standard
CiA 301/402 objects every drive link needs are built in
(:data:`STANDARD_PARAMETERS`); a profile adds vendor objects and may override
any key of a standard entry (e.g. the velocity unit of a real drive)::

    [profile]
    name = "my-drive"
    description = "..."

    [loop]                       # what the margin analysis needs
    control_period_s = 125e-6    # a number, or the name of a parameter to read
    current_loop_pole_rad_s = 2000.0
    computation_delay_samples = 0

    [fir]
    realisation = "interpolated" # "whole-rounded" | "whole-truncated" | "interpolated"

    [signals]                    # which parameters an experiment maps into PDOs
    torque_demand = "torque_demand_hr_nm"
    load_speed = "load_speed_rad_s"

    [parameters.speed_kp]
    index = 0x2000
    subindex = 1
    type = "REAL32"              # BOOLEAN I8 I16 I32 U8 U16 U32 REAL32
    unit = "N m s/rad"
    scale = 1.0                  # SI value = raw * scale (* rated torque if relative)
    relative_to = "rated_torque" # optional: raw is per rated torque (0x6076) times scale
    min = 0.0                    # allowed range in SI units (optional)
    max = 50.0
    access = "rw"                # "ro" | "rw"

Values are SI (rad, rad/s, N m, s, Hz) on the host side.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from drivers.errors import ProfileError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
DEFAULT_PROFILE = "generic-cia402"

#: CANopen data type name -> (struct format, canopen data type code).
DATA_TYPES: dict[str, tuple[str, int]] = {
    "BOOLEAN": ("?", 0x1),
    "I8": ("b", 0x2),
    "I16": ("h", 0x3),
    "I32": ("i", 0x4),
    "U8": ("B", 0x5),
    "U16": ("H", 0x6),
    "U32": ("I", 0x7),
    "REAL32": ("f", 0x8),
}
_INT_RANGES: dict[str, tuple[int, int]] = {
    "BOOLEAN": (0, 1),
    "I8": (-(2**7), 2**7 - 1),
    "I16": (-(2**15), 2**15 - 1),
    "I32": (-(2**31), 2**31 - 1),
    "U8": (0, 2**8 - 1),
    "U16": (0, 2**16 - 1),
    "U32": (0, 2**32 - 1),
}
FIR_REALISATIONS = ("whole-rounded", "whole-truncated", "interpolated")
LOOP_KEYS = ("control_period_s", "current_loop_pole_rad_s", "computation_delay_samples")
SIGNAL_KEYS = ("torque_demand", "speed", "position", "load_speed", "load_torque")
_PARAM_KEYS = {
    "index",
    "subindex",
    "type",
    "unit",
    "scale",
    "relative_to",
    "min",
    "max",
    "access",
    "description",
}
_TOP_KEYS = {"profile", "identity", "loop", "fir", "signals", "parameters"}
_IDENTITY_KEYS = ("vendor_id", "product_codes", "device_type")
#: Largest profile file read, bytes.
MAX_PROFILE_BYTES = 1 << 20
#: Accepted magnitude of a parameter's scale (SI units per raw unit).
SCALE_RANGE = (1e-9, 1e9)
#: Accepted numeric [loop] values: key -> (low, high, unit).
LOOP_RANGES: dict[str, tuple[float, float, str]] = {
    "control_period_s": (10e-6, 10e-3, "s"),
    "current_loop_pole_rad_s": (1.0, 1e6, "rad/s"),
    "computation_delay_samples": (0.0, 255.0, "samples"),
}
#: An integer speed object must represent at least +-this, rad/s (about 95 r/min).
MIN_SPEED_FULL_SCALE_RAD_S = 10.0

#: Compensator and loop parameters ``apply`` writes (names every profile uses).
COMPENSATOR_PARAMETERS = (
    "compensator_type",
    "fir_delay_s",
    "fir_w0",
    "fir_w1",
    "notch_k1",
    "notch_k2",
    "notch_k3",
    "notch_k4",
    "notch_k5",
    "notch_frequency_hz",
    "notch_zeta_z",
    "notch_zeta_p",
)


@dataclass(frozen=True)
class Parameter:
    """One logical parameter of a drive and the object that holds it.

    Attributes
    ----------
    name : str
        Logical name (``speed_kp``, ``fir_delay_s``, ...).
    index, subindex : int
        Object dictionary address.
    type : str
        Data type name, a key of :data:`DATA_TYPES`.
    unit : str
        SI unit of the host-side value.
    scale : float
        SI value = raw value * scale (* rated torque in N m if ``relative_to``).
    relative_to : str or None
        ``"rated_torque"`` when the raw value is a fraction of 0x6076.
    min, max : float or None
        Allowed range of the SI value; checked before anything is sent.
    access : str
        ``"ro"`` or ``"rw"``.
    description : str
        One line for ``status`` and error messages.
    """

    name: str
    index: int
    subindex: int
    type: str
    unit: str = ""
    scale: float = 1.0
    relative_to: str | None = None
    min: float | None = None
    max: float | None = None
    access: str = "rw"
    description: str = ""

    @property
    def address(self) -> str:
        """``0xIIII:SS`` for messages."""
        return f"0x{self.index:04X}:{self.subindex:02X}"

    @property
    def size_bits(self) -> int:
        """Size of the raw value in bits (for PDO mapping)."""
        return {"BOOLEAN": 8, "I8": 8, "U8": 8, "I16": 16, "U16": 16}.get(self.type, 32)

    @property
    def writable(self) -> bool:
        """True when the host may write it."""
        return self.access == "rw"

    def factor(self, rated_torque_nm: float | None) -> float:
        """SI units per raw unit (raises if a needed rated torque is unknown)."""
        if self.relative_to is None:
            return self.scale
        if rated_torque_nm is None or rated_torque_nm <= 0.0:
            raise ProfileError(f"{self.name} is relative to the rated torque, which is unknown")
        return self.scale * rated_torque_nm

    def to_raw(self, value: float, rated_torque_nm: float | None = None) -> float | int:
        """Check the range of an SI value and convert it to the raw object value.

        Raises
        ------
        ProfileError
            Read-only parameter, value outside [min, max] or outside the data type.
        """
        if not self.writable:
            raise ProfileError(f"{self.name} ({self.address}) is read-only")
        if not math.isfinite(value):
            raise ProfileError(f"{self.name}: {value} is not a finite number")
        if (self.min is not None and value < self.min) or (
            self.max is not None and value > self.max
        ):
            raise ProfileError(
                f"{self.name} = {value:g} {self.unit} is outside the allowed range "
                f"[{_fmt(self.min)}, {_fmt(self.max)}] {self.unit}".rstrip()
            )
        raw = value / self.factor(rated_torque_nm)
        if self.type == "REAL32":
            return float(raw)
        raw_int = round(raw)
        low, high = _INT_RANGES[self.type]
        if not low <= raw_int <= high:
            raise ProfileError(
                f"{self.name} = {value:g} {self.unit} does not fit {self.type} "
                f"at {self.address} (raw {raw_int})"
            )
        return int(raw_int)

    def from_raw(self, raw: float | int, rated_torque_nm: float | None = None) -> float:
        """Convert a raw object value to its SI value."""
        return float(raw) * self.factor(rated_torque_nm)


def _fmt(value: float | None) -> str:
    return "-inf" if value is None else f"{value:g}"


def _std(
    index: int, sub: int, typ: str, unit: str, scale: float, access: str, desc: str, **kw: Any
) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "index": index,
        "subindex": sub,
        "type": typ,
        "unit": unit,
        "scale": scale,
        "access": access,
        "description": desc,
    }
    entry.update(kw)
    return entry


_RATED = {"relative_to": "rated_torque"}
#: CiA 301/402 objects the drive link relies on, in their standard units.
STANDARD_PARAMETERS: dict[str, dict[str, Any]] = {
    "device_type": _std(0x1000, 0, "U32", "", 1.0, "ro", "device type"),
    "error_register": _std(0x1001, 0, "U8", "", 1.0, "ro", "error register"),
    "cycle_period_s": _std(0x1006, 0, "U32", "s", 1e-6, "rw", "communication cycle period"),
    "store_all": _std(0x1010, 1, "U32", "", 1.0, "rw", "store parameters"),
    "consumer_heartbeat": _std(0x1016, 1, "U32", "", 1.0, "rw", "consumer heartbeat time"),
    "producer_heartbeat_s": _std(0x1017, 0, "U16", "s", 1e-3, "rw", "producer heartbeat time"),
    "vendor_id": _std(0x1018, 1, "U32", "", 1.0, "ro", "vendor id"),
    "product_code": _std(0x1018, 2, "U32", "", 1.0, "ro", "product code"),
    "revision": _std(0x1018, 3, "U32", "", 1.0, "ro", "revision number"),
    "serial_number": _std(0x1018, 4, "U32", "", 1.0, "ro", "serial number"),
    "error_code": _std(0x603F, 0, "U16", "", 1.0, "ro", "last fault code"),
    "controlword": _std(0x6040, 0, "U16", "", 1.0, "rw", "controlword"),
    "statusword": _std(0x6041, 0, "U16", "", 1.0, "ro", "statusword"),
    "modes_of_operation": _std(0x6060, 0, "I8", "", 1.0, "rw", "modes of operation"),
    "modes_display": _std(0x6061, 0, "I8", "", 1.0, "ro", "modes of operation display"),
    "position_rad": _std(0x6064, 0, "I32", "rad", 1e-3, "ro", "position actual value"),
    "speed_rad_s": _std(0x606C, 0, "I32", "rad/s", 1e-3, "ro", "velocity actual value"),
    "target_torque_nm": _std(0x6071, 0, "I16", "N m", 1e-3, "rw", "target torque", **_RATED),
    "max_torque_nm": _std(0x6072, 0, "U16", "N m", 1e-3, "rw", "max torque", min=0.0, **_RATED),
    "torque_demand_nm": _std(0x6074, 0, "I16", "N m", 1e-3, "ro", "torque demand", **_RATED),
    "rated_torque_nm": _std(0x6076, 0, "U32", "N m", 1e-3, "ro", "motor rated torque"),
    "max_speed_rad_s": _std(0x6080, 0, "U32", "rad/s", 1e-3, "rw", "max motor speed", min=0.0),
    "torque_offset_nm": _std(0x60B2, 0, "I16", "N m", 1e-3, "rw", "torque offset", **_RATED),
    "target_velocity_rad_s": _std(0x60FF, 0, "I32", "rad/s", 1e-3, "rw", "target velocity"),
}


@dataclass(frozen=True)
class DriveLoop:
    """What the drive states of its speed loop: the raw values of the profile's ``[loop]``.

    The host's model of the loop, with the feedback side and checked values, is
    :class:`tuner.design.loop.LoopStructure`, built from this by ``from_drive``
    (drivers may not import the tuner).

    Attributes
    ----------
    control_period_s : float
        Speed-loop sample period, s.
    current_loop_pole_rad_s : float
        Double real pole of the current loop, rad/s.
    computation_delay_samples : int
        Delay between sampling and actuation, in control periods.
    fir_realisation : str
        How the drive realises a fractional FIR delay, one of :data:`FIR_REALISATIONS`.
    """

    control_period_s: float
    current_loop_pole_rad_s: float
    computation_delay_samples: int
    fir_realisation: str


@dataclass(frozen=True)
class ProfileIdentity:
    """Which drives a profile is for: the ``[identity]`` table (0x1018:1/2, 0x1000).

    Attributes
    ----------
    vendor_id : int
        CiA vendor id (0x1018:1).
    product_codes : tuple of int
        Product codes (0x1018:2) of the family; empty matches any product of the vendor.
    device_type : int or None
        Device type (0x1000) the drive must report, ``None`` for any.
    """

    vendor_id: int
    product_codes: tuple[int, ...] = ()
    device_type: int | None = None

    def matches(self, vendor_id: int, product_code: int, device_type: int | None) -> bool:
        """True when a drive of this identity is one the profile is for."""
        if vendor_id != self.vendor_id:
            return False
        if self.product_codes and product_code not in self.product_codes:
            return False
        return not (
            self.device_type is not None
            and device_type is not None
            and device_type != self.device_type
        )


@dataclass(frozen=True)
class Profile:
    """A loaded drive profile.

    Attributes
    ----------
    name, description : str
        From ``[profile]``.
    path : pathlib.Path or None
        File it was loaded from.
    parameters : dict of str to Parameter
        Logical name -> object.
    loop : dict of str to float or str
        ``[loop]`` values: a number, or the name of a parameter to read from the drive.
    fir_realisation : str
        One of :data:`FIR_REALISATIONS`.
    signals : dict of str to str
        Experiment signal role -> parameter name (see :data:`SIGNAL_KEYS`).
    identity : ProfileIdentity or None
        The drives the profile is for (``[identity]``), ``None`` for any.
    """

    name: str
    description: str
    path: Path | None
    parameters: dict[str, Parameter]
    loop: dict[str, float | str]
    fir_realisation: str
    signals: dict[str, str] = field(default_factory=dict)
    identity: ProfileIdentity | None = None

    def has(self, name: str) -> bool:
        """True when the profile maps ``name`` to an object."""
        return name in self.parameters

    def parameter(self, name: str) -> Parameter:
        """Return the object of a logical parameter.

        Raises
        ------
        ProfileError
            The profile has no such parameter (the message names it and the profile).
        """
        try:
            return self.parameters[name]
        except KeyError:
            raise ProfileError(
                f"profile {self.name!r} has no object for {name!r}; add "
                f"[parameters.{name}] to the profile to use it"
            ) from None

    def require(self, names: Iterable[str]) -> list[Parameter]:
        """Return the objects of ``names``, or raise one error naming every missing one."""
        wanted = list(names)
        missing = [n for n in wanted if n not in self.parameters]
        if missing:
            raise ProfileError(
                f"profile {self.name!r} lacks the objects for {', '.join(missing)} "
                f"(add them under [parameters.NAME] in a profile of your drive)"
            )
        return [self.parameters[n] for n in wanted]

    def with_parameter(self, parameter: Parameter) -> Profile:
        """A copy with one parameter added or replaced."""
        params = dict(self.parameters)
        params[parameter.name] = parameter
        return replace(self, parameters=params)


def shipped_profiles() -> list[str]:
    """Names of the profiles shipped in ``drivers/profiles``."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def match_profile(vendor_id: int, product_code: int, device_type: int | None) -> str | None:
    """The shipped profile whose ``[identity]`` names this drive, or ``None``.

    Parameters
    ----------
    vendor_id, product_code : int
        The drive's 0x1018:1 and 0x1018:2.
    device_type : int or None
        The drive's 0x1000 (``None``: not read).
    """
    for name in shipped_profiles():
        try:
            ident = load_profile(name).identity
        except ProfileError:
            continue
        if ident is not None and ident.matches(vendor_id, product_code, device_type):
            return name
    return None


def load_profile(name_or_path: str | Path | None) -> Profile:
    """Load a shipped profile by name or a user's profile file.

    Parameters
    ----------
    name_or_path : str, pathlib.Path or None
        Shipped name (``virtual``, ``generic-cia402``), a path to a TOML file,
        or ``None`` for :data:`DEFAULT_PROFILE`.

    Raises
    ------
    ProfileError
        Unknown name, unreadable file or a schema error (names file, key, problem).
    """
    if name_or_path is None:
        name_or_path = DEFAULT_PROFILE
    text = str(name_or_path)
    path = Path(text)
    if not (text.endswith(".toml") or path.exists()):
        shipped = PROFILE_DIR / f"{text}.toml"
        if not shipped.exists():
            raise ProfileError(
                f"no profile {text!r}: give a TOML file or one of {', '.join(shipped_profiles())}"
            )
        path = shipped
    try:
        with path.open("rb") as file:
            raw = file.read(MAX_PROFILE_BYTES + 1)
    except OSError as exc:
        raise ProfileError(f"cannot read profile {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_PROFILE_BYTES:
        raise ProfileError(f"{path}: larger than {MAX_PROFILE_BYTES} bytes, not a profile")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ProfileError(f"{path}: nested too deeply") from None
    return parse_profile(data, path)


def parse_profile(data: Mapping[str, Any], path: Path | None = None) -> Profile:
    """Build a :class:`Profile` from parsed TOML, checking the schema."""
    where = str(path) if path is not None else "<profile>"

    def fail(key: str, problem: str) -> ProfileError:
        return ProfileError(f"{where}: {key}: {problem}")

    for key in data:
        if key not in _TOP_KEYS:
            raise fail(key, f"unknown section (expected one of {', '.join(sorted(_TOP_KEYS))})")
    head = _table(data, "profile", fail)
    name = head.get("name", path.stem if path else "profile")
    if not isinstance(name, str) or not name:
        raise fail("profile.name", "must be a non-empty string")
    description = head.get("description", "")
    if not isinstance(description, str):
        raise fail("profile.description", "must be a string")
    for key in head:
        if key not in ("name", "description"):
            raise fail(f"profile.{key}", "unknown key")

    params: dict[str, Parameter] = {}
    merged: dict[str, dict[str, Any]] = {k: dict(v) for k, v in STANDARD_PARAMETERS.items()}
    for pname, entry in _table(data, "parameters", fail).items():
        key = f"parameters.{pname}"
        if not isinstance(entry, dict):
            raise fail(key, "must be a table")
        for k in entry:
            if k not in _PARAM_KEYS:
                raise fail(f"{key}.{k}", f"unknown key (allowed: {', '.join(sorted(_PARAM_KEYS))})")
        base = merged.get(pname, {})
        merged[pname] = {**base, **entry}
    for pname, entry in merged.items():
        params[pname] = _parameter(pname, entry, fail)
    owner: dict[tuple[int, int], str] = {}
    for pname, param in params.items():
        other = owner.setdefault((param.index, param.subindex), pname)
        if other != pname:
            # One object cannot hold two settings: apply would write one into the other.
            raise fail(
                f"parameters.{pname}",
                f"maps object {param.address}, which parameters.{other} maps already "
                "(each object may hold one parameter)",
            )

    loop: dict[str, float | str] = {}
    for k, v in _table(data, "loop", fail).items():
        if k not in LOOP_KEYS:
            raise fail(f"loop.{k}", f"unknown key (allowed: {', '.join(LOOP_KEYS)})")
        if isinstance(v, str):
            if v not in params:
                raise fail(f"loop.{k}", f"names parameter {v!r}, which the profile does not define")
        elif not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0:
            raise fail(f"loop.{k}", "must be a non-negative number or a parameter name")
        else:
            low, high, unit = LOOP_RANGES[k]
            if not (math.isfinite(v) and low <= v <= high):
                raise fail(
                    f"loop.{k}", f"{v!r} is outside the accepted range {low:g}..{high:g} {unit}"
                )
        loop[k] = v if isinstance(v, str) else float(v)

    fir = _table(data, "fir", fail)
    realisation = fir.get("realisation", "whole-rounded")
    if realisation not in FIR_REALISATIONS:
        raise fail("fir.realisation", f"must be one of {', '.join(FIR_REALISATIONS)}")
    for k in fir:
        if k != "realisation":
            raise fail(f"fir.{k}", "unknown key")

    signals: dict[str, str] = {"speed": "speed_rad_s", "torque_demand": "torque_demand_nm"}
    for k, v in _table(data, "signals", fail).items():
        if k not in SIGNAL_KEYS:
            raise fail(f"signals.{k}", f"unknown signal (allowed: {', '.join(SIGNAL_KEYS)})")
        if not isinstance(v, str) or v not in params:
            raise fail(f"signals.{k}", f"must name a parameter of the profile, got {v!r}")
        signals[k] = v
    identity = _identity(data, fail)
    return Profile(name, description, path, params, loop, realisation, signals, identity)


def _identity(data: Mapping[str, Any], fail: Any) -> ProfileIdentity | None:
    if "identity" not in data:
        return None
    table = _table(data, "identity", fail)
    for k in table:
        if k not in _IDENTITY_KEYS:
            raise fail(f"identity.{k}", f"unknown key (allowed: {', '.join(_IDENTITY_KEYS)})")

    def u32(key: str, value: Any) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**32:
            raise fail(f"identity.{key}", "must be an integer 0..0xFFFFFFFF")
        return value

    if "vendor_id" not in table:
        raise fail("identity.vendor_id", "missing")
    codes = table.get("product_codes", [])
    if not isinstance(codes, list):
        raise fail("identity.product_codes", "must be a list of integers")
    device_type = table.get("device_type")
    return ProfileIdentity(
        vendor_id=u32("vendor_id", table["vendor_id"]),
        product_codes=tuple(u32("product_codes", c) for c in codes),
        device_type=None if device_type is None else u32("device_type", device_type),
    )


def _table(data: Mapping[str, Any], key: str, fail: Any) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise fail(key, "must be a table")
    return value


def _parameter(name: str, entry: Mapping[str, Any], fail: Any) -> Parameter:
    key = f"parameters.{name}"
    for required in ("index", "type"):
        if required not in entry:
            raise fail(f"{key}.{required}", "missing")
    index, sub = entry["index"], entry.get("subindex", 0)
    if not isinstance(index, int) or not 0x1000 <= index <= 0xFFFF:
        raise fail(f"{key}.index", "must be an integer 0x1000..0xFFFF")
    if not isinstance(sub, int) or not 0 <= sub <= 0xFF:
        raise fail(f"{key}.subindex", "must be an integer 0..255")
    typ = entry["type"]
    if typ not in DATA_TYPES:
        raise fail(f"{key}.type", f"must be one of {', '.join(DATA_TYPES)}, got {typ!r}")
    scale = entry.get("scale", 1.0)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or scale == 0:
        raise fail(f"{key}.scale", "must be a non-zero number")
    low, high = SCALE_RANGE
    if not (math.isfinite(scale) and low <= abs(scale) <= high):
        raise fail(f"{key}.scale", f"{scale!r} is outside the accepted magnitude {low:g}..{high:g}")
    if entry.get("unit") == "rad/s" and entry["type"] in _INT_RANGES and entry["type"] != "BOOLEAN":
        full_scale = abs(scale) * _INT_RANGES[entry["type"]][1]
        if full_scale < MIN_SPEED_FULL_SCALE_RAD_S:
            raise fail(
                f"{key}.scale",
                f"{scale!r} rad/s per unit in {entry['type']} reaches only {full_scale:.3g} rad/s "
                f"(at least {MIN_SPEED_FULL_SCALE_RAD_S:g} rad/s needed): is the unit right?",
            )
    relative = entry.get("relative_to")
    if relative not in (None, "rated_torque"):
        raise fail(f"{key}.relative_to", "must be 'rated_torque' if given")
    bounds: list[float | None] = []
    for b in ("min", "max"):
        v = entry.get(b)
        if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
            raise fail(f"{key}.{b}", "must be a number")
        if v is not None and not math.isfinite(v):
            raise fail(f"{key}.{b}", f"must be finite, got {v!r} (leave it out for no bound)")
        bounds.append(None if v is None else float(v))
    if bounds[0] is not None and bounds[1] is not None and bounds[0] > bounds[1]:
        raise fail(key, "min is greater than max")
    access = entry.get("access", "rw")
    if access not in ("ro", "rw"):
        raise fail(f"{key}.access", "must be 'ro' or 'rw'")
    for text_key in ("unit", "description"):
        if not isinstance(entry.get(text_key, ""), str):
            raise fail(f"{key}.{text_key}", "must be a string")
    return Parameter(
        name=name,
        index=index,
        subindex=sub,
        type=typ,
        unit=entry.get("unit", ""),
        scale=float(scale),
        relative_to=relative,
        min=bounds[0],
        max=bounds[1],
        access=access,
        description=entry.get("description", ""),
    )
