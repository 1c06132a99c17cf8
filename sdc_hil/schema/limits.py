"""Joint limits: one type for the angle band wherever it appears (a scenario's limits, the
rig's hard limits in the daemon config, the operator's soft limits and their file, the
supervisor's), and the controller's limits, which are that band plus the drive's torque bounds.

Limits extends AngleLimits rather than holding one, so a scenario's `limits:` stays one flat
mapping (lower, upper, output, torque_min, torque_max) and a Limits is usable wherever a band is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from .values import band


class LimitOutput(str, Enum):
    """Which angle the band bounds (and the controller tracks). Both are joint angles, rad."""

    LINK = "link"  # the link angle q: what hits an end stop; tracked as the joint angle
    MOTOR = "motor"  # the motor angle over the gear theta / N_m: the paper's output
    BOTH = "both"  # both bounded, the link tracked

    @property
    def bounds_link(self) -> bool:
        return self is not LimitOutput.MOTOR

    @property
    def bounds_motor(self) -> bool:
        return self is not LimitOutput.LINK

    @property
    def tracked(self) -> LimitOutput:
        """The angle the references and the tracking error are about."""
        return LimitOutput.MOTOR if self is LimitOutput.MOTOR else LimitOutput.LINK


@dataclass(frozen=True)
class AngleLimits:
    """Joint angles, rad, of the output `output` names: the link angle q or the motor angle
    over the gear theta / N_m (the paper's; a scenario's default, so the paper's tables keep
    it). Infinite bounds are accepted (a loop whose controller knows no limits); files give
    finite numbers only."""

    lower: float = -0.5
    upper: float = 0.5
    # Keyword-only: Limits(lower, upper, torque_min, torque_max) stays positional.
    output: LimitOutput = field(default=LimitOutput.MOTOR, kw_only=True)

    def __post_init__(self) -> None:
        band(self.lower, self.upper)  # NaN fails too

    @property
    def angle(self) -> AngleLimits:
        """The band alone (of a Limits: without its torque bounds)."""
        return AngleLimits(self.lower, self.upper, output=self.output)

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
