"""Scenario files (config/scenarios/*.yaml): the schema, its defaults and its validation.

A scenario states the true plant, the nominal model the controller sees, limits, torque
bounds, reference, disturbance profile, encoder noise, discretization and controller settings.
Every key has a default except `name`; unknown keys are rejected (docs/controller.md,
"Scenario files").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from importlib import resources
from pathlib import Path

import numpy as np

from .controller import CONTROLLERS, ControllerSettings, Estimator
from .drive import DriveTiming
from .encoders import EncoderParams, VelocitySource
from .limits import Limits
from .load import LoadProfile
from .loader import build, load_yaml
from .nominal import Discretization, JointParams
from .plant import PlantParams


class ReferenceKind(str, Enum):
    SINE = "sine"  # offset + amplitude sin(2 pi frequency t + phase)
    HOLD = "hold"  # smooth (cosine) move from `offset` to `target` over rise_time from `start`


@dataclass(frozen=True)
class ReferenceSpec:
    kind: ReferenceKind = ReferenceKind.SINE
    amplitude: float = 0.55
    frequency: float = 0.5
    phase: float = 0.0
    offset: float = 0.0
    target: float = 0.0
    start: float = 0.0
    rise_time: float = 0.5

    def __post_init__(self) -> None:
        if self.frequency < 0:
            raise ValueError(f"frequency must be non-negative, got {self.frequency}")
        if not self.rise_time > 0:
            raise ValueError(f"rise_time must be positive, got {self.rise_time}")

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.kind is ReferenceKind.SINE:
            phase = 2 * math.pi * self.frequency * t + self.phase
            return self.offset + self.amplitude * np.sin(phase)
        s = np.clip((t - self.start) / self.rise_time, 0.0, 1.0)
        return self.offset + (self.target - self.offset) * 0.5 * (1 - np.cos(math.pi * s))


class ErrorReference(str, Enum):
    CLIPPED = "clipped"  # errors against the reference clipped to the limits (the default)
    RAW = "raw"


@dataclass(frozen=True)
class MetricsSpec:
    error_against: ErrorReference = ErrorReference.CLIPPED
    settle_band: float = 5.0e-3  # rad
    steady_window: float = 0.3  # s at the end of the run

    def __post_init__(self) -> None:
        if not (self.settle_band > 0 and self.steady_window > 0):
            raise ValueError("settle_band and steady_window must be positive")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    duration: float = 4.0  # s
    ts: float = 1.0e-3  # s; not in the paper: 1 kHz, well above the ~50 Hz flexible mode
    trials: int = 3
    seed: int = 1  # trial i uses seed + i
    discretization: Discretization = Discretization.ZOH
    controllers: tuple[str, ...] = ("sdc_mpc", "mpc", "lqr_cbf")
    plant: PlantParams = field(default_factory=PlantParams)
    nominal: JointParams = field(default_factory=JointParams)  # what the controller is given
    limits: Limits = field(default_factory=Limits)
    reference: ReferenceSpec = field(default_factory=ReferenceSpec)
    disturbance: LoadProfile = field(default_factory=LoadProfile)
    encoders: EncoderParams = field(default_factory=EncoderParams)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    metrics: MetricsSpec = field(default_factory=MetricsSpec)
    drive: DriveTiming = field(default_factory=DriveTiming)

    def __post_init__(self) -> None:
        if not self.ts > 0:
            raise ValueError(f"ts must be positive, got {self.ts}")
        if not self.duration > self.ts:
            raise ValueError(f"duration must exceed ts, got {self.duration}")
        if self.drive.latency_s > self.ts:
            raise ValueError(f"drive.latency_s must be at most ts = {self.ts}, got "
                             f"{self.drive.latency_s}")
        delay = self.controller.input_delay_s
        if delay is not None and delay > self.ts:
            raise ValueError(f"controller.input_delay_s must be at most ts = {self.ts}, got "
                             f"{delay}")
        if self.trials < 1:
            raise ValueError(f"trials must be at least 1, got {self.trials}")
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")
        for name in self.controllers:
            if name not in CONTROLLERS:
                raise ValueError(f"controllers: unknown controller {name!r}; choose from "
                                 f"{', '.join(CONTROLLERS)}")

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.ts))


def input_delay(s: Scenario) -> float:
    """The delay the controller models: its own setting, else what the drive implies."""
    delay = s.controller.input_delay_s
    return s.drive.input_delay(s.ts) if delay is None else delay


# Counts of encoder noise (std) above which the Kalman filter is the default estimator: up to
# a count is the high-precision encoders the paper's DOB is used with (the built-in 0.5).
KALMAN_NOISE_COUNTS = 1.0


def estimator(s: Scenario) -> Estimator:
    """The estimator the controller uses: its own setting, else the Kalman filter where the
    velocities are difference quotients of the counts or the encoders are noisier than
    KALMAN_NOISE_COUNTS, else the paper's DOB."""
    if s.controller.estimator is not None:
        return s.controller.estimator
    enc = s.encoders
    if (enc.velocity_source is VelocitySource.DIFFERENCE
            or enc.noise_counts > KALMAN_NOISE_COUNTS):
        return Estimator.KALMAN
    return Estimator.DOB


def load_scenario(path: str | Path) -> Scenario:
    data, source = load_yaml(path)
    return build(Scenario, data, source)


def scenario_dir() -> Path:
    """The built-in scenarios, shipped inside the package (config/scenarios links here)."""
    return Path(str(resources.files("sdc_hil") / "data" / "scenarios"))


def find_scenario(text: str) -> Scenario:
    """A scenario file, or the name of a built-in one (table2_group1, ...)."""
    path = Path(text)
    if not path.exists() and (scenario_dir() / f"{text}.yaml").exists():
        path = scenario_dir() / f"{text}.yaml"
    return load_scenario(path)
