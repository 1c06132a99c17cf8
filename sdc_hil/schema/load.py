"""The load motor's torque over time: one type for the scenario's `disturbance:` and the rig
file's `load:`, and the one rule for its torque at time t."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from .values import finite_non_negative


class LoadKind(str, Enum):
    NONE = "none"
    STEP = "step"  # magnitude from `time` on, for `duration` s if > 0, else to the end


class LoadChannel(str, Enum):
    LINK = "link"  # the load motor on the link (Gamma_q; the paper's 6.66 N m)
    MOTOR = "motor"  # added to the motor torque


@dataclass(frozen=True)
class LoadProfile:
    """On an emulated rig a LOAD_CMD frame overrides it."""

    kind: LoadKind = LoadKind.NONE
    time: float = 1.6  # s (the paper's Table 2 step)
    magnitude: float = 0.0  # N m
    duration: float = 0.0  # s, 0 = to the end
    channel: LoadChannel = LoadChannel.LINK
    # s: the torque ramps linearly from 0 to magnitude over this time (a load motor's or a
    # payload's torque rise); 0 = a step. A held link cannot answer a step toward its limit
    # in time (docs/controller.md, "Link-side limits").
    rise_time: float = 0.0

    def __post_init__(self) -> None:
        for name in ("time", "duration", "rise_time"):
            finite_non_negative(name, getattr(self, name))

    def torque(self, t: float) -> float:
        """Load torque at time t, N m."""
        if self.kind is LoadKind.NONE or t < self.time:
            return 0.0
        if self.duration > 0.0 and t >= self.time + self.duration:
            return 0.0
        if self.rise_time > 0.0 and t < self.time + self.rise_time:
            return self.magnitude * (t - self.time) / self.rise_time
        return self.magnitude
