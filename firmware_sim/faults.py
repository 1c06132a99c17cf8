"""Fault injection on the emulator's side of the link: lost, late, malformed and missing frames.

Every random decision comes from one seeded stream, separate from the encoder noise, so a run
with faults is repeatable and turning a fault on does not change the noise the encoders draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sdc_hil.bus.frames import FrameIds

#: Identifier of the unknown-id junk frame: the CANopen LSS response, which no node of the
#: predefined set (0x080..0x77F) uses, so it can never decode as one of our frames.
UNKNOWN_ID = 0x7E5
_UNKNOWN_PAYLOAD = b"\xde\xad\xbe\xef"
_STREAM = 0xFA17  # mixed into the rig seed: the fault stream differs from the encoder stream


@dataclass(frozen=True)
class FaultInjection:
    drop: float = 0.0  # probability that one feedback frame (POS or VEL, independently) is lost
    latency_ms: float = 0.0  # extra delay before each feedback frame goes out
    malformed: float = 0.0  # probability per SYNC of sending two junk frames before the feedback
    silent_after: float | None = None  # s after start: send nothing more at all, heartbeats too
    # the same after answering this many SYNCs: a fault at a cycle, whatever the machine's speed
    silent_after_syncs: int | None = None

    def __post_init__(self) -> None:
        for name in ("drop", "malformed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        if not (math.isfinite(self.latency_ms) and self.latency_ms >= 0.0):
            raise ValueError(f"latency_ms must be finite and >= 0, got {self.latency_ms!r}")
        s = self.silent_after
        if s is not None and not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"silent_after must be finite and >= 0, got {s!r}")
        n = self.silent_after_syncs
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
            raise ValueError(f"silent_after_syncs must be an int >= 0, got {n!r}")


class FaultInjector:
    """The per-frame and per-cycle decisions of a :class:`FaultInjection`."""

    def __init__(self, config: FaultInjection, ids: FrameIds, seed: int | None) -> None:
        self.config = config
        self.ids = ids
        self._rng = np.random.default_rng(None if seed is None else [_STREAM, seed])

    @property
    def latency_s(self) -> float:
        return self.config.latency_ms / 1000.0

    def silent(self, elapsed: float, syncs: int) -> bool:
        """Send nothing any more, `elapsed` s after the start with `syncs` SYNCs received?"""
        after, count = self.config.silent_after, self.config.silent_after_syncs
        return (after is not None and elapsed >= after) or (count is not None and syncs > count)

    def drop(self) -> bool:
        """Lose this feedback frame? (no draw when dropping is off, to keep the stream stable)"""
        p = self.config.drop
        return p > 0.0 and bool(self._rng.random() < p)

    def junk(self, pos: bytes, vel: bytes) -> list[tuple[int, bytes]]:
        """Malformed frames for this cycle, usually none.

        A truncated copy of one of the feedback frames on its own identifier (wrong DLC: a
        receiver that trusts the identifier would misread it), then a frame on an unknown id.
        """
        p = self.config.malformed
        if not (p > 0.0 and self._rng.random() < p):
            return []
        if self._rng.random() < 0.5:
            bad = (self.ids.feedback_pos, pos[:-1])
        else:
            bad = (self.ids.feedback_vel, vel[:-1])
        return [bad, (UNKNOWN_ID, _UNKNOWN_PAYLOAD)]
