"""One control cycle as the loop hands it to a recorder (telemetry.Recorder) besides its own
record."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


# Slotted, not frozen: a frozen dataclass sets every field through object.__setattr__, several
# times the cost of this one allocation the loop makes per cycle for its recorder.
@dataclass(slots=True)
class CycleRow:
    """x and d_hat may be the loop's and the controller's live buffers: a recorder copies what
    it keeps before `append` returns. NaN stands for not known (no feedback, no step)."""

    t: float  # the loop's time, s
    x: np.ndarray  # measured [theta, theta_dot, q, q_dot]
    reference: float  # rad
    lower: float  # soft limits, rad
    upper: float
    u: float  # torque command, N m
    d_hat: np.ndarray  # the disturbance estimate [d1, d2]
    h_upper: float  # CBF values y_max - y and y - y_min
    h_lower: float
    slack: float
    margin: float  # rad
    wake_us: float  # wake-up lateness
    feedback_us: float  # feedback latency
    compute_us: float
    total_us: float  # cycle total
    valid: bool  # feedback arrived
    mode: int  # supervisor.Mode


class CycleRecorder(Protocol):
    """Where each cycle goes besides the loop's own record: cheap, never blocking, never
    raising."""

    def append(self, row: CycleRow) -> None: ...
