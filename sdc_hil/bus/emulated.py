"""The emulated rig of a scenario: its true plant, encoders and load profile as a RigConfig."""

from __future__ import annotations

from dataclasses import asdict, fields
from enum import Enum
from pathlib import Path
from typing import Any

import yaml

from firmware_sim.plant import EncoderParams
from firmware_sim.rig import LoadChannel, LoadKind, LoadProfile, PlantConfig, RigConfig
from sdc_hil.fileio import write_text_atomic
from sdc_hil.schema.scenario import Scenario


def rig_of(s: Scenario, seed: int, **overrides: Any) -> RigConfig:
    p, e, d = s.plant, s.encoders, s.disturbance
    # The scenario's plant has no end stops (the paper's runs stay inside their limits).
    plant = PlantConfig(**{f.name: getattr(p, f.name) for f in fields(PlantConfig)
                           if hasattr(p, f.name)})
    encoders = EncoderParams(
        motor_counts_per_rev=e.motor_counts_per_rev, link_counts_per_rev=e.link_counts_per_rev,
        noise_counts=e.noise_counts, velocity_filter_hz=e.velocity_filter_hz,
        velocity_source=e.velocity_source.value, velocity_noise=e.velocity_noise,
    )
    load = LoadProfile(kind=LoadKind(d.kind.value), time=d.time, magnitude=d.magnitude,
                       duration=d.duration, channel=LoadChannel(d.channel.value))
    return RigConfig(plant=plant, encoders=encoders, load=load, ts=s.ts, seed=seed, **overrides)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Enum):
        return value.value
    return value


def write_rig(rig: RigConfig, path: str | Path) -> Path:
    """A rig file the emulator process loads with RigConfig.from_file."""
    return write_text_atomic(path, yaml.safe_dump(_plain(asdict(rig)), sort_keys=False))
