"""The one controller interface: `step(measurement, reference) -> torque` plus diagnostics.

A controller must never raise into the loop (conventions 7): a non-finite measurement or a
failure inside the step gives the defined fallback torque, and is counted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass(slots=True)
class StepInfo:
    """Diagnostics of the last step (reused between steps: copy what you keep)."""

    status: str = ""
    fallback: bool = False
    slack: float = 0.0
    margin: float = 0.0
    h_upper: float = math.nan
    h_lower: float = math.nan
    solve_time: float = 0.0
    step_time: float = 0.0
    d_hat: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass(slots=True)
class Counters:
    steps: int = 0
    solver_failures: int = 0
    slack_steps: int = 0
    bad_measurements: int = 0


SLACK_ACTIVE = 1e-7  # rad: a slack above this means the soft CBF was relaxed at that step


class Controller:
    name: str

    def __init__(self, name: str) -> None:
        self.name = name
        self.info = StepInfo()
        self.counters = Counters()
        self._last_u = 0.0

    def reset(self) -> None:
        self.info = StepInfo()
        self.counters = Counters()
        self._last_u = 0.0

    def step(self, measurement: np.ndarray, reference: float) -> float:
        """Torque command for the measured state [theta, theta_dot, q, q_dot] and reference."""
        t0 = time.perf_counter()
        info = self.info
        info.fallback = False
        info.slack = 0.0
        self.counters.steps += 1
        x = np.asarray(measurement, dtype=float)
        if x.shape != (4,) or not np.isfinite(x).all() or not math.isfinite(reference):
            # A bad sample must not reach the solver (PIQP keeps stale data silently).
            self.counters.bad_measurements += 1
            info.status = "bad_measurement"
            info.fallback = True
            u = self._last_u
        else:
            u = self._compute(x, float(reference), info)
        if info.fallback:
            self.counters.solver_failures += info.status != "bad_measurement"
        if info.slack > SLACK_ACTIVE:
            self.counters.slack_steps += 1
        if not math.isfinite(u):
            u = 0.0
        self._last_u = u
        info.step_time = time.perf_counter() - t0
        return u

    def _compute(self, x: np.ndarray, reference: float, info: StepInfo) -> float:
        raise NotImplementedError
