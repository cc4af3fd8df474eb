"""A drive's tuning objects to a TOML file and back (``servotune params save/load``).

The file holds the drive's identity (0x1018, 0x1000), the profile it was read
with, and every writable tuning object of that profile by logical name in SI
units::

    [servotune]
    format = 1
    saved = "2026-12-15T18:00:00Z"

    [identity]
    profile = "virtual"
    vendor_id = 0x00000000
    product_code = 0x00005354
    ...

    [parameters]
    speed_kp = 0.25
    ...

Loading refuses a file made for another drive family (vendor id, or a product
code outside the profile's family) or naming objects the drive's profile lacks,
before anything is written; then it writes in the safe order of
:func:`tuner.commissioning.drive_state.ordered_writes`, reads every value back and
restores the backup if any write fails.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from drivers.cia402 import Drive
from drivers.errors import ProfileError
from drivers.profile import STANDARD_PARAMETERS, Profile
from tuner.archive import RunWriter
from tuner.commissioning.drive_state import (
    biquad_ordered_writes,
    integral_after_kp,
    is_biquad_name,
    ordered_writes,
    write_with_restore,
)
from tuner.commissioning.results import Record
from tuner.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PARAMS_FORMAT = 1
#: Largest parameter file read, bytes.
MAX_PARAMS_BYTES = 1 << 20
_IDENTITY_KEYS = ("vendor_id", "product_code", "revision", "serial_number", "device_type")


def tuning_names(profile: Profile) -> list[str]:
    """The profile's tuning objects: writable vendor objects that are not experiment signals.

    The standard CiA 301/402 objects (controlword, limits, heartbeat, ...) are
    the drive link's, and a signal (e.g. the load torque input) is an
    experiment's, not a setting.
    """
    signals = set(profile.signals.values())
    return [
        name
        for name, param in profile.parameters.items()
        if param.writable and name not in STANDARD_PARAMETERS and name not in signals
    ]


@dataclass(frozen=True)
class ParamsFile(Record):
    """The content of a parameter file.

    Attributes
    ----------
    profile : str
        Name of the profile the values were read with.
    identity : mapping of str to int or None
        ``vendor_id``, ``product_code``, ``revision``, ``serial_number``, ``device_type``.
    parameters : mapping of str to float
        Logical name -> SI value.
    """

    profile: str
    identity: Mapping[str, int | None]
    parameters: Mapping[str, float]


@dataclass(frozen=True)
class ParamsSaveResult(Record):
    """What ``params save`` wrote: the file, the node and the values (SI)."""

    node: int
    file: str
    profile: str
    identity: Mapping[str, int | None]
    parameters: Mapping[str, float]


@dataclass(frozen=True)
class ParamsLoadResult(Record):
    """What ``params load`` wrote: the values read back after writing, in bus order."""

    node: int
    run: str
    file: str
    profile: str
    order: tuple[str, ...]
    parameters: Mapping[str, float]
    stored: bool


def read_params(drive: Drive) -> ParamsFile:
    """The drive's tuning objects (:func:`tuning_names`) and identity, read over the bus."""
    names = tuning_names(drive.profile)
    if not names:
        raise ProfileError(
            f"profile {drive.profile.name!r} has no writable tuning objects to save "
            "(give the drive's profile with --profile)"
        )
    values = {name: float(v) for name, v in drive.read_many(names).items()}
    identity = {k: drive.identity.to_dict()[k] for k in _IDENTITY_KEYS}
    return ParamsFile(profile=drive.profile.name, identity=identity, parameters=values)


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_params(params: ParamsFile, node: int) -> str:
    """The TOML text of a parameter file (floats written so that they read back exactly)."""
    saved = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    lines = [
        f"# servotune parameters of node {node} (profile {params.profile}).",
        "# Load with: servotune params load FILE (refused on another drive family).",
        "[servotune]",
        f"format = {PARAMS_FORMAT}",
        f"saved = {_toml_string(saved)}",
        "",
        "[identity]",
        f"profile = {_toml_string(params.profile)}",
    ]
    for key in _IDENTITY_KEYS:
        value = params.identity.get(key)
        if value is not None:  # a sub-index the drive lacks is left out
            lines.append(f"{key} = 0x{int(value):08X}")
    lines += ["", "[parameters]"]
    for name, number in params.parameters.items():
        if not math.isfinite(number):
            raise InputError(f"{name} reads {number!r}, which a parameter file cannot hold")
        lines.append(f"{name} = {float(number)!r}")
    return "\n".join(lines) + "\n"


def parse_params(text: str, where: str) -> ParamsFile:
    """Read a parameter file's text; :class:`InputError` naming ``where`` on any problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{where}: not valid TOML: {exc}") from None
    head = data.get("servotune")
    if not isinstance(head, dict) or head.get("format") != PARAMS_FORMAT:
        raise InputError(
            f"{where}: not a servotune parameter file ([servotune] format = {PARAMS_FORMAT})"
        )
    ident = data.get("identity")
    if not isinstance(ident, dict) or not isinstance(ident.get("profile"), str):
        raise InputError(f"{where}: [identity] with profile = NAME is missing")
    identity: dict[str, int | None] = {}
    for key in _IDENTITY_KEYS:
        value = ident.get(key)
        if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
            raise InputError(f"{where}: identity.{key} must be an integer")
        identity[key] = value
    if identity["vendor_id"] is None or identity["product_code"] is None:
        raise InputError(f"{where}: identity.vendor_id and identity.product_code are required")
    table = data.get("parameters")
    if not isinstance(table, dict) or not table:
        raise InputError(f"{where}: [parameters] is missing or empty")
    values: dict[str, float] = {}
    for name, value in table.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise InputError(f"{where}: parameters.{name} must be a number")
        if not math.isfinite(value):
            raise InputError(f"{where}: parameters.{name} must be finite, got {value!r}")
        values[name] = float(value)
    return ParamsFile(profile=ident["profile"], identity=identity, parameters=values)


def read_params_file(path: Path) -> ParamsFile:
    """Read and check a parameter file (:class:`InputError` on any problem)."""
    try:
        with Path(path).open("rb") as file:
            raw = file.read(MAX_PARAMS_BYTES + 1)
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_PARAMS_BYTES:
        raise InputError(f"{path}: larger than {MAX_PARAMS_BYTES} bytes, not a parameter file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text") from None
    return parse_params(text, str(path))


def _hex(value: int | None) -> str:
    return "-" if value is None else f"0x{value:08X}"


def check_family(params: ParamsFile, drive: Drive, where: str) -> None:
    """Refuse a file made for another drive family than ``drive`` (:class:`InputError`).

    Same family: the same vendor id and either the same product code or both
    product codes among those of the drive's profile's ``[identity]``.
    """
    ident = drive.identity
    file_vendor, file_product = params.identity["vendor_id"], params.identity["product_code"]
    family = drive.profile.identity.product_codes if drive.profile.identity is not None else ()
    same_product = file_product == ident.product_code or (
        file_product in family and ident.product_code in family
    )
    if file_vendor != ident.vendor_id or not same_product:
        raise InputError(
            f"{where} was saved from another drive family (vendor {_hex(file_vendor)}, product "
            f"{_hex(file_product)}; node {drive.node_id} is vendor {_hex(ident.vendor_id)}, "
            f"product {_hex(ident.product_code)}): nothing written"
        )
    profile = drive.profile
    unknown = [n for n in params.parameters if n not in profile.parameters]
    read_only = [
        n for n in params.parameters if n in profile.parameters and n not in tuning_names(profile)
    ]
    if unknown or read_only:
        what = []
        if unknown:
            what.append(f"unknown to profile {profile.name!r}: {', '.join(unknown)}")
        if read_only:
            what.append(f"not tuning objects: {', '.join(read_only)}")
        raise InputError(f"{where}: {'; '.join(what)}: nothing written")
    try:  # range and data type in the drive's units, before the first write
        drive.held_values(dict(params.parameters))
    except ProfileError as exc:
        raise InputError(f"{where}: {exc}: nothing written") from None


def load_params(
    drive: Drive, run: RunWriter, params: ParamsFile, where: str, *, store: bool = False
) -> ParamsLoadResult:
    """Write a checked parameter file into the drive, read back; restore on failure.

    Parameters
    ----------
    drive : Drive
        The connected drive.
    run : RunWriter
        The run file: the backup goes there before the first write.
    params : ParamsFile
        From :func:`read_params_file`.
    where : str
        The file's name, for messages.
    store : bool
        Make the values permanent (0x1010) after the check.

    Raises
    ------
    InputError
        Another drive family, unknown or read-only names, values out of range
        (nothing written then).
    """
    check_family(params, drive, where)
    values = dict(params.parameters)
    backup = {name: float(v) for name, v in drive.read_many(tuning_names(drive.profile)).items()}
    run.write_parameters("backup", backup, durable=True)  # on disk before the drive changes
    # The safe order: gains (Kp before a derived integral), compensator off while its
    # coefficients change, each biquad stage off while its fields change.
    plain = {n: v for n, v in values.items() if not is_biquad_name(n)}
    order = integral_after_kp(drive, ordered_writes(plain, backup))
    order += biquad_ordered_writes(values, backup)
    write_with_restore(drive, order, backup)
    if store:
        drive.store_parameters()
    after = {name: float(v) for name, v in drive.read_many(list(values)).items()}
    run.write_parameters("after", after)
    result = ParamsLoadResult(
        node=drive.node_id,
        run=run.name,
        file=where,
        profile=drive.profile.name,
        order=tuple(name for name, _ in order),
        parameters=after,
        stored=store,
    )
    run.write_result("params-load", result.as_dict())
    return result


def save_params(drive: Drive, path: Path) -> ParamsSaveResult:
    """Read the drive's tuning objects and write them, with the identity, to ``path``.

    The file is written whole or not at all (a temporary file renamed over it).
    """
    params = read_params(drive)
    text = render_params(params, drive.node_id)
    target = Path(path)
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    return ParamsSaveResult(
        node=drive.node_id,
        file=str(path),
        profile=params.profile,
        identity=params.identity,
        parameters=params.parameters,
    )
