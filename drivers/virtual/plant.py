"""Two-mass mechanics of the virtual drive, discretised exactly.

The plant file (TOML, architecture.md) holds the mechanics ``[plant]``, the
speed sensor ``[sensor]`` and the drive's fixed properties ``[drive]``.
:func:`load_plant` reads and checks it; :class:`DiscretePlant` is the
zero-order-hold discretisation (matrix exponential) of the two-mass system
together with the current loop's double real pole, for one control period.

State vector (SI units), shape (6,)::

    x = [theta_m, twist, omega_m, omega_l, q, m_em]

``theta_m`` motor angle (rad), ``twist = theta_m - theta_l`` (rad), speeds
(rad/s), ``q`` the inner state of the current loop and ``m_em`` the
electromagnetic torque (N m). Inputs, shape (2,): the torque command and the
load torque (N m; a positive load torque brakes a positive speed).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from drivers.errors import PlantFileError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

PLANTS_PACKAGE = "drivers.virtual"
DEFAULT_PLANT_NAME = "paper"


@dataclass(frozen=True)
class PlantConfig:
    """Everything a plant file says, SI units.

    Attributes
    ----------
    jm, jl : float
        Motor-side and load-side inertia, kg m^2.
    ks : float
        Shaft stiffness, N m/rad.
    kv : float
        Shaft viscous damping, N m s/rad.
    feedback : str
        ``"motor"`` or ``"load"``: which speed the speed loop measures.
    quantum_rad_s : float
        Quantisation step of the measured speed, rad/s (0 = none).
    noise_rad_s : float
        RMS of the white noise on the measured speed, rad/s.
    seed : int
        Seed of the sensor noise (runs are reproducible).
    control_period_s : float
        Period of the speed loop, s.
    current_loop_pole_rad_s : float
        The current loop's double real pole, rad/s.
    computation_delay_samples : int
        Whole control periods between sampling and applying the torque command.
    torque_limit_nm : float
        Peak torque of the drive, N m.
    rated_torque_nm : float
        Rated torque (the base of per-mille torque objects), N m.
    speed_kp, speed_ki : float or None
        The speed-loop gains the drive comes with (0x2000), N m s/rad and
        N m/rad; ``None`` keeps the EDS defaults (0.5 and 5.0). A machine with
        load-side feedback needs far lower ones to be stable at all.
    description : str
        Free text.
    """

    jm: float = 0.00062
    jl: float = 0.00084
    ks: float = 350.0
    kv: float = 0.004
    feedback: str = "motor"
    quantum_rad_s: float = 0.0
    noise_rad_s: float = 0.0
    seed: int = 0
    control_period_s: float = 125e-6
    current_loop_pole_rad_s: float = 2000.0
    computation_delay_samples: int = 0
    torque_limit_nm: float = 24.0
    rated_torque_nm: float = 5.7
    speed_kp: float | None = None
    speed_ki: float | None = None
    description: str = ""

    def __post_init__(self) -> None:
        _check_config(self)

    @property
    def j_total(self) -> float:
        """Jm + Jl, kg m^2."""
        return self.jm + self.jl

    @property
    def omega_p_rad_s(self) -> float:
        """Resonance frequency sqrt(Ks (Jm+Jl)/(Jm Jl)), rad/s."""
        return math.sqrt(self.ks * self.j_total / (self.jm * self.jl))

    @property
    def zeta_p(self) -> float:
        """Damping ratio of the resonance."""
        return self.kv / 2.0 * math.sqrt(self.j_total / (self.ks * self.jm * self.jl))

    @property
    def resonance_hz(self) -> float:
        """Resonance frequency, Hz."""
        return self.omega_p_rad_s / (2.0 * math.pi)


# section -> key -> (field name, kind)
_SCHEMA: dict[str, dict[str, tuple[str, str]]] = {
    "plant": {
        "jm": ("jm", "float"),
        "jl": ("jl", "float"),
        "ks": ("ks", "float"),
        "kv": ("kv", "float"),
    },
    "sensor": {
        "feedback": ("feedback", "str"),
        "quantum_rad_s": ("quantum_rad_s", "float"),
        "noise_rad_s": ("noise_rad_s", "float"),
        "seed": ("seed", "int"),
    },
    "drive": {
        "control_period_s": ("control_period_s", "float"),
        "current_loop_pole_rad_s": ("current_loop_pole_rad_s", "float"),
        "computation_delay_samples": ("computation_delay_samples", "int"),
        "torque_limit_nm": ("torque_limit_nm", "float"),
        "rated_torque_nm": ("rated_torque_nm", "float"),
        "speed_kp": ("speed_kp", "float"),
        "speed_ki": ("speed_ki", "float"),
    },
}
_REQUIRED_PLANT_KEYS = ("jm", "jl", "ks", "kv")


def _key_of(field_name: str) -> str:
    for section, keys in _SCHEMA.items():
        for key, (name, _) in keys.items():
            if name == field_name:
                return f"{section}.{key}"
    return field_name


#: Accepted range of every number of a plant file: field -> (low, high, unit). Physical
#: bounds, wide enough for any servo axis, narrow enough that the discretisation and
#: the firmware's REAL32 objects stay finite.
PLANT_RANGES: dict[str, tuple[float, float, str]] = {
    "jm": (1e-7, 1e3, "kg m^2"),
    "jl": (1e-7, 1e3, "kg m^2"),
    "ks": (1e-3, 1e8, "N m/rad"),
    "kv": (0.0, 1e4, "N m s/rad"),
    "quantum_rad_s": (0.0, 100.0, "rad/s"),
    "noise_rad_s": (0.0, 100.0, "rad/s"),
    "control_period_s": (10e-6, 10e-3, "s"),
    "current_loop_pole_rad_s": (1.0, 1e6, "rad/s"),
    "torque_limit_nm": (1e-3, 1e5, "N m"),
    "rated_torque_nm": (1e-3, 1e5, "N m"),
    "speed_kp": (0.0, 1e3, "N m s/rad"),  # the range of object 0x2000:1
    "speed_ki": (0.0, 1e6, "N m/rad"),  # the range of object 0x2000:2
}
#: Largest plant file read, bytes (a plant file is a few hundred bytes).
MAX_PLANT_FILE_BYTES = 1 << 20


def _check_config(cfg: PlantConfig) -> None:
    def bad(name: str, why: str) -> PlantFileError:
        return PlantFileError(f"{_key_of(name)} {why}, got {getattr(cfg, name)!r}")

    for name, (low, high, unit) in PLANT_RANGES.items():
        value = getattr(cfg, name)
        if value is None:
            continue
        # "not (low <= value <= high)" is also true for NaN.
        if not (math.isfinite(value) and low <= value <= high):
            raise PlantFileError(
                f"{_key_of(name)} = {value!r} is outside the accepted range "
                f"{low:g}..{high:g} {unit}"
            )
    if cfg.feedback not in ("motor", "load"):
        raise bad("feedback", 'must be "motor" or "load"')
    if not 0 <= cfg.computation_delay_samples <= 255:
        raise bad("computation_delay_samples", "must be 0..255")
    if cfg.torque_limit_nm / cfg.rated_torque_nm * 1000.0 > 65535:
        raise bad("torque_limit_nm", "must be at most 65.535 x rated_torque_nm")
    if not 0 <= cfg.seed < 2**63:
        raise bad("seed", "must be a non-negative integer")
    # No rule on the resonance against Nyquist: a rigid coupling (resonance above it)
    # is a real machine, for which identify must say "no resonance".


def _value(section: str, key: str, kind: str, raw: Any) -> Any:
    where = f"{section}.{key}"
    if kind == "float":
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise PlantFileError(f"{where} must be a number, got {raw!r}")
        return float(raw)
    if kind == "int":
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise PlantFileError(f"{where} must be an integer, got {raw!r}")
        return raw
    if not isinstance(raw, str):
        raise PlantFileError(f"{where} must be a string, got {raw!r}")
    return raw


def plant_from_dict(data: dict[str, Any]) -> PlantConfig:
    """Build a :class:`PlantConfig` from parsed TOML, checking every key.

    Raises
    ------
    drivers.errors.PlantFileError
        An unknown key, a missing ``[plant]`` key, a wrong type or a
        non-physical value; the message names the key.
    """
    values: dict[str, Any] = {}
    for section, content in data.items():
        if section == "description":
            values["description"] = _value("", "description", "str", content)
            continue
        if section not in _SCHEMA:
            raise PlantFileError(f"unknown key {section!r} in plant file")
        if not isinstance(content, dict):
            raise PlantFileError(f"{section} must be a table")
        for key, raw in content.items():
            if key not in _SCHEMA[section]:
                raise PlantFileError(f"unknown key {section}.{key} in plant file")
            name, kind = _SCHEMA[section][key]
            values[name] = _value(section, key, kind, raw)
    for key in _REQUIRED_PLANT_KEYS:
        if key not in values:
            raise PlantFileError(f"plant.{key} is missing from the plant file")
    return PlantConfig(**values)


def load_plant(path: str | Path) -> PlantConfig:
    """Read a plant TOML file.

    Parameters
    ----------
    path : str or pathlib.Path
        The file.

    Raises
    ------
    drivers.errors.PlantFileError
        The file is missing, not TOML, or names an unknown key or a
        non-physical value.
    """
    path = Path(path)
    try:
        with path.open("rb") as file:
            raw = file.read(MAX_PLANT_FILE_BYTES + 1)
    except OSError as exc:
        raise PlantFileError(f"cannot read plant file {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_PLANT_FILE_BYTES:
        raise PlantFileError(f"plant file {path} is larger than {MAX_PLANT_FILE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PlantFileError(
            f"plant file {path} is not UTF-8 text (byte {exc.start}: {exc.reason})"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PlantFileError(f"plant file {path} is not valid TOML: {exc}") from None
    except RecursionError:
        raise PlantFileError(f"plant file {path} is nested too deeply") from None
    try:
        return plant_from_dict(data)
    except PlantFileError as exc:
        raise PlantFileError(f"{path}: {exc}") from exc


def shipped_plant_path(name: str) -> Path:
    """Path of a shipped plant file (``paper``, ``paper-load``, ``belt``, ``stiff``)."""
    path = Path(str(resources.files(PLANTS_PACKAGE).joinpath("plants").joinpath(f"{name}.toml")))
    if not path.is_file():
        raise PlantFileError(f"no shipped plant named {name!r}")
    return path


def shipped_plant_names() -> list[str]:
    """Names of the shipped plant files."""
    folder = Path(str(resources.files(PLANTS_PACKAGE).joinpath("plants")))
    return sorted(p.stem for p in folder.glob("*.toml"))


def default_plant() -> PlantConfig:
    """The paper's simulated plant (``plants/paper.toml``)."""
    return load_plant(shipped_plant_path(DEFAULT_PLANT_NAME))


def continuous_matrices(cfg: PlantConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Continuous state-space matrices of plant plus current loop.

    Returns
    -------
    a : ndarray, shape (6, 6)
    b : ndarray, shape (6, 2)
        Columns: torque command, load torque (N m).
    """
    jm, jl, ks, kv, p = cfg.jm, cfg.jl, cfg.ks, cfg.kv, cfg.current_loop_pole_rad_s
    a = np.zeros((6, 6))
    b = np.zeros((6, 2))
    a[0, 2] = 1.0  # theta_m' = omega_m
    a[1, 2], a[1, 3] = 1.0, -1.0  # twist' = omega_m - omega_l
    a[2, 1], a[2, 2], a[2, 3], a[2, 5] = -ks / jm, -kv / jm, kv / jm, 1.0 / jm
    a[3, 1], a[3, 2], a[3, 3] = ks / jl, kv / jl, -kv / jl
    b[3, 1] = -1.0 / jl
    a[4, 4] = -p  # current loop: m_em = p^2/(s+p)^2 * command
    b[4, 0] = p
    a[5, 4], a[5, 5] = p, -p
    return a, b


class DiscretePlant:
    """The plant for one control period with zero-order hold on both inputs.

    Parameters
    ----------
    cfg : PlantConfig
        The plant.

    Attributes
    ----------
    ad : ndarray, shape (6, 6)
    bd : ndarray, shape (6, 2)
        ``x[k+1] = ad x[k] + bd u[k]``.
    x : list of float, length 6
        The state (plain floats: a 6-state update is faster without numpy).
    """

    def __init__(self, cfg: PlantConfig) -> None:
        a, b = continuous_matrices(cfg)
        t = cfg.control_period_s
        aug = np.zeros((8, 8))
        aug[:6, :6] = a * t
        aug[:6, 6:] = b * t
        phi = scipy.linalg.expm(aug)
        self.ad: NDArray[np.float64] = phi[:6, :6]
        self.bd: NDArray[np.float64] = phi[:6, 6:]
        self.x: list[float] = [0.0] * 6
        #: ``x -> ad x + bd u`` on plain floats: ``step_state(x, torque_nm, load_nm)``
        #: returns the next state (the firmware's per-period call, one level less).
        self.step_state: StepFunction = _make_step(self.ad, self.bd)

    def reset(self) -> None:
        """Put the axis at rest at angle zero."""
        self.x = [0.0] * 6

    def step(self, torque_nm: float, load_torque_nm: float) -> None:
        """Advance one control period with the inputs held constant."""
        self.x = self.step_state(self.x, torque_nm, load_torque_nm)


StepFunction = Callable[[list[float], float, float], list[float]]


def _make_step(ad: NDArray[np.float64], bd: NDArray[np.float64]) -> StepFunction:
    """``x -> ad x + bd u`` unrolled on plain floats.

    Entries that are zero by the structure of the model are left out: the angle
    theta_m drives nothing, the current loop sees neither the mechanics nor the
    load torque. (A numpy matrix product costs several times more for 6 states.)
    """
    (a00, a01, a02, a03, a04, a05), (_, a11, a12, a13, a14, a15) = ad[0], ad[1]
    (_, a21, a22, a23, a24, a25), (_, a31, a32, a33, a34, a35) = ad[2], ad[3]
    a44, a45, a54, a55 = ad[4, 4], ad[4, 5], ad[5, 4], ad[5, 5]
    (b00, b01), (b10, b11), (b20, b21), (b30, b31) = bd[0], bd[1], bd[2], bd[3]
    b40, b50 = bd[4, 0], bd[5, 0]
    (a00, a01, a02, a03, a04, a05, a11, a12, a13, a14, a15) = map(
        float, (a00, a01, a02, a03, a04, a05, a11, a12, a13, a14, a15)
    )
    (a21, a22, a23, a24, a25, a31, a32, a33, a34, a35, a44, a45, a54, a55) = map(
        float, (a21, a22, a23, a24, a25, a31, a32, a33, a34, a35, a44, a45, a54, a55)
    )
    (b00, b01, b10, b11, b20, b21, b30, b31, b40, b50) = map(
        float, (b00, b01, b10, b11, b20, b21, b30, b31, b40, b50)
    )

    def step(x: list[float], u0: float, u1: float) -> list[float]:
        x0, x1, x2, x3, x4, x5 = x
        return [
            a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + a04 * x4 + a05 * x5 + b00 * u0 + b01 * u1,
            a11 * x1 + a12 * x2 + a13 * x3 + a14 * x4 + a15 * x5 + b10 * u0 + b11 * u1,
            a21 * x1 + a22 * x2 + a23 * x3 + a24 * x4 + a25 * x5 + b20 * u0 + b21 * u1,
            a31 * x1 + a32 * x2 + a33 * x3 + a34 * x4 + a35 * x5 + b30 * u0 + b31 * u1,
            a44 * x4 + a45 * x5 + b40 * u0,
            a54 * x4 + a55 * x5 + b50 * u0,
        ]

    return step
