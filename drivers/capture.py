"""The per-SYNC samples of one experiment, as numpy arrays.

Sample ``k`` holds what the drive sent in its TPDOs on SYNC ``k``: the
measurement at ``t_k`` and the setpoints it latched at SYNC ``k`` (applied from
``t_k`` on), see drivers/virtual/OBJECTS.md, "Timing of one SYNC cycle".
Lost cycles keep their slot: their values are NaN (0 for the statusword) and
``lost[k]`` is True.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.errors import ExperimentError

FloatArray = NDArray[np.float64]
_OPTIONAL = ("load_speed_rad_s", "position_rad", "load_torque_nm")
_REQUIRED = (
    "t_s",
    "torque_offset_nm",
    "target_velocity_rad_s",
    "target_torque_nm",
    "torque_demand_nm",
    "speed_rad_s",
)


@dataclass(frozen=True)
class Capture:
    """The samples of one experiment, one per SYNC cycle.

    Attributes
    ----------
    sample_period_s : float
        SYNC period (the drive's 0x1006), s.
    mode : str
        ``"velocity"`` or ``"torque"``.
    t_s : ndarray, shape (n,)
        Sample times ``k * sample_period_s``, s.
    torque_offset_nm : ndarray, shape (n,)
        Torque offset applied (injected after the compensator), after clamping, N m.
    target_velocity_rad_s : ndarray, shape (n,)
        Target velocity applied, rad/s.
    target_torque_nm : ndarray, shape (n,)
        Target torque applied (torque mode), after clamping, N m.
    torque_demand_nm : ndarray, shape (n,)
        Torque demand reported by the drive at ``t_k``, N m.
    speed_rad_s : ndarray, shape (n,)
        Measured speed (feedback side, velocity actual value), rad/s.
    statusword : ndarray of uint16, shape (n,)
        CiA 402 statusword per sample (0 where lost).
    lost : ndarray of bool, shape (n,)
        True where the cycle's TPDOs did not all arrive in time.
    load_speed_rad_s, position_rad, load_torque_nm : ndarray, shape (n,), or None
        Load speed (rad/s), motor position (rad) and load torque applied
        (N m), where the profile maps them.
    inputs_echoed : bool
        True when the applied setpoints are the drive's own echo (fixed-period
        mode), False when they are what the host sent in lockstep.
    """

    sample_period_s: float
    mode: str
    t_s: FloatArray
    torque_offset_nm: FloatArray
    target_velocity_rad_s: FloatArray
    target_torque_nm: FloatArray
    torque_demand_nm: FloatArray
    speed_rad_s: FloatArray
    statusword: NDArray[np.uint16]
    lost: NDArray[np.bool_]
    load_speed_rad_s: FloatArray | None = None
    position_rad: FloatArray | None = None
    load_torque_nm: FloatArray | None = None
    inputs_echoed: bool = False

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and value.shape != (n,):
                raise ExperimentError(f"capture array {f.name} has shape {value.shape}, not ({n},)")

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def lost_count(self) -> int:
        """Number of lost cycles."""
        return int(np.count_nonzero(self.lost))

    @property
    def lost_fraction(self) -> float:
        """Lost cycles per cycle (0 for an empty capture)."""
        return self.lost_count / len(self) if len(self) else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Arrays and scalars by name, for the archive (``None`` entries left out)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Capture:
        """Inverse of :meth:`to_dict` (arrays may be lists)."""
        missing = [
            k for k in (*_REQUIRED, "sample_period_s", "statusword", "lost") if k not in data
        ]
        if missing:
            raise ExperimentError(f"capture data lacks {', '.join(missing)}")
        kwargs: dict[str, Any] = {
            "sample_period_s": float(data["sample_period_s"]),
            "mode": str(data.get("mode", "velocity")),
            "statusword": np.asarray(data["statusword"], dtype=np.uint16),
            "lost": np.asarray(data["lost"], dtype=bool),
            "inputs_echoed": bool(data.get("inputs_echoed", False)),
        }
        for k in _REQUIRED:
            kwargs[k] = np.asarray(data[k], dtype=np.float64)
        for k in _OPTIONAL:
            if data.get(k) is not None:
                kwargs[k] = np.asarray(data[k], dtype=np.float64)
        return cls(**kwargs)
