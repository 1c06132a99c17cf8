"""The control loop's settings, SI units: one type for the runtime loop, the daemon config's
`loop:` section and the flags of `sdc-hil run` (--period-s, --lockstep, ...)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import values

FEEDBACK_BUDGET = 0.6  # of the period, where the settings leave it open


@dataclass(frozen=True)
class LoopSettings:
    period_s: float | None = None  # None: the controller's sample time, the scenario's ts
    lockstep: bool = False  # unpaced: the next cycle as soon as the last is done, for an
    #                         emulator that steps its plant one period per SYNC
    # Paced: wait for feedback until this fraction of the period. None: FEEDBACK_BUDGET, or 0.8
    # with the daemon's in-process emulator (`run --emulate`).
    feedback_budget: float | None = None
    watchdog_cycles: int = 10  # K: cycles without valid feedback before the safe stop
    lockstep_timeout_s: float = 1.0  # lockstep: how long one feedback may take
    summary_every_s: float = 5.0  # periodic jitter summary in the log (0: only at the end)
    startup_timeout_s: float = 5.0  # the drive must answer a SYNC within this before we start
    stop_ramp_s: float = 0.2  # asked to stop (or disable): the torque fades to 0 over this
    # Measured beyond the soft limits by more than this, rad, while enabled: the barrier has lost
    # the joint, and the loop safe-stops rather than push on (a load beyond the torque bound,
    # a controller gone unstable). Above the ~0.08 rad a 6.66 N m load step may carry the link
    # past a limit it holds (docs/results.md, "Link-side limits").
    trip_rad: float = 0.2
    # Per-cycle record kept: the last this many seconds (None: every cycle of a run of given
    # length, as the experiments want; 60 s for an open-ended one).
    record_s: float | None = None

    def __post_init__(self) -> None:
        if self.period_s is not None:
            values.in_range("period_s", self.period_s, *values.PERIOD_RANGE_S, "s")
        if self.feedback_budget is not None and not 0 < self.feedback_budget < 1:
            raise ValueError(f"feedback_budget must lie in (0, 1), got {self.feedback_budget}")
        if self.watchdog_cycles < 1:
            raise ValueError(f"watchdog_cycles must be at least 1, got {self.watchdog_cycles}")
        values.in_range("stop_ramp_s", self.stop_ramp_s, 0.0, values.MAX_STOP_RAMP_S, "s")
        for name in ("lockstep_timeout_s", "startup_timeout_s", "trip_rad"):
            values.finite_positive(name, getattr(self, name))
        if self.record_s is not None and not 0 < self.record_s < math.inf:
            raise ValueError(f"record_s must be finite and positive, got {self.record_s}")

    @property
    def ramp_cycles(self) -> int:
        if self.period_s is None:
            raise ValueError("the stop ramp's length in cycles needs period_s")
        return ramp_cycles(self.stop_ramp_s, self.period_s)


def ramp_cycles(stop_ramp_s: float, period_s: float) -> int:
    """How many cycles the stop ramp takes (replay.py replays it)."""
    return int(math.ceil(stop_ramp_s / period_s - 1e-9))
