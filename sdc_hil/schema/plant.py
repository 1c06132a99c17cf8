"""The true rig's mechanics (eqs. (8)-(9) of the paper): one type for the scenario's `plant:`,
the rig file's `plant:` and firmware_sim.plant.Plant. The controller never sees it; it is given
a nominal model of its own (core.model.JointParams)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .values import finite_non_negative, finite_positive, require, whole_at_least


@dataclass(frozen=True)
class PlantParams:
    """SI units; defaults: the paper's J_m, K_m, N_m with the friction of the built-in scenarios.

    The initial state is here, not an argument only, because a scenario or rig file states where
    its run starts (table2_group2 starts at -0.2 rad); Plant takes it as x0.
    """

    J_m: float = 0.54e-3  # motor rotor inertia, kg m^2
    I_m: float = 1.0e-3  # link inertia, kg m^2 (not in the paper: the order of J_m)
    K_m: float = 38.5  # joint stiffness, N m/rad
    N_m: float = 1.0  # gear ratio (theta = N_m q when undeflected)
    coulomb_motor: float = 0.01  # N m
    viscous_motor: float = 1.0e-3  # N m s/rad
    coulomb_link: float = 0.0  # N m
    viscous_link: float = 1.0e-3  # N m s/rad
    # Coulomb friction is F_c*tanh(v/friction_smoothing), not F_c*sign(v): a fixed-step RK4 across
    # a discontinuity loses its order and chatters around v = 0 (the sign flips every substep).
    # The smoothing must stay above what the step can integrate; Plant checks it. The default
    # lies below the encoder's velocity resolution.
    friction_smoothing: float = 1.0e-2  # rad/s
    substeps: int = 10  # RK4 substeps per sample period
    end_stops: tuple[float, float] | None = None  # link angles of the end stops, rad
    end_stop_stiffness: float = 1.0e3  # N m/rad: a 10 N m push goes 10 mrad into the stop
    end_stop_damping: float = 1.0  # N m s/rad
    initial_state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # theta, .., q_dot

    def __post_init__(self) -> None:
        for name in ("J_m", "I_m", "K_m", "N_m", "friction_smoothing"):
            finite_positive(name, getattr(self, name))
        for name in ("coulomb_motor", "viscous_motor", "coulomb_link", "viscous_link"):
            finite_non_negative(name, getattr(self, name))
        whole_at_least("substeps", self.substeps, 1)
        finite_positive("end_stop_stiffness", self.end_stop_stiffness)
        finite_non_negative("end_stop_damping", self.end_stop_damping)
        if self.end_stops is not None:
            lo, hi = self.end_stops
            require(math.isfinite(lo) and math.isfinite(hi) and lo < hi,
                    f"end_stops must be two finite angles, lower first, got {self.end_stops}")
        require(len(self.initial_state) == 4 and all(math.isfinite(v) for v in self.initial_state),
                f"initial_state must be four finite numbers, got {self.initial_state}")
