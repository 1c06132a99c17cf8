"""The one controller interface: `step(measurement, reference) -> torque` plus diagnostics.

A controller must never raise into the loop (conventions 7): a non-finite measurement or a
failure inside the step gives the defined fallback torque, and is counted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from sdc_hil.schema.limits import Limits

from .model import N_JOINT, DiscreteModel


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
    d_hat: np.ndarray = field(default_factory=lambda: np.zeros(2))  # may be a live buffer: copy it


@dataclass(slots=True)
class Counters:
    steps: int = 0
    solver_failures: int = 0
    slack_steps: int = 0
    bad_measurements: int = 0


SLACK_ACTIVE = 1e-7  # rad: a slack above this means the soft CBF was relaxed at that step


class Controller:
    """A subclass sets `model` and `limits` when it has them; the loop reads both."""

    name: str
    # The model it predicts with: the loop's stand-in for a missed sample and the joint angle
    # y = C x come from it. None: the loop holds the last state and takes the link angle.
    model: DiscreteModel | None = None
    # The bounds it enforces: the loop's default soft limits. None: it knows no angle limits.
    limits: Limits | None = None

    def __init__(self, name: str, states: int = N_JOINT) -> None:
        self.name = name
        self.info = StepInfo()
        self.counters = Counters()
        self._last_u = 0.0
        # step() copies each measurement here and hands this array to _compute; a subclass may
        # replace it by a view into its own work vector to save a copy. A delayed model's
        # states (model.n) include the torque in flight, which step() puts after the four.
        self._x = np.zeros(states)

    def reset(self) -> None:
        self.info = StepInfo()
        self.counters = Counters()
        self._last_u = 0.0

    def set_angle_limits(self, lower: float, upper: float) -> None:
        """New joint-angle bounds (the operator's soft limits) from the next step on; a no-op for
        a controller without `limits`."""
        if self.limits is not None:
            self.limits = replace(self.limits, lower=lower, upper=upper)

    def applied(self, u: float) -> None:
        """The loop applied u instead of the last step's torque (a stop or disable fades it): a
        controller with state driven by its input (the DOB) takes the difference in."""
        self._last_u = u

    def step(self, measurement: np.ndarray, reference: float) -> float:
        """Torque command for the measured state [theta, theta_dot, q, q_dot] and reference."""
        t0 = time.perf_counter()
        info = self.info
        info.fallback = False
        info.slack = 0.0
        counters = self.counters
        counters.steps += 1
        x = self._x
        try:
            # len() rejects scalars and keeps a length-1 sequence from broadcasting; the copy
            # rejects any other shape and anything not numeric.
            good = len(measurement) == N_JOINT
            if good:
                x[:N_JOINT] = measurement
                if x.shape[0] > N_JOINT:  # a delayed model: the torque still in flight
                    x[N_JOINT] = self._last_u
        except (TypeError, ValueError):
            good = False
        # Per element on a list of 4 floats: a fraction of the cost of np.isfinite(x).all().
        if good and all(map(math.isfinite, x.tolist())) and math.isfinite(reference):
            u = self._compute(x, float(reference), info)
            counters.solver_failures += info.fallback
        else:
            # A bad sample must not reach the solver (PIQP keeps stale data silently).
            counters.bad_measurements += 1
            info.status = "bad_measurement"
            info.fallback = True
            u = self._last_u
        if info.slack > SLACK_ACTIVE:
            counters.slack_steps += 1
        if not math.isfinite(u):
            u = 0.0
        self._last_u = u
        info.step_time = time.perf_counter() - t0
        return u

    def _compute(self, x: np.ndarray, reference: float, info: StepInfo) -> float:
        """The torque for a finite measurement x (the array self._x) and a finite reference."""
        raise NotImplementedError
