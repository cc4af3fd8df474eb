"""The two-mass model: motor inertia, load inertia, a compliant shaft.

Formulas from Vukosavic & Stojic 1998 (see shared seed notes). This module
holds the model type every other part agrees on; fitting it to a measured
frequency response lives here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class TwoMassParams:
    """Physical parameters of a two-mass system, SI units.

    Attributes
    ----------
    jm : float
        Motor-side inertia, kg m^2.
    jl : float
        Load-side inertia, kg m^2.
    ks : float
        Shaft stiffness, N m/rad.
    kv : float
        Shaft viscous damping, N m s/rad.
    """

    jm: float
    jl: float
    ks: float
    kv: float

    def __post_init__(self) -> None:
        for name in ("jm", "jl", "ks"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.kv) and self.kv >= 0.0):
            raise ValueError(f"kv must be non-negative and finite, got {self.kv!r}")

    @property
    def j_total(self) -> float:
        """Total inertia Jm + Jl, kg m^2."""
        return self.jm + self.jl

    @property
    def omega_p_rad_s(self) -> float:
        """Resonance (pole) frequency sqrt(Ks (Jm+Jl)/(Jm Jl)), rad/s."""
        return math.sqrt(self.ks * self.j_total / (self.jm * self.jl))

    @property
    def zeta_p(self) -> float:
        """Damping ratio of the resonant poles."""
        return self.kv / 2.0 * math.sqrt(self.j_total / (self.ks * self.jm * self.jl))

    @property
    def omega_z_rad_s(self) -> float:
        """Antiresonance (zero of the motor-side response) frequency sqrt(Ks/Jl), rad/s."""
        return math.sqrt(self.ks / self.jl)

    @property
    def zeta_z(self) -> float:
        """Damping ratio of the antiresonant zeros."""
        return self.kv / 2.0 * math.sqrt(1.0 / (self.ks * self.jl))

    @property
    def resonance_hz(self) -> float:
        """Resonance frequency, Hz."""
        return self.omega_p_rad_s / (2.0 * math.pi)

    @property
    def antiresonance_hz(self) -> float:
        """Antiresonance frequency, Hz."""
        return self.omega_z_rad_s / (2.0 * math.pi)

    @property
    def t_osc_s(self) -> float:
        """Period of the torsional oscillation 2 pi / omega_p, s."""
        return 2.0 * math.pi / self.omega_p_rad_s

    @property
    def resonance_ratio(self) -> float:
        """Rr = omega_p / omega_z = sqrt(1 + Jl/Jm)."""
        return math.sqrt(1.0 + self.jl / self.jm)

    def motor_speed_tf(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Motor speed per electromagnetic torque Wm(s), (rad/s)/(N m).

        Parameters
        ----------
        s : array_like of complex, shape (n,)
            Laplace variable, rad/s (``1j * omega`` for a frequency response).
        """
        s = np.asarray(s, dtype=complex)
        num = self.jl * s**2 + self.kv * s + self.ks
        den = s * (self.jm * self.jl * s**2 + self.kv * self.j_total * s + self.ks * self.j_total)
        return np.asarray(num / den, dtype=np.complex128)

    def load_speed_tf(self, s: ArrayLike) -> NDArray[np.complex128]:
        """Load speed per electromagnetic torque Wl(s), (rad/s)/(N m).

        Parameters
        ----------
        s : array_like of complex, shape (n,)
            Laplace variable, rad/s.
        """
        s = np.asarray(s, dtype=complex)
        num = self.kv * s + self.ks
        den = s * (self.jm * self.jl * s**2 + self.kv * self.j_total * s + self.ks * self.j_total)
        return np.asarray(num / den, dtype=np.complex128)

    @classmethod
    def from_modal(
        cls, j_total: float, resonance_hz: float, resonance_ratio: float, zeta_p: float
    ) -> TwoMassParams:
        """Build the parameters from total inertia, resonance, Rr and pole damping."""
        if resonance_ratio <= 1.0:
            raise ValueError(f"resonance_ratio must exceed 1, got {resonance_ratio!r}")
        jl_over_jm = resonance_ratio**2 - 1.0
        jm = j_total / (1.0 + jl_over_jm)
        jl = j_total - jm
        omega_p = 2.0 * math.pi * resonance_hz
        ks = omega_p**2 * jm * jl / j_total
        kv = 2.0 * zeta_p * math.sqrt(ks * jm * jl / j_total)
        return cls(jm=jm, jl=jl, ks=ks, kv=kv)
