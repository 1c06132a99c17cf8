"""Joint-angle references the operator can set on the running daemon (rad, the CBF's angle).

Each is a callable of the loop's time t (s) that also says what it is (`describe`, for status)
and which angles it will ever ask for (`span`), so a reference beyond the soft limits is refused
before it is followed. Times are relative to `t0`, the cycle the reference was set in.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Reference(Protocol):
    def __call__(self, t: float) -> float: ...

    def describe(self) -> str: ...

    def span(self) -> tuple[float, float]:
        """The lowest and highest angle this reference will ask for."""
        ...


@dataclass(frozen=True)
class Hold:
    value: float

    def __call__(self, t: float) -> float:
        return self.value

    def describe(self) -> str:
        return f"hold {self.value:.4f} rad"

    def span(self) -> tuple[float, float]:
        return self.value, self.value


@dataclass(frozen=True)
class Jog:
    """From `start` to `target` at `speed` rad/s from t0 on, then hold the target."""

    start: float
    target: float
    speed: float
    t0: float

    def __call__(self, t: float) -> float:
        travel = self.speed * max(t - self.t0, 0.0)
        d = self.target - self.start
        return self.target if travel >= abs(d) else self.start + math.copysign(travel, d)

    def describe(self) -> str:
        return f"jog to {self.target:.4f} rad at {self.speed:.2f} rad/s"

    def span(self) -> tuple[float, float]:
        return min(self.start, self.target), max(self.start, self.target)


@dataclass(frozen=True)
class Sine:
    amplitude: float
    frequency: float  # Hz
    offset: float
    t0: float

    def __call__(self, t: float) -> float:
        return self.offset + self.amplitude * math.sin(2 * math.pi * self.frequency * (t - self.t0))

    def describe(self) -> str:
        return (f"sine {self.amplitude:.4f} rad at {self.frequency:g} Hz about "
                f"{self.offset:.4f} rad")

    def span(self) -> tuple[float, float]:
        a = abs(self.amplitude)
        return self.offset - a, self.offset + a


@dataclass(frozen=True, eq=False)  # eq=False: arrays do not compare to one bool
class Trajectory:
    """Angles at times t from t0 on, linearly interpolated; before the first point the first
    angle, after the last the last one (service/command/trajectory.py reads them from a file)."""

    t: np.ndarray
    angle: np.ndarray
    t0: float = 0.0
    source: str = "trajectory"

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def __call__(self, t: float) -> float:
        return float(np.interp(t - self.t0, self.t, self.angle))

    def describe(self) -> str:
        return f"{self.source} ({len(self.t)} points over {self.duration:g} s)"

    def span(self) -> tuple[float, float]:
        return float(self.angle.min()), float(self.angle.max())


class Scripted:
    """A scenario's reference, followed from the start when the daemon is told to (`start:
    scenario`). Its span is not checked: the scenario file asks for it, and the CBF keeps the
    joint inside the limits whatever it asks (Table 1 aims beyond them on purpose)."""

    def __init__(self, reference: Callable[[float], float], name: str) -> None:
        self._reference = reference
        self._name = name

    def __call__(self, t: float) -> float:
        return float(self._reference(t))

    def describe(self) -> str:
        return f"scenario {self._name}"

    def span(self) -> tuple[float, float]:
        return -math.inf, math.inf
