"""The emulated rig of a scenario: its true plant, encoders and load profile as a RigConfig."""

from __future__ import annotations

from dataclasses import asdict
from enum import Enum
from pathlib import Path
from typing import Any

import yaml

from firmware_sim.rig import RigConfig
from sdc_hil.fileio import write_text_atomic
from sdc_hil.schema.scenario import Scenario


def rig_of(s: Scenario, seed: int, **overrides: Any) -> RigConfig:
    return RigConfig(plant=s.plant, encoders=s.encoders, load=s.disturbance, ts=s.ts, seed=seed,
                     **overrides)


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
