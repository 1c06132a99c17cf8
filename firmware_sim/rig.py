"""Rig files: the true plant, encoders, load profile and drive settings of one emulated rig.

Built and validated in one place by :func:`sdc_hil.schema.loader.build` (frozen dataclasses, unknown
keys rejected, one-line errors naming file and key). Every key has a default, so
``RigConfig()`` is the paper's rig and code (tests, the lockstep runner) can build one from
keyword arguments. Example: ``config/rig.yaml``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import Enum
from pathlib import Path
from typing import Any

from firmware_sim.drive import DriveConfig
from firmware_sim.plant import EncoderParams, Encoders, Plant, PlantParams
from sdc_hil.bus.frames import FrameIds
from sdc_hil.schema.loader import build, load_yaml


@dataclass(frozen=True)
class PlantConfig:
    """The fields of :class:`~firmware_sim.plant.PlantParams` plus the initial state.

    Defaults are the paper's J_m, K_m, N_m with the friction of the built-in scenarios.
    """

    J_m: float = 0.54e-3
    I_m: float = 1.0e-3
    K_m: float = 38.5
    N_m: float = 1.0
    coulomb_motor: float = 0.01
    viscous_motor: float = 1.0e-3
    coulomb_link: float = 0.0
    viscous_link: float = 1.0e-3
    friction_smoothing: float = 1.0e-2
    substeps: int = 10
    end_stops: tuple[float, float] | None = None
    end_stop_stiffness: float = 1.0e3
    end_stop_damping: float = 1.0
    initial_state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self.params()  # PlantParams validates; its messages start with the field name
        if not all(math.isfinite(v) for v in self.initial_state):
            raise ValueError(f"initial_state must be finite, got {self.initial_state}")

    def params(self) -> PlantParams:
        names = [f.name for f in fields(PlantParams)]
        return PlantParams(**{name: getattr(self, name) for name in names})


class LoadKind(str, Enum):
    NONE = "none"
    STEP = "step"  # magnitude from `time` on, for `duration` s if > 0, else to the end


class LoadChannel(str, Enum):
    LINK = "link"  # the load motor on the link (Gamma_q)
    MOTOR = "motor"  # added to the motor torque


@dataclass(frozen=True)
class LoadProfile:
    """The load motor's torque over plant time; a LOAD_CMD frame overrides it."""

    kind: LoadKind = LoadKind.NONE
    time: float = 0.0  # s
    magnitude: float = 0.0  # N m
    duration: float = 0.0  # s, 0 = to the end
    channel: LoadChannel = LoadChannel.LINK

    def __post_init__(self) -> None:
        for name in ("time", "duration"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")

    def torque(self, t: float) -> float:
        """Load torque at plant time t (the same rule as the scenario's disturbance)."""
        if self.kind is LoadKind.NONE or t < self.time:
            return 0.0
        if self.duration > 0.0 and t >= self.time + self.duration:
            return 0.0
        return self.magnitude


@dataclass(frozen=True)
class RigConfig:
    plant: PlantConfig = field(default_factory=PlantConfig)
    encoders: EncoderParams = field(default_factory=EncoderParams)
    load: LoadProfile = field(default_factory=LoadProfile)
    drive: DriveConfig = field(default_factory=DriveConfig)
    ts: float = 1.0e-3  # s, nominal sample time: one plant step per SYNC in lockstep
    seed: int | None = 0  # encoder noise; fault injection draws from a stream derived from it
    node_id: int = 1  # CANopen node id, 1..127

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ts) and self.ts > 0.0):
            raise ValueError(f"ts must be finite and > 0, got {self.ts!r}")
        if isinstance(self.node_id, bool) or not 1 <= self.node_id <= 127:
            raise ValueError(f"node_id must be in 1..127, got {self.node_id!r}")
        if self.drive.latency_s > self.ts:  # where in the period a command lands
            raise ValueError(
                f"drive: latency_s must be <= ts ({self.ts!r} s), got {self.drive.latency_s!r}"
            )
        try:
            self.make_plant()  # friction stiffness against the step depends on ts
        except ValueError as exc:
            raise ValueError(f"plant: {exc}") from None

    @classmethod
    def from_file(cls, path: str | Path) -> RigConfig:
        """Load a rig file; raises ConfigError naming the file, key and reason."""
        data, source = load_yaml(path)
        return build(cls, data, source)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<rig>") -> RigConfig:
        return build(cls, data, source)

    @property
    def ids(self) -> FrameIds:
        return FrameIds(self.node_id)

    def make_plant(self) -> Plant:
        return Plant(self.plant.params(), self.ts, x0=self.plant.initial_state)

    def make_encoders(self) -> Encoders:
        return Encoders(self.encoders, self.ts, seed=self.seed)
