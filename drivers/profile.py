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
    relative_to = "rated_torque" # optional: raw is per rated torque (0x6076) times scale,
                                 # or "torque_constant": raw is a current, SI = raw*scale*Kt
    min = 0.0                    # allowed range in SI units (optional)
    max = 50.0
    access = "rw"                # "ro" | "rw"

Real drives add (see the shipped ``ingenia-everest``, ``maxon-epos4``, ``nanotec-c5e``)::

    [identity]                   # how connect picks the profile (0x1018:01/02, 0x1000)
    vendor_id = 0x29C
    product_codes = [0x2C32001]
    device_type = 0x00020192     # optional

    [motor]                      # Kt for gains in current units (relative_to = "torque_constant")
    torque_constant_nm_per_a = 0.1          # a number, a parameter name, or
    # torque_constant_nm_per_a = { torque = "rated_torque_param", current = "rated_current_param" }

    # torque_base = "rated_current"  # per-mille torques relative to 0x6075 * Kt (no 0x6076)

    [speed_loop]
    integral = "gain"            # speed_ki is an object in N m/rad; "time": the integrator time
                                 # speed_integral_time_s (Ki = Kp / Ti); "rate": the integral
                                 # rate speed_integral_rate_hz in 1/s (Ki = Kp * rate)

    [torque_filter]              # the drive's torque-reference filter (see TorqueFilter)
    kind = "biquad"

A ``[loop]`` entry that names a parameter in Hz is a rate: its period is read.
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
from drivers.filters import BIQUAD_TYPES, biquad_coefficients

__all__ = [
    "BIQUAD_TYPES",
    "DEFAULT_PROFILE",
    "DriveLoop",
    "Parameter",
    "Profile",
    "ProfileIdentity",
    "TorqueFilter",
    "TorqueFilterStage",
    "biquad_coefficients",
    "load_profile",
    "match_profile",
    "parse_profile",
    "shipped_profiles",
]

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
_TOP_KEYS = {
    "profile",
    "identity",
    "loop",
    "fir",
    "signals",
    "parameters",
    "motor",
    "speed_loop",
    "torque_filter",
}
RELATIVE_TO = ("rated_torque", "torque_constant")
#: How a profile states the speed loop's integral action -> the object that holds it.
SPEED_INTEGRAL_FORMS: dict[str, str] = {
    "gain": "speed_ki",
    "time": "speed_integral_time_s",
    "rate": "speed_integral_rate_hz",
}
TORQUE_FILTER_KINDS = ("biquad", "fir-notch")
#: What the per-mille torque objects (0x6071, 0x6072, 0x6074, 0x60B2) are relative to:
#: the rated torque 0x6076, or (drives without it) the rated current 0x6075 times Kt.
TORQUE_BASES = ("rated_torque", "rated_current")
_FILTER_KEYS = {"kind", "formula", "rate_hz", "frequency_resolution_hz", "q_resolution", "stages"}
_STAGE_KEYS = {"type", "frequency_hz", "q", "gain_db", "type_codes"}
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

    def factor(
        self, rated_torque_nm: float | None, torque_constant_nm_per_a: float | None = None
    ) -> float:
        """SI units per raw unit (raises if a needed rated torque or torque constant is unknown).

        Parameters
        ----------
        rated_torque_nm : float or None
            Motor rated torque, N m (for ``relative_to = "rated_torque"``).
        torque_constant_nm_per_a : float or None
            Motor torque constant, N m/A (for ``relative_to = "torque_constant"``).
        """
        if self.relative_to is None:
            return self.scale
        if self.relative_to == "torque_constant":
            if torque_constant_nm_per_a is None or not torque_constant_nm_per_a > 0.0:
                raise ProfileError(
                    f"{self.name} is a current-based gain and the motor torque constant is "
                    "unknown (set it in the drive, or [motor] torque_constant_nm_per_a)"
                )
            return self.scale * torque_constant_nm_per_a
        if rated_torque_nm is None or rated_torque_nm <= 0.0:
            raise ProfileError(f"{self.name} is relative to the rated torque, which is unknown")
        return self.scale * rated_torque_nm

    def to_raw(
        self,
        value: float,
        rated_torque_nm: float | None = None,
        torque_constant_nm_per_a: float | None = None,
    ) -> float | int:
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
        raw = value / self.factor(rated_torque_nm, torque_constant_nm_per_a)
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

    def from_raw(
        self,
        raw: float | int,
        rated_torque_nm: float | None = None,
        torque_constant_nm_per_a: float | None = None,
    ) -> float:
        """Convert a raw object value to its SI value."""
        return float(raw) * self.factor(rated_torque_nm, torque_constant_nm_per_a)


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
    """Which drives a profile is for (matched against 0x1018:01/02 and 0x1000).

    Attributes
    ----------
    vendor_id : int
        CiA vendor id (0x1018:01).
    product_codes : tuple of int
        Product codes (0x1018:02) of the family.
    device_type : int or None
        Device type (0x1000) when the profile requires one.
    """

    vendor_id: int
    product_codes: tuple[int, ...]
    device_type: int | None = None

    def matches(self, vendor_id: int, product_code: int, device_type: int | None) -> bool:
        """True when a drive with this identity is one of the profile's."""
        if vendor_id != self.vendor_id or product_code not in self.product_codes:
            return False
        return self.device_type is None or device_type is None or device_type == self.device_type


@dataclass(frozen=True)
class TorqueFilterStage:
    """One biquad of a drive's torque-reference filter: the profile parameters that set it.

    Attributes
    ----------
    type, frequency_hz, q, gain_db : str
        Parameter names of the stage's type (enumeration), frequency (Hz), Q and gain (dB).
    type_codes : dict of str to int
        Biquad type name (:data:`drivers.filters.BIQUAD_TYPES`) -> the drive's code.
    """

    type: str
    frequency_hz: str
    q: str
    gain_db: str
    type_codes: dict[str, int]

    def type_name(self, code: int) -> str | None:
        """Biquad type name of a drive code (``None``: a code the profile does not know)."""
        for name, value in self.type_codes.items():
            if value == code:
                return name
        return None


@dataclass(frozen=True)
class TorqueFilter:
    """What a drive offers as a filter on its torque (current) reference.

    Attributes
    ----------
    kind : str
        ``"biquad"`` (parametric stages) or ``"fir-notch"`` (the virtual drive's FIR / notch).
    formula : str
        Whether the filter maths is the vendor's documented one or an assumed standard.
    rate_hz : float or str
        Rate the filter runs at, Hz, or the parameter that holds it.
    frequency_resolution_hz : float or None
        Step of the frequency object, Hz (``None``: continuous).
    q_resolution : float or None
        Step of the Q object (``None``: a float object).
    stages : tuple of TorqueFilterStage
        The biquads in series (empty for ``fir-notch``).
    """

    kind: str
    formula: str
    rate_hz: float | str | None
    frequency_resolution_hz: float | None
    q_resolution: float | None
    stages: tuple[TorqueFilterStage, ...]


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
        The drives it is for (``None``: picked only by name).
    torque_filter : TorqueFilter or None
        The drive's torque-reference filter (``None``: it has none).
    torque_constant : float, str, tuple of (str, str) or None
        Motor torque constant: N m/A, a parameter name (N m/A), or the parameter names
        of (rated torque N m, rated current A) whose ratio it is.
    speed_integral : str
        How the integral action is stated, a key of :data:`SPEED_INTEGRAL_FORMS`.
    torque_base : str
        One of :data:`TORQUE_BASES`: the base of the per-mille torque objects.
    """

    name: str
    description: str
    path: Path | None
    parameters: dict[str, Parameter]
    loop: dict[str, float | str]
    fir_realisation: str
    signals: dict[str, str] = field(default_factory=dict)
    identity: ProfileIdentity | None = None
    torque_filter: TorqueFilter | None = None
    torque_constant: float | str | tuple[str, str] | None = None
    speed_integral: str = "gain"
    torque_base: str = "rated_torque"

    def has(self, name: str) -> bool:
        """True when the profile maps ``name`` to an object (``speed_ki`` also when derived)."""
        if name == "speed_ki" and self.speed_integral != "gain":
            return SPEED_INTEGRAL_FORMS[self.speed_integral] in self.parameters
        return name in self.parameters

    @property
    def has_speed_gains(self) -> bool:
        """True when the drive's speed-loop gains are readable and writable through objects."""
        return self.has("speed_kp") and self.has("speed_ki")

    @property
    def speed_gain_objects(self) -> tuple[str, str]:
        """The parameters that hold Kp and the integral action (``speed_ki`` or Ti or rate)."""
        return "speed_kp", SPEED_INTEGRAL_FORMS[self.speed_integral]

    def speed_gains_from_raw(
        self,
        raw: Mapping[str, float | int],
        *,
        rated_torque_nm: float | None = None,
        torque_constant_nm_per_a: float | None = None,
    ) -> tuple[float, float]:
        """SI speed-loop gains from the raw values of :attr:`speed_gain_objects`.

        Returns
        -------
        kp : float
            Proportional gain, N m s/rad.
        ki : float
            Integral gain, N m/rad (``Kp / Ti`` or ``Kp * rate`` where the drive says so).

        Raises
        ------
        ProfileError
            A constant the conversion needs is unknown, or an integrator time of 0.
        """
        kp_name, i_name = self.speed_gain_objects
        ctx = (rated_torque_nm, torque_constant_nm_per_a)
        kp = self.parameter(kp_name).from_raw(raw[kp_name], *ctx)
        integral = self.parameter(i_name).from_raw(raw[i_name], *ctx)
        if self.speed_integral == "gain":
            return kp, integral
        if self.speed_integral == "rate":
            return kp, kp * integral
        if integral <= 0.0:  # Ti = 0 switches the integrator off on such drives
            return kp, 0.0
        return kp, kp / integral

    def speed_gains_to_raw(
        self,
        kp: float,
        ki: float,
        *,
        rated_torque_nm: float | None = None,
        torque_constant_nm_per_a: float | None = None,
    ) -> dict[str, float | int]:
        """Raw values of :attr:`speed_gain_objects` for SI gains (range-checked).

        Parameters
        ----------
        kp : float
            Proportional gain, N m s/rad (> 0 where the integral is a time or rate).
        ki : float
            Integral gain, N m/rad.

        Raises
        ------
        ProfileError
            Out of range, unknown constants, or a gain pair the drive's form cannot hold.
        """
        kp_name, i_name = self.speed_gain_objects
        ctx = (rated_torque_nm, torque_constant_nm_per_a)
        if self.speed_integral == "gain":
            integral = ki
        elif kp <= 0.0:
            raise ProfileError(
                f"profile {self.name!r} states the integral action relative to Kp: "
                f"Kp must be positive, got {kp:g} N m s/rad"
            )
        elif self.speed_integral == "rate":
            integral = ki / kp
        else:
            if ki <= 0.0:
                raise ProfileError(
                    f"profile {self.name!r} holds an integrator time: Ki must be positive, "
                    f"got {ki:g} N m/rad"
                )
            integral = kp / ki
        return {
            kp_name: self.parameter(kp_name).to_raw(kp, *ctx),
            i_name: self.parameter(i_name).to_raw(integral, *ctx),
        }

    def object_of(self, name: str) -> Parameter:
        """The object that holds logical parameter ``name``: a derived ``speed_ki``'s is the
        integrator time or rate object (see :attr:`speed_gain_objects`)."""
        if name == "speed_ki" and self.speed_integral != "gain":
            return self.parameter(SPEED_INTEGRAL_FORMS[self.speed_integral])
        return self.parameter(name)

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
        missing = [n for n in wanted if n not in self.parameters and not self.has(n)]
        if missing:
            raise ProfileError(
                f"profile {self.name!r} lacks the objects for {', '.join(missing)} "
                f"(add them under [parameters.NAME] in a profile of your drive)"
            )
        return [self.parameters[n] for n in wanted if n in self.parameters]

    def with_parameter(self, parameter: Parameter) -> Profile:
        """A copy with one parameter added or replaced."""
        params = dict(self.parameters)
        params[parameter.name] = parameter
        return replace(self, parameters=params)


def shipped_profiles() -> list[str]:
    """Names of the profiles shipped in ``drivers/profiles``."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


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
    return Profile(
        name,
        description,
        path,
        params,
        loop,
        realisation,
        signals,
        identity=_identity(_table(data, "identity", fail), fail),
        torque_filter=_torque_filter(_table(data, "torque_filter", fail), params, fail),
        torque_constant=_torque_constant(_table(data, "motor", fail), params, fail),
        torque_base=_torque_base(_table(data, "motor", fail), params, fail),
        speed_integral=_speed_integral(_table(data, "speed_loop", fail), params, fail),
    )


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _identity(table: Mapping[str, Any], fail: Any) -> ProfileIdentity | None:
    if not table:
        return None
    for k in table:
        if k not in ("vendor_id", "product_codes", "device_type"):
            raise fail(
                f"identity.{k}", "unknown key (allowed: vendor_id, product_codes, device_type)"
            )
    vendor = table.get("vendor_id")
    if not isinstance(vendor, int) or isinstance(vendor, bool) or not 0 <= vendor <= 0xFFFFFFFF:
        raise fail("identity.vendor_id", "must be an integer 0..0xFFFFFFFF")
    codes = table.get("product_codes")
    if (
        not isinstance(codes, list)
        or not codes
        or not all(_is_int(c) and 0 <= c <= 0xFFFFFFFF for c in codes)
    ):
        raise fail("identity.product_codes", "must be a non-empty list of integers 0..0xFFFFFFFF")
    device_type = table.get("device_type")
    if device_type is not None and (not _is_int(device_type) or not 0 <= device_type <= 0xFFFFFFFF):
        raise fail("identity.device_type", "must be an integer 0..0xFFFFFFFF")
    return ProfileIdentity(vendor, tuple(codes), device_type)


def _name_or_number(
    value: Any, params: Mapping[str, Parameter], key: str, fail: Any, unit: str
) -> float | str:
    if isinstance(value, str):
        if value not in params:
            raise fail(key, f"names parameter {value!r}, which the profile does not define")
        return value
    if not _is_number(value) or value <= 0:
        raise fail(key, f"must be a positive number ({unit}) or a parameter name")
    return float(value)


def _torque_filter(
    table: Mapping[str, Any], params: Mapping[str, Parameter], fail: Any
) -> TorqueFilter | None:
    if not table:
        return None
    for k in table:
        if k not in _FILTER_KEYS:
            raise fail(
                f"torque_filter.{k}", f"unknown key (allowed: {', '.join(sorted(_FILTER_KEYS))})"
            )
    kind = table.get("kind")
    if kind not in TORQUE_FILTER_KINDS:
        raise fail("torque_filter.kind", f"must be one of {', '.join(TORQUE_FILTER_KINDS)}")
    formula = table.get("formula", "")
    if not isinstance(formula, str):
        raise fail("torque_filter.formula", "must be a string")
    rate = table.get("rate_hz")
    rate_hz = (
        None if rate is None else _name_or_number(rate, params, "torque_filter.rate_hz", fail, "Hz")
    )
    steps: list[float | None] = []
    for k in ("frequency_resolution_hz", "q_resolution"):
        v = table.get(k)
        if v is not None and (not _is_number(v) or v <= 0):
            raise fail(
                f"torque_filter.{k}", "must be a positive number (omit it for a float object)"
            )
        steps.append(None if v is None else float(v))
    raw_stages = table.get("stages", [])
    if not isinstance(raw_stages, list) or not all(isinstance(t, dict) for t in raw_stages):
        raise fail("torque_filter.stages", "must be an array of tables ([[torque_filter.stages]])")
    if kind == "biquad":
        if not raw_stages:
            raise fail("torque_filter.stages", "a biquad filter needs at least one stage")
        if rate_hz is None:
            raise fail("torque_filter.rate_hz", "missing (the rate the biquads run at)")
        if not formula:
            raise fail("torque_filter.formula", "missing (vendor documented, or assumed standard?)")
    stages: list[TorqueFilterStage] = []
    for n, stage in enumerate(raw_stages, start=1):
        where = f"torque_filter.stages[{n}]"
        for k in stage:
            if k not in _STAGE_KEYS:
                raise fail(
                    f"{where}.{k}", f"unknown key (allowed: {', '.join(sorted(_STAGE_KEYS))})"
                )
        names: list[str] = []
        for k in ("type", "frequency_hz", "q", "gain_db"):
            v = stage.get(k)
            if not isinstance(v, str) or v not in params:
                raise fail(f"{where}.{k}", f"must name a parameter of the profile, got {v!r}")
            names.append(v)
        codes = stage.get("type_codes")
        if not isinstance(codes, dict) or not codes:
            raise fail(f"{where}.type_codes", "must be a table of type name -> drive code")
        for t, c in codes.items():
            if t not in BIQUAD_TYPES:
                raise fail(
                    f"{where}.type_codes.{t}", f"unknown type (one of {', '.join(BIQUAD_TYPES)})"
                )
            if not _is_int(c) or c < 0:
                raise fail(f"{where}.type_codes.{t}", "must be a non-negative integer")
        if "off" not in codes:
            raise fail(f"{where}.type_codes", "must give the code of 'off' (to switch it off)")
        if len(set(codes.values())) != len(codes):
            raise fail(f"{where}.type_codes", "two types share a code")
        stages.append(TorqueFilterStage(names[0], names[1], names[2], names[3], dict(codes)))
    return TorqueFilter(kind, formula, rate_hz, steps[0], steps[1], tuple(stages))


def _torque_constant(
    table: Mapping[str, Any], params: Mapping[str, Parameter], fail: Any
) -> float | str | tuple[str, str] | None:
    for k in table:
        if k not in ("torque_constant_nm_per_a", "torque_base"):
            raise fail(f"motor.{k}", "unknown key (allowed: torque_constant_nm_per_a, torque_base)")
    value = table.get("torque_constant_nm_per_a")
    key = "motor.torque_constant_nm_per_a"
    if value is None:
        if any(p.relative_to == "torque_constant" for p in params.values()):
            raise fail(key, "missing: a parameter is relative to the torque constant")
        return None
    if isinstance(value, dict):
        if set(value) != {"torque", "current"}:
            raise fail(key, "a ratio is { torque = PARAMETER, current = PARAMETER }")
        torque, current = value["torque"], value["current"]
        for part, name in (("torque", torque), ("current", current)):
            if not isinstance(name, str) or name not in params:
                raise fail(f"{key}.{part}", f"must name a parameter of the profile, got {name!r}")
        return (torque, current)
    return _name_or_number(value, params, key, fail, "N m/A")


def _torque_base(table: Mapping[str, Any], params: Mapping[str, Parameter], fail: Any) -> str:
    base = table.get("torque_base", "rated_torque")
    if base not in TORQUE_BASES:
        raise fail("motor.torque_base", f"must be one of {', '.join(TORQUE_BASES)}")
    if base == "rated_current":
        if "motor_rated_current_a" not in params:
            raise fail(
                "motor.torque_base", "'rated_current' needs [parameters.motor_rated_current_a]"
            )
        if table.get("torque_constant_nm_per_a") is None:
            raise fail("motor.torque_base", "'rated_current' needs torque_constant_nm_per_a")
    return str(base)


def _speed_integral(table: Mapping[str, Any], params: Mapping[str, Parameter], fail: Any) -> str:
    for k in table:
        if k != "integral":
            raise fail(f"speed_loop.{k}", "unknown key (allowed: integral)")
    form = table.get("integral", "gain")
    if form not in SPEED_INTEGRAL_FORMS:
        raise fail("speed_loop.integral", f"must be one of {', '.join(SPEED_INTEGRAL_FORMS)}")
    needed = SPEED_INTEGRAL_FORMS[form]
    if form != "gain" and needed not in params:
        raise fail("speed_loop.integral", f"{form!r} needs [parameters.{needed}]")
    if form != "gain" and "speed_ki" in params:
        raise fail("parameters.speed_ki", f"not an object when speed_loop.integral = {form!r}")
    return str(form)


def match_profile(vendor_id: int, product_code: int, device_type: int | None) -> str | None:
    """The shipped profile whose ``[identity]`` matches a drive's identity.

    Parameters
    ----------
    vendor_id, product_code : int
        0x1018:01 and 0x1018:02 as read from the drive.
    device_type : int or None
        0x1000 (``None``: not read; only the vendor and product code then count).

    Returns
    -------
    str or None
        Profile name (``load_profile`` takes it), ``None`` when no shipped profile matches.
    """
    for name in shipped_profiles():
        try:
            profile = load_profile(name)
        except ProfileError:
            continue  # a broken shipped file is caught by the tests, not by connecting
        if profile.identity is not None and profile.identity.matches(
            vendor_id, product_code, device_type
        ):
            return name
    return None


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
    if relative is not None and relative not in RELATIVE_TO:
        raise fail(f"{key}.relative_to", f"must be one of {', '.join(RELATIVE_TO)} if given")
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
