"""Joint limits: one type for the angle band wherever it appears (a scenario's limits, the
rig's hard limits in the daemon config, the operator's soft limits and their file, the
supervisor's), and the controller's limits, which are that band plus the drive's torque bounds.

Limits extends AngleLimits rather than holding one, so a scenario's `limits:` stays one flat
mapping (lower, upper, torque_min, torque_max) and a Limits is usable wherever a band is.
"""

from __future__ import annotations

from dataclasses import dataclass

from .values import band


@dataclass(frozen=True)
class AngleLimits:
    """Joint (gear-output) angles, rad: the CBF's output y = theta / N_m. Infinite bounds are
    accepted (a loop whose controller knows no limits); files give finite numbers only."""

    lower: float = -0.5
    upper: float = 0.5

    def __post_init__(self) -> None:
        band(self.lower, self.upper)  # NaN fails too

    @property
    def angle(self) -> AngleLimits:
        """The band alone (of a Limits: without its torque bounds)."""
        return AngleLimits(self.lower, self.upper)

    def contains(self, lower: float, upper: float) -> bool:
        return self.lower <= lower and upper <= self.upper


@dataclass(frozen=True)
class Limits(AngleLimits):
    """The controller's: the angle band and the torque bounds of the drive, N m."""

    torque_min: float = -12.0
    torque_max: float = 12.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.torque_min < self.torque_max:
            raise ValueError(f"torque_min {self.torque_min} must be below torque_max "
                             f"{self.torque_max}")
