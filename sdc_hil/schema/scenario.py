"""Scenario files (config/scenarios/*.yaml): the schema, its defaults and its validation.

A scenario states the true plant, the nominal model the controller sees, limits, torque
bounds, reference, disturbance profile, encoder noise, discretization and controller settings.
Every key has a default except `name`; unknown keys are rejected (see README, "Scenario files").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from sdc_hil.core.controller import Controller
from sdc_hil.core.model import Discretization, JointParams, discretize
from sdc_hil.core.registry import FACTORIES, make_controller

from .controller import ControllerSettings, Limits
from .drive import DriveTiming
from .loader import build, load_yaml


@dataclass(frozen=True)
class PlantSpec:
    """The true rig (firmware_sim.plant.PlantParams); defaults: the paper's J_m, K_m, N_m."""

    J_m: float = 0.54e-3
    I_m: float = 1.0e-3  # not in the paper (paper-notes): same order as J_m
    K_m: float = 38.5
    N_m: float = 1.0
    coulomb_motor: float = 0.01  # N m
    viscous_motor: float = 1.0e-3  # N m s/rad
    coulomb_link: float = 0.0
    viscous_link: float = 1.0e-3
    friction_smoothing: float = 1.0e-2  # rad/s, below the encoder's velocity resolution
    substeps: int = 10
    initial_state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("J_m", "I_m", "K_m", "N_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("coulomb_motor", "viscous_motor", "coulomb_link", "viscous_link"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not self.friction_smoothing > 0:
            raise ValueError(f"friction_smoothing must be positive, got {self.friction_smoothing}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be at least 1, got {self.substeps}")


@dataclass(frozen=True)
class NominalSpec:
    """The model the controller is given: only J_0 differs from the truth by default."""

    J_0: float = 0.70e-3
    I_m: float = 1.0e-3
    K_m: float = 38.5
    N_m: float = 1.0

    def params(self) -> JointParams:
        return JointParams(J_0=self.J_0, I_m=self.I_m, K_m=self.K_m, N_m=self.N_m)

    def __post_init__(self) -> None:
        self.params()  # validates


@dataclass(frozen=True)
class LimitsSpec:
    lower: float = -0.5  # rad, joint (gear-output) angle
    upper: float = 0.5
    torque_min: float = -12.0  # N m
    torque_max: float = 12.0

    def limits(self) -> Limits:
        return Limits(self.lower, self.upper, self.torque_min, self.torque_max)

    def __post_init__(self) -> None:
        self.limits()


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


class DisturbanceKind(str, Enum):
    NONE = "none"
    STEP = "step"  # magnitude from `time` on (for `duration` seconds if > 0, else to the end)


class Channel(str, Enum):
    LINK = "link"  # the load motor on the link side (the paper's 6.66 N m)
    MOTOR = "motor"


@dataclass(frozen=True)
class DisturbanceSpec:
    kind: DisturbanceKind = DisturbanceKind.NONE
    time: float = 1.6
    magnitude: float = 0.0  # N m
    duration: float = 0.0
    channel: Channel = Channel.LINK

    def __post_init__(self) -> None:
        if self.time < 0 or self.duration < 0:
            raise ValueError("disturbance time and duration must be non-negative")

    def torque(self, t: float) -> float:
        if self.kind is DisturbanceKind.NONE or t < self.time:
            return 0.0
        if self.duration > 0 and t >= self.time + self.duration:
            return 0.0
        return self.magnitude


class VelocitySource(str, Enum):
    TRACKING = "tracking"  # the drive's high-rate estimate (see firmware_sim.plant.EncoderParams)
    DIFFERENCE = "difference"  # backward difference of the sampled counts


@dataclass(frozen=True)
class EncoderSpec:
    motor_counts_per_rev: int = 2**17
    link_counts_per_rev: int = 2**17
    noise_counts: float = 0.5  # std of Gaussian noise in counts, before quantization
    velocity_filter_hz: float = 0.0  # the drive's velocity low-pass; 0 = none
    velocity_source: VelocitySource = VelocitySource.TRACKING
    velocity_noise: float = 0.02  # rad/s, std of the drive's tracking estimate

    def __post_init__(self) -> None:
        if self.motor_counts_per_rev < 1 or self.link_counts_per_rev < 1:
            raise ValueError("encoder counts per revolution must be at least 1")
        if self.noise_counts < 0 or self.velocity_filter_hz < 0 or self.velocity_noise < 0:
            raise ValueError("noise_counts, velocity_filter_hz, velocity_noise must be >= 0")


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
    ts: float = 1.0e-3  # s (not in the paper: 1 kHz, paper-notes)
    trials: int = 3
    seed: int = 1  # trial i uses seed + i
    discretization: Discretization = Discretization.ZOH
    controllers: tuple[str, ...] = ("sdc_mpc", "mpc", "lqr_cbf")
    plant: PlantSpec = field(default_factory=PlantSpec)
    nominal: NominalSpec = field(default_factory=NominalSpec)
    limits: LimitsSpec = field(default_factory=LimitsSpec)
    reference: ReferenceSpec = field(default_factory=ReferenceSpec)
    disturbance: DisturbanceSpec = field(default_factory=DisturbanceSpec)
    encoders: EncoderSpec = field(default_factory=EncoderSpec)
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
            if name not in FACTORIES:
                raise ValueError(
                    f"controllers: unknown controller {name!r}; choose from {', '.join(FACTORIES)}"
                )

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.ts))

    def with_overrides(self, **changes: Any) -> Scenario:
        return replace(self, **changes)


def scenario_controller(s: Scenario, name: str) -> Controller:
    """The named controller on the scenario's nominal model, limits and settings."""
    model = discretize(s.nominal.params(), s.ts, s.discretization, input_delay(s))
    return make_controller(name, model, s.controller, s.limits.limits())


def input_delay(s: Scenario) -> float:
    """The delay the controller models: its own setting, else what the drive implies."""
    delay = s.controller.input_delay_s
    return s.drive.input_delay(s.ts) if delay is None else delay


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
