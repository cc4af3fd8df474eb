"""What the tuner reads from and writes to a drive: gains, loop structure, the
compensator it runs, parameter snapshots, and checked writes with restore.

Everything here goes over the bus through :class:`drivers.cia402.Drive`; nothing
reads the virtual drive's plant.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

from drivers.cia402 import Drive
from drivers.errors import ProfileError
from drivers.profile import COMPENSATOR_PARAMETERS
from tuner.design.compensators import (
    FirCompensator,
    NoCompensator,
    NotchCompensator,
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
    """Logical parameter values that put ``comp`` into the drive (type written last)."""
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


def _same(old: float, new: float) -> bool:
    # REAL32 objects keep about 7 digits.
    return math.isclose(old, new, rel_tol=2e-6, abs_tol=1e-9)


def write_parameters(drive: Drive, values: Mapping[str, float]) -> list[str]:
    """Write and read back parameters in order; raise on a mismatch."""
    done = []
    for name, value in values.items():
        drive.write(name, value)
        back = drive.read(name)
        if not _same(back, float(value)):
            raise TuningError(f"{name}: wrote {value:.9g}, drive reads back {back:.9g}")
        done.append(name)
    return done


def restore_parameters(drive: Drive, backup: Mapping[str, float], names: list[str]) -> None:
    """Write the backed-up values of ``names`` back, the compensator type last."""
    values = {n: backup[n] for n in names if n in backup and n != "compensator_type"}
    if drive.has("compensator_type"):
        drive.write("compensator_type", 0)
        if "compensator_type" in backup:
            values["compensator_type"] = backup["compensator_type"]
    for name, value in values.items():
        drive.write(name, value)
