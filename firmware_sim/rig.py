"""Rig files: the true plant, encoders, load profile and drive settings of one emulated rig.

Built and validated in one place by :func:`sdc_hil.schema.loader.build` (frozen dataclasses, unknown
keys rejected, one-line errors naming file and key). Every key has a default, so
``RigConfig()`` is the paper's rig with ideal encoders and code (tests, the lockstep runner) can
build one from keyword arguments. The plant, encoder and load types are the scenario's own
(sdc_hil.schema). Example: ``config/rig.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from firmware_sim.drive import DriveConfig
from firmware_sim.plant import Encoders, Plant
from sdc_hil.bus.frames import FrameIds
from sdc_hil.schema import values
from sdc_hil.schema.encoders import EncoderParams
from sdc_hil.schema.load import LoadProfile
from sdc_hil.schema.loader import build, load_yaml
from sdc_hil.schema.plant import PlantParams


@dataclass(frozen=True)
class RigConfig:
    plant: PlantParams = field(default_factory=PlantParams)
    encoders: EncoderParams = field(default_factory=EncoderParams.ideal)
    # A rig file's load step starts at 0 s unless it says when (a scenario's at 1.6 s).
    load: LoadProfile = field(default_factory=lambda: LoadProfile(time=0.0))
    drive: DriveConfig = field(default_factory=DriveConfig)
    ts: float = 1.0e-3  # s, nominal sample time: one plant step per SYNC in lockstep
    seed: int | None = 0  # encoder noise; fault injection draws from a stream derived from it
    node_id: int = 1  # CANopen node id

    def __post_init__(self) -> None:
        values.finite_positive("ts", self.ts)
        values.node_id("node_id", self.node_id)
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

    @property
    def ids(self) -> FrameIds:
        return FrameIds(self.node_id)

    def make_plant(self) -> Plant:
        return Plant(self.plant, self.ts, x0=self.plant.initial_state)

    def make_encoders(self) -> Encoders:
        return Encoders(self.encoders, self.ts, seed=self.seed)
