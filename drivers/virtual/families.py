"""Real drive families the virtual drive can emulate (``servotune sim --emulate NAME``).

An emulated family presents the family's identity (0x1018:01..03) and device
type (0x1000), and the vendor objects of its speed loop, motor data, loop rates
and (Ingenia) torque-reference biquads at the family's indices, in its data
types and units, as its public dictionary (../shared/eds/) states them. The
firmware converts the drive units to the SI gains its speed loop runs on, the
way the family documents them; the host learns them only over the bus,
through its own profile (drivers/profiles/), which tests compare with this.

The virtual drive's own vendor objects (0x2000..0x2203) are absent then; the
standard CiA 402 objects stay in the virtual drive's units (the host's
experiments use them), including a few the family's file lacks
(:attr:`Family.kept_standard`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.filters import BIQUAD_TYPES, biquad_coefficients
from drivers.virtual.firmware import Firmware
from drivers.virtual.od import ParamSpec, in_range

REAL32 = 0x08
U16 = 0x06
U32 = 0x07
TWO_PI = 2.0 * math.pi

Key = tuple[int, int]


@dataclass(frozen=True)
class EmulatedObject:
    """One vendor object of an emulated family.

    Attributes
    ----------
    index, subindex : int
        Address in the family's dictionary.
    name : str
        Its name there (parameter name / register id).
    data_type : int
        CANopen data type code.
    access : str
        ``"ro"`` or ``"rw"``.
    low, high : float
        Values the firmware accepts on a write (else an SDO abort), raw units.
    default : float
        Value after a reset, raw units (gains: from the plant's speed gains instead).
    """

    index: int
    subindex: int
    name: str
    data_type: int
    access: str
    low: float = 0.0
    high: float = 2.0**32 - 1
    default: float = 0.0


@dataclass(frozen=True)
class Family:
    """How the virtual drive looks when it emulates one drive family.

    Attributes
    ----------
    name : str
        The family's profile name.
    vendor_id, product_code, revision, device_type : int
        0x1018:01, 0x1018:02, 0x1018:03 and 0x1000.
    objects : tuple of EmulatedObject
        The vendor objects presented.
    constants : dict of (index, subindex) to float
        Values of read-only objects (motor data, loop rates), raw units.
    gains_to_si : callable
        ``(raw values, kt) -> (kp N m s/rad, ki N m/rad)`` from the gain objects.
    gains_to_raw : callable
        ``(kp, ki, kt) -> raw values`` of the gain objects (the inverse).
    torque_constant_nm_per_a : float
        The emulated motor's torque constant, N m/A.
    biquads : tuple of (type, frequency, Q, gain) addresses
        The torque-reference biquad stages the firmware runs (empty: none).
    loop : dict of str to float
        Plant settings the family's profile states as numbers (period, pole, delay).
    cycle_period_us : int or None
        Default of 0x1006 (a whole number of the family's control periods).
    kept_standard : frozenset of (index, subindex)
        Standard objects (0x1000, 0x1018, 0x6000..) the emulation keeps although the
        family's file lacks them (tests compare this list with the file).
    removed_standard : frozenset of int
        Standard objects of the virtual drive the family does not have (absent then).
    default_gains : (float, float) or None
        Speed-loop Kp (N m s/rad) and Ki (N m/rad) it comes with when the plant states
        none: gains its slower or delayed loop is stable with on the default plant
        (``None``: the virtual drive's own 0.5 and 5.0).
    """

    name: str
    vendor_id: int
    product_code: int
    revision: int
    device_type: int
    objects: tuple[EmulatedObject, ...]
    constants: dict[Key, float]
    gains_to_si: Callable[[dict[Key, float], float], tuple[float, float]]
    gains_to_raw: Callable[[float, float, float], dict[Key, float]]
    torque_constant_nm_per_a: float
    biquads: tuple[tuple[Key, Key, Key, Key], ...] = ()
    loop: dict[str, float] = field(default_factory=dict)
    cycle_period_us: int | None = None
    kept_standard: frozenset[Key] = frozenset()
    removed_standard: frozenset[int] = frozenset()
    default_gains: tuple[float, float] | None = None

    def constants_for(self, rated_torque_nm: float, period_s: float) -> dict[Key, float]:
        """Read-only values for a plant (its rated torque and control period)."""
        values = dict(self.constants)
        if self.name == "ingenia-everest":
            rate = round(1.0 / period_s)
            # The emulated current loop (and its filters) runs at the velocity-loop rate.
            values[(0x2520, 0)] = rate
            values[(0x2458, 0)] = rate
            values[(0x209A, 0)] = rated_torque_nm
            values[(0x2100, 0)] = rated_torque_nm / self.torque_constant_nm_per_a
        if self.name == "nanotec-c5e":  # the per-mille base: rated current, mA
            values[(0x6075, 0)] = round(rated_torque_nm / self.torque_constant_nm_per_a * 1e3)
        return values


# -- Ingenia Everest XCR-C, Summit dictionary 1.8.1 (ingenia-everest-xcr-c-can-1.8.1.xdf) ------
_ING_KP, _ING_KI = (0x250A, 0), (0x250B, 0)


def _ingenia_to_si(raw: dict[Key, float], kt: float) -> tuple[float, float]:
    kp = raw[_ING_KP] * kt / TWO_PI  # A/(rev/s) -> N m s/rad
    return kp, kp * raw[_ING_KI]  # Ki in Hz multiplies Kp


def _ingenia_to_raw(kp: float, ki: float, kt: float) -> dict[Key, float]:
    return {_ING_KP: kp * TWO_PI / kt, _ING_KI: ki / kp if kp > 0.0 else 0.0}


def _filter_objects(n: int, base: int) -> tuple[EmulatedObject, ...]:
    return (
        EmulatedObject(base, 0, f"CL_CUR_REF_FILTER{n}_TYPE", U16, "rw", 0, 7),
        EmulatedObject(base + 1, 0, f"CL_CUR_REF_FILTER{n}_FREQ", U32, "rw", 1, 100_000, 1000),
        EmulatedObject(base + 2, 0, f"CL_CUR_REF_FILTER{n}_Q", REAL32, "rw", 0.01, 100.0, 0.7071),
        EmulatedObject(base + 3, 0, f"CL_CUR_REF_FILTER{n}_GAIN", REAL32, "rw", -100.0, 100.0),
    )


INGENIA = Family(
    name="ingenia-everest",
    vendor_id=0x29C,
    product_code=46342145,
    revision=196624,  # the .xdf's RevisionNumber
    device_type=0x00020192,
    objects=(
        EmulatedObject(0x250A, 0, "CL_VEL_PID_KP", REAL32, "rw", 0.0, 1e6),
        EmulatedObject(0x250B, 0, "CL_VEL_PID_KI", REAL32, "rw", 0.0, 1e6),
        EmulatedObject(0x2520, 0, "DRV_POS_VEL_RATE", U32, "ro"),
        EmulatedObject(0x2458, 0, "CL_CUR_FREQ", U32, "ro"),
        # Motor data: writable, but the physical motor's torque per ampere stays what it is.
        EmulatedObject(0x209A, 0, "MOT_RATED_TORQUE", REAL32, "rw", 1e-6, 1e6),
        EmulatedObject(0x2100, 0, "MOT_RATED_CURRENT", REAL32, "rw", 1e-6, 1e6),
        *_filter_objects(1, 0x2580),
        *_filter_objects(2, 0x2588),
    ),
    constants={},
    gains_to_si=_ingenia_to_si,
    gains_to_raw=_ingenia_to_raw,
    torque_constant_nm_per_a=1.9,
    biquads=(
        ((0x2580, 0), (0x2581, 0), (0x2582, 0), (0x2583, 0)),
        ((0x2588, 0), (0x2589, 0), (0x258A, 0), (0x258B, 0)),
    ),
    loop={"current_loop_pole_rad_s": 2000.0, "computation_delay_samples": 0},
    # Not registers of the Summit .xdf (CiA 301 mandatory, or used by the host's experiments).
    kept_standard=frozenset(
        {(0x1000, 0), (0x1018, 1), (0x1018, 2), (0x1018, 3), (0x1018, 4)}
        | {(0x603F, 0), (0x6072, 0), (0x6074, 0), (0x6080, 0)}
    ),
)

# -- Maxon EPOS4 Module 50/5 (maxon-epos4-50-5.eds) -----------------------------------------------
_EPOS_KP, _EPOS_KI, _EPOS_KT = (0x30A2, 1), (0x30A2, 2), (0x3001, 5)


def _epos_to_si(raw: dict[Key, float], kt: float) -> tuple[float, float]:
    return raw[_EPOS_KP] * 1e-6 * kt, raw[_EPOS_KI] * 1e-6 * kt  # uA s/rad, uA/rad


def _epos_to_raw(kp: float, ki: float, kt: float) -> dict[Key, float]:
    return {_EPOS_KP: round(kp / kt * 1e6), _EPOS_KI: round(ki / kt * 1e6)}


EPOS4 = Family(
    name="maxon-epos4",
    vendor_id=0xFB,
    product_code=0x61500000,
    revision=0x01500000,  # the EDS's software version 0x0150
    device_type=0x00020192,
    objects=(
        EmulatedObject(0x30A2, 1, "Velocity controller P gain", U32, "rw"),
        EmulatedObject(0x30A2, 2, "Velocity controller I gain", U32, "rw"),
        # Motor data: writable, but the physical motor's torque per ampere stays what it is.
        EmulatedObject(0x3001, 5, "Torque constant", U32, "rw", 0, 2**32 - 1, 250_000),
    ),
    constants={},
    gains_to_si=_epos_to_si,
    gains_to_raw=_epos_to_raw,
    torque_constant_nm_per_a=0.25,  # = the 0x3001:05 default, 250000 uN m/A
    loop={
        "control_period_s": 400e-6,
        "current_loop_pole_rad_s": 2000.0,
        "computation_delay_samples": 1,
    },
    cycle_period_us=1200,
    default_gains=(0.15, 1.5),
    # Not in the EPOS4 EDS (its torque limit is 0x3001:02, a current), kept for the host.
    kept_standard=frozenset({(0x6072, 0), (0x6074, 0)}),
)

# -- Nanotec C5-E-2-09 (nanotec-c5-e-2-09.eds) ----------------------------------------------------
_NT_KP, _NT_TI = (0x321B, 1), (0x321B, 2)


def _nanotec_to_si(raw: dict[Key, float], kt: float) -> tuple[float, float]:
    kp = raw[_NT_KP] * 1e-3 * kt / TWO_PI  # mA/Hz, Hz = rev/s
    ti_s = raw[_NT_TI] * 1e-6
    return kp, (kp / ti_s if ti_s > 0.0 else 0.0)


def _nanotec_to_raw(kp: float, ki: float, kt: float) -> dict[Key, float]:
    ti_us = kp / ki * 1e6 if ki > 0.0 else 0.0
    return {_NT_KP: round(kp * TWO_PI / kt * 1e3), _NT_TI: round(ti_us)}


NANOTEC = Family(
    name="nanotec-c5e",
    vendor_id=0x26C,
    product_code=0x11,
    revision=0x08A50000,  # the EDS's 0x1018:03 default
    device_type=0x00060192,  # the EDS's 0x1000 default
    objects=(
        EmulatedObject(0x321B, 1, "Proportional gain Kp [mA/Hz]", U32, "rw"),
        EmulatedObject(0x321B, 2, "Integrator time Ti [us]", U32, "rw"),
        # Motor data: writable, but the emulated motor stays what it is.
        EmulatedObject(0x6075, 0, "Motor rated current", U32, "rw", 1, 2**32 - 1),
    ),
    constants={},
    gains_to_si=_nanotec_to_si,
    gains_to_raw=_nanotec_to_raw,
    torque_constant_nm_per_a=1.0,  # the value nanotec-c5e.toml states for the emulated motor
    loop={
        "control_period_s": 250e-6,
        "current_loop_pole_rad_s": 2000.0,
        "computation_delay_samples": 1,
    },
    cycle_period_us=1000,
    default_gains=(0.15, 1.5),
    # The C5-E has no rated torque: its per-mille torques are of the rated current 0x6075.
    removed_standard=frozenset({0x6076}),
)

FAMILIES: dict[str, Family] = {f.name: f for f in (INGENIA, EPOS4, NANOTEC)}


def firmware_specs(family: Family) -> dict[Key, ParamSpec]:
    """Checks and effects of the family's writable objects on the firmware."""
    gain_keys = set(family.gains_to_raw(1.0, 1.0, 1.0))
    stage_of = {key: n for n, stage in enumerate(family.biquads) for key in stage}
    specs: dict[Key, ParamSpec] = {}
    for obj in family.objects:
        if obj.access != "rw":
            continue
        key = (obj.index, obj.subindex)

        def apply(fw: Firmware, value: float, key: Key = key) -> None:
            fw.vendor_raw[key] = value
            if key in gain_keys and gain_keys <= fw.vendor_raw.keys():  # all set (at reset)
                raw = {k: fw.vendor_raw[k] for k in gain_keys}
                fw.kp, fw.ki = family.gains_to_si(raw, family.torque_constant_nm_per_a)
            if key in stage_of:
                update_biquad(fw, family, stage_of[key])

        specs[key] = ParamSpec(in_range(obj.low, obj.high), apply)
    return specs


def update_biquad(fw: Firmware, family: Family, stage: int) -> None:
    """Recompute one biquad stage from its objects (an unusable setting switches it off).

    A frequency at or above Nyquist, or an unknown type, makes the real drive refuse or
    ignore the filter; the emulation runs it as "off" rather than as garbage.
    """
    type_key, freq_key, q_key, gain_key = family.biquads[stage]
    raw = fw.vendor_raw
    code = int(raw.get(type_key, 0))
    name = BIQUAD_TYPES[code] if 0 <= code < len(BIQUAD_TYPES) else "off"
    try:
        b, a = biquad_coefficients(
            name,
            raw.get(freq_key, 1000.0),
            raw.get(q_key, 0.707),
            raw.get(gain_key, 0.0),
            1.0 / fw.period_s,
        )
    except ValueError:
        b, a = biquad_coefficients("off", 1.0, 1.0, 0.0, 1.0)
    fw.set_biquad(stage, (float(b[0]), float(b[1]), float(b[2])), (float(a[1]), float(a[2])))
