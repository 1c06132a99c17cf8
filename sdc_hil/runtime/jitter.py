"""Loop-time accounting against the sampling budget, per cycle, cyclictest style.

Four figures per cycle, in microseconds: wake-up lateness (wake - deadline), feedback latency
(SYNC sent -> feedback complete), compute (the controller step), cycle total (deadline -> the
torque command sent). What the cycle total has beyond the other three is the loop's own
work (`loop_own`: sending the frames, the measurement and the supervisor, and the event loop's
turn back to the cycle once the feedback is in): the per-cycle profile of the period.
Summaries give min / mean / p50 / p99 / p99.9 / max, a histogram with
1 us buckets up to `histogram_us` plus an overflow count (as cyclictest prints), and deadline
misses: cycles whose total exceeded the period, plus periods skipped by an overrun.

A fifth figure, command offset (SYNC sent -> torque command sent), is held against the input
delay the controller's model assumes: a command sent later than that acts later than the
controller predicted (a synchronous drive's delay is one period, so only a command that misses
the next SYNC is late there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SERIES = ("wake_lateness", "feedback_latency", "compute", "loop_own", "cycle_total",
          "command_offset")


@dataclass
class JitterLog:
    """Preallocated per-cycle figures (no allocation on the control path)."""

    capacity: int
    period_us: float
    histogram_us: int = 1000
    modelled_delay_us: float | None = None  # the controller's input delay; None: not checked

    def __post_init__(self) -> None:
        self.data = {name: np.full(self.capacity, np.nan) for name in SERIES}
        self.n = 0
        self.skipped_periods = 0  # timer expirations beyond one per wait: cycles not run
        self.feedback_misses = 0
        self.late_cycles = 0  # counted as they come: exact when the ring has wrapped
        self.late_commands = 0  # sent later after their SYNC than the modelled delay

    def record(self, wake: float, feedback: float, compute: float, total: float,
               command: float = float("nan")) -> None:
        """One cycle, microseconds (nan where a figure does not exist, e.g. no feedback)."""
        i = self.n
        if i >= self.capacity:  # a longer run than planned: keep the newest, ring-wise
            i %= self.capacity
        d = self.data
        d["wake_lateness"][i] = wake
        d["feedback_latency"][i] = feedback
        d["compute"][i] = compute
        # nan where a part is missing (a missed feedback, a cycle that did not step)
        d["loop_own"][i] = total - wake - feedback - compute
        d["cycle_total"][i] = total
        d["command_offset"][i] = command
        if total > self.period_us:
            self.late_cycles += 1
        if self.modelled_delay_us is not None and command > self.modelled_delay_us:
            self.late_commands += 1
        self.n += 1

    @property
    def deadline_misses(self) -> int:
        return self.late_cycles + self.skipped_periods

    def _values(self, name: str) -> np.ndarray:
        v = self.data[name][: min(self.n, self.capacity)]
        return v[np.isfinite(v)]

    def summary(self, histograms: bool = True) -> dict[str, object]:
        """The figures so far; without `histograms` only what format_summary prints (the
        loop's periodic log, on a thread that shares the interpreter lock with the loop: over
        10 000 cycles 1.9 ms instead of 14 ms)."""
        out: dict[str, object] = {
            "cycles": self.n,
            "period_us": self.period_us,
            "skipped_periods": self.skipped_periods,
            "feedback_misses": self.feedback_misses,
        }
        late = self.late_cycles
        out["deadline_misses"] = late + self.skipped_periods
        cycles = max(self.n + self.skipped_periods, 1)
        out["deadline_miss_ratio"] = (late + self.skipped_periods) / cycles
        out["modelled_delay_us"] = self.modelled_delay_us
        out["late_commands"] = self.late_commands
        for name in SERIES:
            v = self._values(name)
            if v.size == 0:
                out[name] = None
                continue
            p50, p99, p999 = np.percentile(v, (50, 99, 99.9)).tolist()
            figures: dict[str, object] = {
                "min": float(v.min()), "mean": float(v.mean()),
                "p50": p50, "p99": p99, "p99.9": p999, "max": float(v.max()),
                "overflow": int(np.count_nonzero(v >= self.histogram_us)),
            }
            if histograms:
                # Below 0 in the first bucket; from histogram_us on in the overflow only (NumPy's
                # last bucket would also take a value exactly at its right edge).
                inside = np.clip(v[v < self.histogram_us], 0, None)
                hist, _ = np.histogram(inside, bins=self.histogram_us, range=(0, self.histogram_us))
                (filled,) = np.nonzero(hist)
                figures["histogram_us"] = dict(zip(map(str, filled.tolist()),
                                                   hist[filled].tolist(), strict=True))
            out[name] = figures
        return out


def format_summary(s: dict[str, object]) -> str:
    """A few lines for the log and the terminal."""
    periods = int(s["cycles"]) + int(s["skipped_periods"])  # type: ignore[call-overload]
    lines = [
        f"cycles {s['cycles']}, period {s['period_us']:.0f} us, deadline misses "
        f"{s['deadline_misses']} of {periods} periods elapsed "
        f"({100 * float(s['deadline_miss_ratio']):.3f} %), skipped "  # type: ignore[arg-type]
        f"periods {s['skipped_periods']}, feedback misses {s['feedback_misses']}"
    ]
    lines.append(f"{'us':<18}{'min':>9}{'mean':>9}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>9}"
                 f"{'>hist':>7}")
    for name in SERIES:
        v = s[name]
        if not isinstance(v, dict):
            lines.append(f"{name:<18}{'-':>9}")
            continue
        lines.append(f"{name:<18}" + "".join(f"{v[k]:>9.1f}" for k in
                                             ("min", "mean", "p50", "p99", "p99.9", "max"))
                     + f"{v['overflow']:>7}")
    late, delay = s.get("late_commands"), s.get("modelled_delay_us")
    if late and delay is not None:
        lines.append(f"{late} commands reached the drive later than the modelled input delay of "
                     f"{float(delay):.0f} us: the controller predicted with too little delay")  # type: ignore[arg-type]
    return "\n".join(lines)
