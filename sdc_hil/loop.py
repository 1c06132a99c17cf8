"""The fixed-rate control loop: SYNC -> this cycle's feedback -> controller step -> torque.

Paced by a timerfd with absolute deadlines (timer.py); an overrun skips the lost periods
instead of queueing them, and they are counted. Feedback is awaited until a deadline inside the
period. A cycle without valid feedback steps the controller on its own one-step prediction
(so the observer stays consistent) and keeps commanding the drive; K such cycles in a row,
a drive fault, or an error in the step put the loop into safe stop: zero torque, drive
disabled, the cause reported. The loop itself never dies of a bad step or frame.

Before the first cycle the loop sends SYNCs until the drive answers one (the drive stays
disabled meanwhile); no answer within startup_timeout_s is a fault before anything moved.

Asked to stop (`stop`, the daemon's first SIGTERM) the loop ramps the torque linearly from the
last command to zero over stop_ramp_s, still sending SYNC and checking feedback every cycle,
then disables the drive; `abort` (a second signal) disables it at the next command instead.
Its owner hears of the start, every cycle and a safe stop through LoopEvents (the daemon's
systemd notifications and watchdog pings come from there, so a hung loop stops pinging).

Unpaced ("lockstep") the loop runs the next cycle as soon as the last one is done, for a drive
emulator that advances its plant by exactly one period per SYNC: deterministic, for CI.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .controller import Controller
from .jitter import JitterLog, format_summary
from .link import ControllerLink, Feedback
from .protocol import COUNTER_FIRST, ControlWord, StatusBits, next_counter
from .timer import PeriodicTimer

log = logging.getLogger(__name__)


def predict(controller: Controller, x_last: np.ndarray | None, u_last: float) -> np.ndarray:
    """The stand-in for a missed sample: one step of the controller's own model from the last
    state and torque (replay.py uses the same rule)."""
    x = x_last if x_last is not None else np.zeros(4)
    m = getattr(controller, "model", None)
    if m is None:
        return x
    return m.A @ x + m.B * u_last + m.Bd @ controller.info.d_hat


@dataclass(frozen=True)
class LoopSettings:
    period_s: float = 1e-3
    paced: bool = True  # False: lockstep, next cycle as soon as the previous one is done
    feedback_budget: float = 0.6  # wait for feedback until this fraction of the period
    watchdog_cycles: int = 10  # K: cycles without valid feedback before the safe stop
    lockstep_timeout_s: float = 1.0  # unpaced: how long one feedback may take
    summary_every_s: float = 5.0  # periodic jitter summary in the log (0: only at the end)
    startup_timeout_s: float = 5.0  # the drive must answer a SYNC within this before we start
    stop_ramp_s: float = 0.2  # asked to stop: torque from the last command to 0 over this

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"period_s must be positive, got {self.period_s}")
        if not 0 < self.feedback_budget < 1:
            raise ValueError(f"feedback_budget must lie in (0, 1), got {self.feedback_budget}")
        if self.watchdog_cycles < 1:
            raise ValueError(f"watchdog_cycles must be at least 1, got {self.watchdog_cycles}")
        if not 0 <= self.stop_ramp_s < math.inf:
            raise ValueError(f"stop_ramp_s must be finite and >= 0, got {self.stop_ramp_s}")

    @property
    def ramp_cycles(self) -> int:
        return int(math.ceil(self.stop_ramp_s / self.period_s - 1e-9))


@dataclass
class LoopRecord:
    """Per-cycle record for metrics and plots (preallocated)."""

    t: np.ndarray
    x: np.ndarray  # the measurement the controller used (predicted on a miss)
    u: np.ndarray
    reference: np.ndarray
    valid: np.ndarray  # feedback arrived in time
    compute_us: np.ndarray  # the controller step

    @classmethod
    def empty(cls, n: int) -> LoopRecord:
        return cls(np.full(n, np.nan), np.full((n, 4), np.nan), np.zeros(n), np.full(n, np.nan),
                   np.zeros(n, dtype=bool), np.full(n, np.nan))


@dataclass
class LoopResult:
    cycles: int
    fault: str | None
    fault_cycle: int | None
    jitter: dict[str, object]
    rejects: dict[str, int]
    emergencies: int
    record: LoopRecord = field(repr=False)
    stopped: str | None = None  # asked to stop: "ramp" (completed) or "at once"; else None
    stop_cycle: int | None = None  # the first cycle after the stop request


class LoopEvents:
    """What the loop tells its owner; no-ops here. Called on the loop's own task between the
    cycle's work and the next timer wait: keep them cheap and never blocking."""

    def started(self) -> None:
        """The drive answered a SYNC with valid feedback: the cycles begin."""

    def cycle(self, now_ns: int) -> None:
        """A cycle is done (also in safe stop and during the stop ramp)."""

    def safe_stop(self, cause: str) -> None:
        """The loop went into safe stop (zero torque, drive disabled) for `cause`."""


@dataclass
class _Ramp:
    """The stop ramp: u0 * (1 - k / n) for k = 1..n, so the n-th command is exactly zero."""

    u0: float
    n: int
    k: int = 0

    @property
    def left(self) -> int:
        return self.n - self.k

    def next(self) -> float:
        self.k += 1
        return self.u0 * (1.0 - self.k / self.n)


class ControlLoop:
    def __init__(
        self,
        link: ControllerLink,
        controller: Controller,
        reference: Callable[[float], float],
        settings: LoopSettings,
        cycles: int,
        events: LoopEvents | None = None,
    ) -> None:
        self.link, self.controller, self.reference = link, controller, reference
        self.settings = settings
        self.cycles = cycles
        self.events = events or LoopEvents()
        period_us = settings.period_s * 1e6
        capacity = cycles + settings.ramp_cycles  # a stop may come in the last cycle
        self.jitter = JitterLog(capacity=capacity, period_us=period_us,
                                histogram_us=max(1000, int(2 * period_us)))
        self.record = LoopRecord.empty(capacity)
        self.fault: str | None = None
        self.fault_cycle: int | None = None
        self._misses_in_row = 0
        self._pending: Feedback | None = None  # a sample already in hand for the next cycle
        self._x_last: np.ndarray | None = None
        self._u_last = 0.0
        self._ramp: _Ramp | None = None
        self._stop: asyncio.Event | None = None
        self._abort: asyncio.Event | None = None
        self.stopped: str | None = None
        self.stop_cycle: int | None = None

    # -- the cycle --------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None,
                  abort: asyncio.Event | None = None) -> LoopResult:
        """`cycles` cycles, or until `stop` (ramp to zero, then end) or `abort` (end now)."""
        self._stop, self._abort = stop, abort
        s = self.settings
        period_ns = int(round(s.period_s * 1e9))
        timer = PeriodicTimer(period_ns) if s.paced else None
        counter = COUNTER_FIRST
        expirations = 0  # timer expirations consumed: the index of the present period + 1
        next_summary = time.monotonic() + s.summary_every_s if s.summary_every_s > 0 else math.inf
        i = 0
        try:
            counter, first = await self._await_drive(counter)
            answered = first is not None
            if answered:
                self.events.started()
            if timer is None:
                # Lockstep: the answer to the probe is cycle 0's sample (the emulator advances
                # its plant on every SYNC after the first, so a fresh SYNC would skip a step).
                self._pending = first
            else:
                counter = next_counter(counter)
                timer.start()
            while answered and self._go_on(i):
                if timer is not None:
                    n = await timer.wait()
                    self.jitter.skipped_periods += n - 1
                    expirations += n
                    deadline = timer.deadline(expirations - 1)
                    wake = time.monotonic_ns()
                    feedback_deadline = deadline + int(s.feedback_budget * period_ns)
                else:
                    expirations += 1
                    wake = deadline = time.monotonic_ns()
                    feedback_deadline = wake + int(s.lockstep_timeout_s * 1e9)
                t = (expirations - 1) * s.period_s
                await self._cycle(i, t, counter, deadline, wake, feedback_deadline)
                self.events.cycle(time.monotonic_ns())
                counter = next_counter(counter)
                i += 1
                if time.monotonic() >= next_summary:
                    log.info("loop timing:\n%s", format_summary(self.jitter.summary()))
                    next_summary += s.summary_every_s
        finally:
            if timer is not None:
                timer.close()
            self._disable(counter)
        summary = self.jitter.summary()
        # DEBUG: the caller prints this summary (the daemon, on stdout, which under systemd goes
        # to the same journal as the log).
        log.debug("loop timing at exit:\n%s", format_summary(summary))
        return LoopResult(i, self.fault, self.fault_cycle, summary,
                          {r.value: n for r, n in self.link.rejects.items()},
                          len(self.link.emergencies), self.record, self.stopped, self.stop_cycle)

    def _aborted(self) -> bool:
        return self._abort is not None and self._abort.is_set()

    def _go_on(self, i: int) -> bool:
        """Run cycle i? The planned cycles; once asked to stop, the ramp's; none on abort."""
        if self._aborted():
            self.stopped = "at once"
            self.stop_cycle = i if self.stop_cycle is None else self.stop_cycle
            log.warning("stopping at once at cycle %d: zero torque, drive disabled", i)
            return False
        if self._ramp is not None:
            if self.fault is not None:  # a safe stop cut the ramp: the drive is disabled
                self.stopped = "at once"
                return False
            if self._ramp.left > 0:
                return True
            self.stopped = "ramp"
            log.info("stop ramp done at cycle %d: disabling the drive", i)
            return False
        if self._stop is not None and self._stop.is_set():
            self.stop_cycle = i
            if self.fault is not None or self.settings.ramp_cycles == 0:
                self.stopped = "at once"
                log.info("stop requested at cycle %d: %s", i, "in safe stop, the drive is "
                         "disabled already" if self.fault is not None else "no ramp configured")
                return False
            self._ramp = _Ramp(self._u_last, self.settings.ramp_cycles)
            log.info("stop requested at cycle %d: torque %.3f N m to zero over %d cycles", i,
                     self._u_last, self._ramp.n)
            return True
        return i < self.cycles

    async def _await_drive(self, counter: int) -> tuple[int, Feedback | None]:
        """SYNC until the drive answers (the emulator warms up, a rig drive boots).

        Returns the counter of the answered SYNC and its feedback, or None after the timeout.
        """
        s = self.settings
        deadline = time.monotonic() + s.startup_timeout_s
        # Lockstep: every SYNC after the drive's first steps its plant, so a probe answered just
        # too late costs a plant step (and the next probe another): wait as long as a feedback may.
        wait = (max(s.period_s, 0.01) if s.paced
                else min(s.lockstep_timeout_s, s.startup_timeout_s))
        while time.monotonic() < deadline:
            if self._aborted() or (self._stop is not None and self._stop.is_set()):
                self.stopped, self.stop_cycle = "at once", 0
                log.info("stopped before the drive answered")
                return counter, None
            self.link.send_sync(counter)
            fb = await self.link.feedback(counter, wait)
            if fb is not None:
                self.link.rejects.clear()  # stale answers to the probes are not link faults
                return counter, fb
            counter = next_counter(counter)
        self._safe_stop(0, f"no feedback from the drive within {s.startup_timeout_s:g} s of "
                           "starting: is the drive (or firmware_sim) running on this bus?")
        return counter, None

    async def _cycle(self, i: int, t: float, counter: int, deadline: int, wake: int,
                     feedback_deadline: int) -> None:
        link = self.link
        if self._pending is not None:
            fb, self._pending = self._pending, None
            latency = math.nan
        else:
            link.send_sync(counter)
            sent = time.monotonic_ns()
            timeout = max(feedback_deadline - sent, 0) / 1e9
            fb = await link.feedback(counter, timeout)
            latency = (fb.received_ns - sent) / 1e3 if fb is not None else math.nan
        ref = float(self.reference(t))
        rec = self.record
        rec.t[i], rec.reference[i], rec.valid[i] = t, ref, fb is not None

        # An abort that came while this cycle waited for feedback: no torque any more.
        x = self._measurement(i, fb) if self.fault is None and not self._aborted() else None
        if x is None:  # safe stop: keep the drive disabled every cycle
            link.send_torque(0.0, ControlWord.DISABLE, counter)
            rec.u[i] = 0.0
            self.jitter.record((wake - deadline) / 1e3, latency, math.nan,
                               (time.monotonic_ns() - deadline) / 1e3)
            return
        c0 = time.monotonic_ns()
        if self._ramp is not None:
            u = self._ramp.next()  # stopping: the controller is done, the torque falls to zero
        else:
            # A bug in a step must stop the joint, not the loop.
            try:
                u = self.controller.step(x, ref)
            except Exception as exc:  # noqa: BLE001
                log.exception("controller step failed")
                self._safe_stop(i, f"controller error: {exc}")
                link.send_torque(0.0, ControlWord.DISABLE, counter)
                return
        c1 = time.monotonic_ns()
        link.send_torque(u, ControlWord.ENABLE, counter)
        done = time.monotonic_ns()
        rec.x[i], rec.u[i], rec.compute_us[i] = x, u, (c1 - c0) / 1e3
        self._x_last, self._u_last = x, u
        self.jitter.record((wake - deadline) / 1e3, latency, (c1 - c0) / 1e3,
                           (done - deadline) / 1e3)

    def _measurement(self, i: int, fb: Feedback | None) -> np.ndarray | None:
        """The measured state, the model's prediction on a miss, or None: safe stop now."""
        if fb is not None:
            if fb.status & StatusBits.FAULT:
                self._safe_stop(i, f"drive fault (code {fb.fault_code})")
                return None
            self._misses_in_row = 0
            return fb.x
        self.jitter.feedback_misses += 1
        self._misses_in_row += 1
        if self._misses_in_row >= self.settings.watchdog_cycles:
            self._safe_stop(i, f"no valid feedback for {self._misses_in_row} cycles")
            return None
        return predict(self.controller, self._x_last, self._u_last)

    def _safe_stop(self, i: int, cause: str) -> None:
        if self.fault is None:
            self.fault, self.fault_cycle = cause, i
            log.error("safe stop at cycle %d: %s", i, cause)
            self.events.safe_stop(cause)

    def _disable(self, counter: int) -> None:
        """Leave the drive disabled with zero torque whatever ended the loop."""
        self.link.send_torque(0.0, ControlWord.DISABLE, counter)
