"""What the tuner reads from and writes to a drive: gains, loop structure, the
compensator it runs, parameter snapshots, and checked writes with restore.

Everything here goes over the bus through :class:`drivers.cia402.Drive`; nothing
reads the virtual drive's plant.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Literal

from drivers.cia402 import Drive
from drivers.errors import DriveError, ProfileError
from drivers.profile import COMPENSATOR_PARAMETERS
from tuner.design.compensators import (
    BIQUAD_FIELDS,
    BIQUAD_TYPES,
    BiquadFilterSpec,
    FirCompensator,
    FirNotchFilter,
    NoCompensator,
    NotchCompensator,
    NoTorqueFilter,
    TorqueFilter,
    biquad_parameter_name,
)
from tuner.design.loop import Compensator, LoopStructure, SpeedGains
from tuner.errors import DesignError, InputError, TuningError

COMPENSATOR_CODES = {"none": 0, "fir": 1, "notch": 2}


# Parameters snapshotted before and after every command (where the profile has them).
SNAPSHOT_NAMES = (
    "speed_kp",
    "speed_ki",
    *COMPENSATOR_PARAMETERS,
    "feedback_side",
    "cycle_period_s",
    "max_torque_nm",
)


def snapshot(drive: Drive) -> dict[str, float]:
    """The drive's tuning parameters by logical name (those its profile has)."""
    names = [name for name in SNAPSHOT_NAMES if drive.has(name)]
    return {name: float(value) for name, value in drive.read_many(names).items()}


def identity_dict(drive: Drive) -> dict[str, Any]:
    """The drive's identity as plain values, with node and profile."""
    return {**drive.identity.to_dict(), "node": drive.node_id, "profile": drive.profile.name}


def present_gains(drive: Drive) -> SpeedGains:
    """The speed-loop gains the drive runs with now."""
    if not (drive.has("speed_kp") and drive.has("speed_ki")):
        raise ProfileError(
            f"profile {drive.profile.name!r} has no speed-loop gain objects (speed_kp, speed_ki)"
        )
    kp = drive.read("speed_kp")
    ki = drive.read("speed_ki")
    if kp <= 0.0:
        raise InputError(f"the drive's speed-loop Kp is {kp:g}: enable a working speed loop first")
    return SpeedGains(kp=kp, ki=ki)


def feedback_side(drive: Drive) -> Literal["motor", "load"]:
    """Which speed the drive's sensor measures (motor unless the drive says load)."""
    if drive.has("feedback_side"):
        return "load" if round(drive.read("feedback_side")) == 1 else "motor"
    return "motor"


def loop_structure(drive: Drive) -> LoopStructure:
    """The tuner's loop structure from the drive's profile and read-only objects."""
    return LoopStructure.from_drive(drive.loop, feedback_side(drive))


def drive_filters(drive: Drive) -> TorqueFilter:
    """What the drive can run on its torque reference, from its profile's ``[torque_filter]``.

    A filter rate held in an object is read over the bus. A biquad stage's objects must be
    named ``filter{i}_{type,frequency_hz,q,gain_db}`` and use the standard type codes (the
    design writes them by those names and codes).

    Raises
    ------
    ProfileError
        The profile's filter description does not fit that.
    """
    spec = drive.profile.torque_filter
    if spec is None:
        return NoTorqueFilter()
    if spec.kind != "biquad":
        return FirNotchFilter()
    if spec.rate_hz is None:
        raise ProfileError(f"profile {drive.profile.name!r}: [torque_filter] needs rate_hz")
    rate_hz = drive.read(spec.rate_hz) if isinstance(spec.rate_hz, str) else float(spec.rate_hz)
    standard = {name: code for code, name in enumerate(BIQUAD_TYPES)}
    for i, stage in enumerate(spec.stages, start=1):
        named = (stage.type, stage.frequency_hz, stage.q, stage.gain_db)
        if named != tuple(biquad_parameter_name(i, f) for f in BIQUAD_FIELDS):
            raise ProfileError(
                f"profile {drive.profile.name!r}: torque filter stage {i} must use the "
                f"objects filter{i}_type, filter{i}_frequency_hz, filter{i}_q, filter{i}_gain_db"
            )
        if any(standard.get(name) != code for name, code in stage.type_codes.items()):
            raise ProfileError(
                f"profile {drive.profile.name!r}: torque filter stage {i} type codes differ "
                f"from the standard ones {standard}"
            )
    try:
        return BiquadFilterSpec(
            rate_hz=rate_hz,
            frequency_resolution_hz=spec.frequency_resolution_hz,
            q_resolution=spec.q_resolution,
            n_stages=len(spec.stages),
        )
    except DesignError as exc:
        raise ProfileError(f"profile {drive.profile.name!r}: {exc}") from None


def active_compensator(drive: Drive, loop: LoopStructure) -> Compensator:
    """The compensator the drive runs now, rebuilt from its parameters."""
    if not drive.has("compensator_type"):
        return NoCompensator()
    code = round(drive.read("compensator_type"))
    period = loop.control_period_s
    if code == COMPENSATOR_CODES["fir"]:
        delay_s = drive.read("fir_delay_s")
        samples = delay_s / period
        if loop.fir_realisation == "round":
            samples = float(round(samples))
        elif loop.fir_realisation == "truncate":
            samples = float(math.floor(samples))
        return FirCompensator(
            delay_s=delay_s,
            delay_samples=samples,
            sample_period_s=period,
            w0=drive.read("fir_w0"),
            w1=drive.read("fir_w1"),
            realisation=loop.fir_realisation,
        )
    if code == COMPENSATOR_CODES["notch"]:
        k = [drive.read(f"notch_k{i}") for i in range(1, 6)]
        return NotchCompensator(
            k1=k[0],
            k2=k[1],
            k3=k[2],
            k4=k[3],
            k5=k[4],
            frequency_hz=math.nan,
            zeta_z=math.nan,
            zeta_p=math.nan,
            sample_period_s=period,
        )
    if code == 0:
        return NoCompensator()
    raise DesignError(f"the drive runs compensator type {code}, which servotune cannot analyse")


def compensator_writes(comp: Compensator) -> dict[str, float]:
    """Logical parameter values that put ``comp`` into the drive.

    The mapping holds the values, not the bus order: :func:`ordered_writes` gives
    the order (stage off, coefficients, stage on).
    """
    if isinstance(comp, FirCompensator):
        return {
            "fir_delay_s": comp.delay_s,
            "fir_w0": comp.w0,
            "fir_w1": comp.w1,
            "compensator_type": COMPENSATOR_CODES["fir"],
        }
    if isinstance(comp, NotchCompensator):
        k1, k2, k3, k4, k5 = comp.coefficients
        return {
            "notch_k1": k1,
            "notch_k2": k2,
            "notch_k3": k3,
            "notch_k4": k4,
            "notch_k5": k5,
            "compensator_type": COMPENSATOR_CODES["notch"],
        }
    return {"compensator_type": COMPENSATOR_CODES["none"]}


#: Parameters that are a compensator's coefficients (changed with the stage off).
_COEFFICIENTS = frozenset(COMPENSATOR_PARAMETERS) - {"compensator_type"}


def ordered_writes(
    values: Mapping[str, float], present: Mapping[str, float] | None = None
) -> list[tuple[str, float]]:
    """The bus order of the writes that take the drive to ``values``.

    A compensator's coefficients are written with its stage off: type none
    first, then the coefficients one by one, then the type last (K1 of a new
    notch written into the old one can put a pole outside the unit circle, and
    the stage runs every control period). A drive with two coefficient sets and
    an atomic switch would need no "off" window; the virtual drive and the
    generic profile offer none, so the axis runs uncompensated for the few
    SDO round trips of the write.

    Speed-loop gains: the state between the two writes has one endpoint's Kp
    and the smaller of the two Ki (raising: Kp first; lowering: Ki first). The
    resonance's gain margin is set by Kp, which is then one endpoint's; and with
    less integral action than that endpoint the loop has no more phase lag, so
    no intermediate state is less stable than an endpoint.

    Parameters
    ----------
    values : mapping of str to float
        Target values by logical name.
    present : mapping of str to float, optional
        The drive's values now (the gain order needs ``speed_kp``/``speed_ki``;
        without them the gains keep the order given; a ``compensator_type`` of
        none there saves the "off" write).
    """
    present = present or {}
    out: list[tuple[str, float]] = []
    coeffs = [(n, float(v)) for n, v in values.items() if n in _COEFFICIENTS]
    ctype = values.get("compensator_type")
    gains = [(n, float(values[n])) for n in ("speed_kp", "speed_ki") if n in values]
    if len(gains) == 2 and "speed_kp" in present and "speed_ki" in present:
        lowering = values["speed_ki"] < present["speed_ki"]
        if lowering:
            gains.reverse()  # Ki first
    out += gains
    rest = [
        (n, float(v))
        for n, v in values.items()
        if n not in _COEFFICIENTS and n not in ("compensator_type", "speed_kp", "speed_ki")
    ]
    out += rest
    off = float(COMPENSATOR_CODES["none"])
    switched_off = False
    if coeffs:
        if present.get("compensator_type") != off:  # unknown or on: switch it off
            out.append(("compensator_type", off))
            switched_off = True
        out += coeffs
    if ctype is not None and not (switched_off and float(ctype) == off):
        out.append(("compensator_type", float(ctype)))
    return out


_BIQUAD_NAME = re.compile(r"^(filter\d+)_(type|frequency_hz|q|gain_db)$")


def is_biquad_name(name: str) -> bool:
    """True for a biquad stage field's logical name (``filter1_q``)."""
    return _BIQUAD_NAME.match(name) is not None


def biquad_ordered_writes(
    values: dict[str, float], present: dict[str, float]
) -> list[tuple[str, float]]:
    """Bus order for biquad stages: per stage, type off, frequency, Q, gain, type last.

    Any parametric setting is a stable filter, but a half-written stage is a filter
    nobody designed: the stage is off while its fields change. A stage that is off
    now and stays off is not written.
    """
    out: list[tuple[str, float]] = []
    stages = sorted({m.group(1) for n in values if (m := _BIQUAD_NAME.match(n))})
    for stage in stages:
        prefix = f"{stage}_"
        tname = prefix + "type"
        fields_ = [(n, float(v)) for n, v in values.items() if n.startswith(prefix) and n != tname]
        final = values.get(tname)
        now = present.get(tname)
        if fields_ and now != 0.0:
            out.append((tname, 0.0))
        out += fields_
        if final is not None and not (final == 0.0 and (now == 0.0 or fields_)):
            out.append((tname, float(final)))
    return out


def _same(old: float, new: float) -> bool:
    # REAL32 objects keep about 7 digits.
    return math.isclose(old, new, rel_tol=2e-6, abs_tol=1e-9)


def _present(drive: Drive, values: Mapping[str, float]) -> dict[str, float]:
    """The drive's values now that :func:`ordered_writes` needs for ``values``."""
    names = []
    if "speed_kp" in values and "speed_ki" in values:
        names += ["speed_kp", "speed_ki"]
    if any(n in _COEFFICIENTS for n in values) and drive.has("compensator_type"):
        names.append("compensator_type")
    return drive.read_many(names) if names else {}


def write_parameters(
    drive: Drive, values: Mapping[str, float] | Sequence[tuple[str, float]]
) -> list[str]:
    """Write and read back parameters; raise on a mismatch; return the names in bus order.

    A mapping is put into the safe order of :func:`ordered_writes` (the present
    gains are read for it); a sequence of (name, value) pairs is written as
    given. A name may appear twice (the compensator type: off, then on).
    """
    pairs = (
        ordered_writes(values, _present(drive, values))
        if isinstance(values, Mapping)
        else list(values)
    )
    pairs = integral_after_kp(drive, pairs)
    # What the drive holds: integer objects keep whole steps of their unit.
    names = [n for n, _ in pairs]
    held = drive.held_values({n: v for n, v in pairs if names.count(n) == 1})
    done: list[str] = []
    for name, value in pairs:
        drive.write(name, value)
        back = drive.read(name)
        want = held.get(name, float(value))
        if not _same(back, want):
            raise TuningError(f"{name}: wrote {want:.9g}, drive reads back {back:.9g}")
        done.append(name)
    if "speed_kp" in done and "speed_ki" in done:  # the two are coupled in some drives
        wanted = {**dict(pairs), **held}
        for name in ("speed_kp", "speed_ki"):
            back = drive.read(name)
            if not _same(back, float(wanted[name])):
                raise TuningError(
                    f"{name}: wrote {wanted[name]:.9g}, drive reads back {back:.9g} after "
                    "both gains were written"
                )
    return done


def integral_after_kp(drive: Drive, pairs: list[tuple[str, float]]) -> list[tuple[str, float]]:
    """Where the drive holds an integrator time or rate (Ki = Kp / Ti, Ki = Kp * rate),
    Kp is written first: the integral object is computed for the Kp it will run with.
    The intermediate state (new Kp, old Ti) is the old controller scaled by the Kp ratio."""
    names = [n for n, _ in pairs]
    if drive.profile.speed_integral == "gain" or not {"speed_kp", "speed_ki"} <= set(names):
        return pairs
    if names.index("speed_kp") < names.index("speed_ki"):
        return pairs
    ki = next(p for p in pairs if p[0] == "speed_ki")
    out = [p for p in pairs if p[0] != "speed_ki"]
    out.insert(out.index(next(p for p in out if p[0] == "speed_kp")) + 1, ki)
    return out


def restore_parameters(drive: Drive, backup: Mapping[str, float], names: Iterable[str]) -> None:
    """Write the backed-up values of ``names`` back (in :func:`ordered_writes` order), checked.

    The compensator stage is off while its coefficients change, also when the
    type itself is not among ``names``.
    """
    wanted = {n: backup[n] for n in names if n in backup}
    if any(n in _COEFFICIENTS for n in wanted) and "compensator_type" in backup:
        wanted["compensator_type"] = backup["compensator_type"]
    write_parameters(drive, wanted)


def write_with_restore(
    drive: Drive,
    values: Mapping[str, float] | Sequence[tuple[str, float]],
    backup: Mapping[str, float],
) -> list[str]:
    """:func:`write_parameters`; on any failure restore the backup of what it touched.

    Raises
    ------
    DriveError
        The write failed and so did the restore: the message names the
        parameters whose values in the drive are now unknown.
    BaseException
        Whatever the write raised (a refused write, a read-back mismatch,
        Ctrl-C), once the backup is restored.
    """
    pairs = (
        ordered_writes(values, _present(drive, values))
        if isinstance(values, Mapping)
        else list(values)
    )
    names = list(dict.fromkeys(n for n, _ in pairs))
    try:
        return write_parameters(drive, pairs)
    except BaseException as exc:
        try:
            restore_parameters(drive, backup, names)
        except Exception as again:
            raise DriveError(
                f"{' '.join(str(exc).split()) or type(exc).__name__}; restoring the backup "
                f"failed too ({' '.join(str(again).split())}): the drive's values of "
                f"{', '.join(names)} are now unknown on node {drive.node_id}; check them "
                "before enabling the axis"
            ) from exc
        raise
