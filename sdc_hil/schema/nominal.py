"""The nominal model the controller is given, and how it is discretized.

Only the nominal parameters (J_0, I_m, K_m, N_m) reach the controller; the true ones belong to
the plant (schema/plant.py). By default only J_0 differs from the truth (0.70e-3 against the
rig's 0.54e-3 kg m^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from . import values


class Discretization(str, Enum):
    EULER = "euler"  # eq. (16): reproduces the paper, unstable for this plant
    ZOH = "zoh"  # exact zero-order hold: neutral, the default


@dataclass(frozen=True)
class JointParams:
    """Nominal model parameters, SI units (a scenario's `nominal:` section)."""

    J_0: float = 0.70e-3  # nominal motor inertia, kg m^2
    I_m: float = 1.0e-3  # link inertia, kg m^2
    K_m: float = 38.5  # joint stiffness, N m/rad
    N_m: float = 1.0  # gear ratio

    def __post_init__(self) -> None:
        for name in ("J_0", "I_m", "K_m", "N_m"):
            values.finite_positive(name, getattr(self, name))

    @property
    def mode_frequency(self) -> float:
        """Undamped flexible-mode frequency, rad/s (about 331 rad/s for the paper's rig)."""
        return math.sqrt(self.K_m / (self.J_0 * self.N_m**2) + self.K_m / self.I_m)
