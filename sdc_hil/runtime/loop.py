"""The fixed-rate control loop: SYNC -> this cycle's feedback -> controller step -> torque.

Paced by a timerfd with absolute deadlines (timer.py); an overrun skips the lost periods
instead of queueing them, and they are counted. Feedback is awaited until a deadline inside the
period. A cycle without valid feedback steps the controller on its own one-step prediction
(so the observer stays consistent) and keeps commanding the drive; K such cycles in a row,
a drive fault, or an error in the step put the loop into safe stop: zero torque, drive
disabled, the cause reported. A reference or soft limits the loop cannot evaluate (an error, a
value that is not finite) end in the same safe stop after a fade: the joint held where the
last good reference had it while the torque ramps to zero. The loop itself never dies of a
bad step, reference or frame.

Before the first cycle the loop sends SYNCs until the drive answers one (the drive stays
disabled meanwhile); no answer within startup_timeout_s is a fault before anything moved.

Asked to stop (`stop`, the daemon's first SIGTERM) the loop fades the controller's torque to
zero over stop_ramp_s, the controller still holding the reference where it was (and SYNC and
feedback checked every cycle), then disables the drive; `abort` (a second signal) disables it
at the next command instead. An operator's disable fades the same way and leaves the drive
disabled (supervisor.py has the operator's states).

After each paced cycle the loop opens its idle time (idle.py) until shortly before the next
wake: the daemon's command socket does its work there, so as not to delay a cycle.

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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from sdc_hil.bus.frames import COUNTER_FIRST, ControlWord, FaultCode, StatusBits, next_counter
from sdc_hil.bus.link import ControllerLink, Feedback
from sdc_hil.core.controller import Controller
from sdc_hil.core.model import N_JOINT
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.schema.loop import FEEDBACK_BUDGET, LoopSettings
from sdc_hil.threads import below_the_loop

from .cycle_row import CycleRecorder, CycleRow
from .idle import IdleTime
from .jitter import JitterLog, format_summary
from .references import Hold, Scripted
from .supervisor import Mode, Supervisor
from .timer import PeriodicTimer

log = logging.getLogger(__name__)
WARM_UP_STEPS = 20  # before a paced loop's first cycle (ControlLoop._warm_up)
RESET_GRACE_CYCLES = 10  # after FAULT_RESET, cycles the drive may still report the fault
# The idle time (idle.py) ends this fraction of a period before the next wake: a margin for what
# runs on the event loop unasked (asyncio's socket reads, the timer's wake) and for a command that
# takes longer than the longest lately.
IDLE_RESERVE = 0.25


def predict(controller: Controller, x_last: np.ndarray | None, u_last: float,
            u_before: float = 0.0) -> np.ndarray:
    """The stand-in for a missed sample: one step of the controller's own model from the last
    state and torque (replay.py uses the same rule). With an input delay, u_before, the torque
    still in flight at the last sample, acts first."""
    x = x_last if x_last is not None else np.zeros(4)
    m = controller.model
    if m is None:
        return x
    if m.delayed:
        n = m.n_joint
        return (m.A[:n, :n] @ x + m.A[:n, n] * u_before + m.B[:n] * u_last
                + m.Bd[:n] @ controller.info.d_hat)
    return m.A @ x + m.B * u_last + m.Bd @ controller.info.d_hat


def ramp_torque(u0: float, k: int, n: int) -> float:
    """Command k = 1..n of the stop ramp from u0: the n-th is exactly zero."""
    return u0 * (1.0 - k / n)


@dataclass
class LoopRecord:
    """Per-cycle record for metrics and plots, preallocated. Cycle i is row i % capacity: a run
    longer than the capacity keeps its newest cycles (`chronological` puts them in order)."""

    t: np.ndarray
    x: np.ndarray  # the measurement the controller used (predicted on a miss)
    u: np.ndarray
    reference: np.ndarray
    valid: np.ndarray  # feedback arrived in time
    compute_us: np.ndarray  # the controller step
    mode: np.ndarray  # supervisor.Mode
    d_hat: np.ndarray  # the controller's disturbance estimate after the step
    slack: np.ndarray  # the CBF slack of the step
    lower: np.ndarray  # the soft limits in force
    upper: np.ndarray
    total_us: np.ndarray  # deadline -> torque sent (jitter.py's cycle_total)

    @classmethod
    def empty(cls, n: int) -> LoopRecord:
        return cls(np.full(n, np.nan), np.full((n, 4), np.nan), np.zeros(n), np.full(n, np.nan),
                   np.zeros(n, dtype=bool), np.full(n, np.nan), np.zeros(n, dtype=np.int8),
                   np.zeros((n, 2)), np.zeros(n), np.full(n, np.nan), np.full(n, np.nan),
                   np.full(n, np.nan))

    @property
    def capacity(self) -> int:
        return len(self.t)

    def chronological(self, cycles: int) -> tuple[int, LoopRecord]:
        """(first cycle kept, the kept cycles in order) after `cycles` cycles."""
        n = self.capacity
        if cycles <= n:
            return 0, LoopRecord(*(a[:cycles] for a in self._arrays()))
        order = np.roll(np.arange(n), -(cycles % n))
        return cycles - n, LoopRecord(*(a[order] for a in self._arrays()))

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.t, self.x, self.u, self.reference, self.valid, self.compute_us, self.mode,
                self.d_hat, self.slack, self.lower, self.upper, self.total_us)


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
    limits: tuple[float, float] = (-math.inf, math.inf)  # the soft angle limits at the end
    faults: int = 0  # safe stops, including those an operator reset


class LoopEvents:
    """What the loop tells its owner; no-ops here. Called on the loop's own task between the
    cycle's work and the next timer wait: keep them cheap and never blocking."""

    def started(self) -> None:
        """The drive answered a SYNC with valid feedback: the cycles begin."""

    def cycle(self, now_ns: int) -> None:
        """A cycle is done (also in safe stop and during the stop ramp)."""

    def safe_stop(self, cause: str) -> None:
        """The loop went into safe stop (zero torque, drive disabled) for `cause`."""

    def reset(self) -> None:
        """An operator's reset cleared the safe stop: the drive is disabled, the loop runs."""


@dataclass
class _Fade:
    """Stopping or disabling: the controller keeps holding the reference where it was while
    its torque is scaled by ramp_torque(1, k, n), k = 1..n, to exactly zero; then the loop
    ends (`end`) or the drive is disabled (`disable`). Closed loop on purpose: replaying the
    last command instead accelerates a free joint for the whole ramp (docs/operations.md,
    "Running it")."""

    n: int
    then: str  # "end" | "disable" | "fault" (a safe stop for `cause` after the fade)
    k: int = 0
    cause: str = ""

    @property
    def left(self) -> int:
        return self.n - self.k

    def next(self) -> float:
        self.k += 1
        return ramp_torque(1.0, self.k, self.n)


class ControlLoop:
    def __init__(
        self,
        link: ControllerLink,
        controller: Controller,
        reference: Callable[[float], float],
        settings: LoopSettings,
        cycles: int | None,
        events: LoopEvents | None = None,
        supervisor: Supervisor | None = None,
        recorder: CycleRecorder | None = None,
        zero: np.ndarray | None = None,
        plant_waits: bool = False,
    ) -> None:
        """`cycles` None runs until asked to stop. Without a supervisor the loop is enabled from
        the start and follows `reference`; with one, the supervisor says what to do (and its
        reference replaces `reference`). `zero` is subtracted from every measurement (the
        encoder zero offsets of a calibration). `plant_waits`: the drive is an emulated rig whose
        plant steps once per SYNC, so command timing is not held against the modelled delay."""
        self.link, self.controller = link, controller
        if settings.period_s is None:
            raise ValueError("the loop needs its period: settings.period_s")
        self.settings = settings
        self.period_s: float = settings.period_s
        self.cycles = cycles
        self.events = events or LoopEvents()
        lim = controller.limits
        bounds = lim.angle if lim is not None else AngleLimits(-math.inf, math.inf)
        self.supervisor = supervisor or Supervisor(bounds,
                                                   Scripted(reference, "reference"))
        self.recorder = recorder
        self.zero = zero
        # Where the daemon's commands wait so as not to delay a cycle.
        self.idle = IdleTime(int(self.period_s * 1e9 * IDLE_RESERVE))
        period_us = self.period_s * 1e6
        kept = (None if settings.record_s is None and cycles is not None
                else int(math.ceil((settings.record_s or 60.0) / self.period_s)))
        planned = cycles + settings.ramp_cycles if cycles is not None else None  # stop at last
        capacity = min(c for c in (kept, planned) if c is not None)
        model = controller.model
        # Held against a paced loop's commands only, and not where the plant waits for each
        # command (an emulated rig stepping once per SYNC): then no command is late.
        delay_us = (None if settings.lockstep or plant_waits
                    else model.input_delay * 1e6 if model is not None else 0.0)
        self.jitter = JitterLog(capacity=capacity, period_us=period_us,
                                histogram_us=max(1000, int(2 * period_us)),
                                modelled_delay_us=delay_us)
        self.record = LoopRecord.empty(capacity)
        self.fault: str | None = None
        self.fault_cycle: int | None = None
        self.faults = 0  # safe stops so far (an operator's reset clears `fault`, not this)
        self.cycle = 0  # cycles run so far
        self.t = 0.0  # the loop time of the present (or last) cycle
        self.last_feedback: Feedback | None = None
        self._misses_in_row = 0
        self._pending: Feedback | None = None  # a sample already in hand for the next cycle
        self._x_last: np.ndarray | None = None
        self._u_last = self._u_before = 0.0  # the last torque sent, and the one before it
        self._fade: _Fade | None = None  # stopping or disabling
        self._ref_good: float | None = None  # the last reference value that was finite
        self._resetting = 0  # cycles the drive still has to clear its fault after a reset
        self._stop: asyncio.Event | None = None
        self._abort: asyncio.Event | None = None
        self.stopped: str | None = None
        self.stop_cycle: int | None = None

    @property
    def x_last(self) -> np.ndarray | None:
        """The last measurement (or prediction) the loop had."""
        return self._x_last

    @property
    def u_last(self) -> float:
        return self._u_last

    # -- the cycle --------------------------------------------------------------------------
    def _log_summary(self) -> None:
        """The periodic timing summary; read while the loop writes on, so a figure of the
        newest cycles may be missing (the summary at exit is exact)."""
        log.info("loop timing:\n%s", format_summary(self.jitter.summary(histograms=False)))

    async def run(self, stop: asyncio.Event | None = None,
                  abort: asyncio.Event | None = None) -> LoopResult:
        """`cycles` cycles, or until `stop` (ramp to zero, then end) or `abort` (end now)."""
        self._stop, self._abort = stop, abort
        s = self.settings
        period_ns = int(round(self.period_s * 1e9))
        timer = PeriodicTimer(period_ns) if not s.lockstep else None
        budget = s.feedback_budget if s.feedback_budget is not None else FEEDBACK_BUDGET
        counter = COUNTER_FIRST
        expirations = 0  # timer expirations consumed: the index of the present period + 1
        next_summary = time.monotonic() + s.summary_every_s if s.summary_every_s > 0 else math.inf
        summarizer: ThreadPoolExecutor | None = None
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
                if first is not None:
                    self.idle.close()  # busy: the warm-up is the loop's work
                    self._warm_up(first)
                counter = next_counter(counter)
                self.idle.open_until(timer.start())
            while answered and self._go_on(i):
                if timer is not None:
                    n = await timer.wait()
                    self.idle.close()
                    self.jitter.skipped_periods += n - 1
                    expirations += n
                    deadline = timer.deadline(expirations - 1)
                    wake = time.monotonic_ns()
                    feedback_deadline = deadline + int(budget * period_ns)
                else:
                    expirations += 1
                    wake = deadline = time.monotonic_ns()
                    feedback_deadline = wake + int(s.lockstep_timeout_s * 1e9)
                t = (expirations - 1) * self.period_s
                await self._cycle(i, t, counter, deadline, wake, feedback_deadline)
                self.events.cycle(time.monotonic_ns())
                if timer is not None:
                    self.idle.open_until(timer.deadline(expirations))
                counter = next_counter(counter)
                i += 1
                self.cycle = i
                if time.monotonic() >= next_summary:
                    # Percentiles over the whole record take 2-8 ms: on a thread below the
                    # loop (numpy releases the interpreter lock while it sorts), between cycles.
                    if summarizer is None:
                        summarizer = ThreadPoolExecutor(1, "loop-summary", below_the_loop)
                    asyncio.get_running_loop().run_in_executor(summarizer, self._log_summary)
                    next_summary += s.summary_every_s
        finally:
            if summarizer is not None:
                summarizer.shutdown(wait=False)
            self.idle.release()
            if timer is not None:
                timer.close()
            self._disable(counter)
        summary = self.jitter.summary()
        # DEBUG: the caller prints this summary (the daemon, on stdout, which under systemd goes
        # to the same journal as the log).
        log.debug("loop timing at exit:\n%s", format_summary(summary))
        return LoopResult(i, self.fault, self.fault_cycle, summary,
                          {r.value: n for r, n in self.link.rejects.items()},
                          len(self.link.emergencies), self.record, self.stopped, self.stop_cycle,
                          (self.supervisor.limits.lower, self.supervisor.limits.upper),
                          self.faults)

    def _aborted(self) -> bool:
        return self._abort is not None and self._abort.is_set()

    def _go_on(self, i: int) -> bool:
        """Run cycle i? The planned cycles; once asked to stop, the ramp's; none on abort."""
        if self._aborted():
            self.stopped = "at once"
            self.stop_cycle = i if self.stop_cycle is None else self.stop_cycle
            log.warning("stopping at once at cycle %d: zero torque, drive disabled", i)
            return False
        if self._fade is not None and self._fade.then == "end":
            if self.fault is not None:  # a safe stop cut the ramp: the drive is disabled
                self.stopped = "at once"
                return False
            if self._fade.left > 0:
                return True
            self.stopped = "ramp"
            log.info("stop ramp done at cycle %d: disabling the drive", i)
            return False
        if self._fade is not None and self._fade.then == "fault":
            return True  # runs out into its safe stop, asked to stop or not
        if self._stop is not None and self._stop.is_set():
            self.stop_cycle = i
            enabled = self.fault is None and self.supervisor.mode in (Mode.ENABLED,
                                                                      Mode.DISABLING)
            if not enabled or self.settings.ramp_cycles <= 1:
                self.stopped = "at once"
                log.info("stop requested at cycle %d: %s", i, "no ramp configured" if enabled
                         else "the drive is disabled already")
                return False
            if self._fade is None:
                self._fade = _Fade(self.settings.ramp_cycles, "end")
            self._fade.then = "end"  # a disable under way becomes the stop
            self.supervisor.mode = Mode.STOPPING
            log.info("stop requested at cycle %d: fading the controller's torque (%.3f N m) "
                     "to zero over %d cycles, the joint held", i, self._u_last, self._fade.left)
            return True
        return self.cycles is None or i < self.cycles

    async def _await_drive(self, counter: int) -> tuple[int, Feedback | None]:
        """SYNC until the drive answers (the emulator warms up, a rig drive boots).

        Returns the counter of the answered SYNC and its feedback, or None after the timeout.
        """
        s = self.settings
        deadline = time.monotonic() + s.startup_timeout_s
        # Lockstep: every SYNC after the drive's first steps its plant, so a probe answered just
        # too late costs a plant step (and the next probe another): wait as long as a feedback may.
        wait = (max(self.period_s, 0.01) if not s.lockstep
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
        fb: Feedback | None
        if self._pending is not None:
            fb, self._pending = self._pending, None
            latency = math.nan
            sent = 0  # the SYNC this answers was the startup probe's
        else:
            link.send_sync(counter)
            sent = time.monotonic_ns()
            timeout = max(feedback_deadline - sent, 0) / 1e9
            fb = await link.feedback(counter, timeout)
            latency = (fb.received_ns - sent) / 1e3 if fb is not None else math.nan
        if fb is not None:
            self.last_feedback = fb
        self.t = t
        sup = self.supervisor
        if sup.take("limits_changed"):
            self._take_limits(i)
        asked = sup.reference
        ref = self._reference_at(i, t)
        # An abort that came while this cycle waited for feedback: no torque any more.
        x = self._measurement(i, fb) if self.fault is None and not self._aborted() else None
        if x is not None and fb is not None and sup.mode is Mode.ENABLED:
            self._trip_beyond_the_limits(i, x)
            if self.fault is not None:
                x = None
        c0 = time.monotonic_ns()
        word, u = self._command(i, x, ref, fb is not None and bool(fb.status & StatusBits.FAULT))
        if sup.reference is not asked:  # an enable or a fade began to hold: record the hold
            ref = self._reference_at(i, t)
        c1 = time.monotonic_ns()
        link.send_torque(u, word, counter)
        done = time.monotonic_ns()
        stepped = word is ControlWord.ENABLE
        compute = (c1 - c0) / 1e3 if stepped else math.nan
        j = i % self.record.capacity
        rec = self.record
        rec.t[j], rec.reference[j], rec.valid[j] = t, ref, fb is not None
        rec.u[j], rec.compute_us[j], rec.mode[j] = u, compute, sup.mode
        rec.x[j] = x if x is not None else math.nan
        info = self.controller.info
        rec.d_hat[j], rec.slack[j] = info.d_hat, info.slack
        rec.lower[j], rec.upper[j] = sup.limits.lower, sup.limits.upper
        if x is not None:
            self._x_last = x
        self._u_before, self._u_last = self._u_last, u
        wake_us, total_us = (wake - deadline) / 1e3, (done - deadline) / 1e3
        rec.total_us[j] = total_us
        command_us = (done - sent) / 1e3 if stepped and sent else math.nan
        self.jitter.record(wake_us, latency, compute, total_us, command_us)
        if self.recorder is not None:
            self.recorder.append(CycleRow(
                t, rec.x[j], ref, sup.limits.lower, sup.limits.upper, u, info.d_hat,
                info.h_upper, info.h_lower, info.slack, info.margin, wake_us, latency, compute,
                total_us, fb is not None, int(sup.mode)))

    def _command(self, i: int, x: np.ndarray | None, ref: float,
                 fault_bit: bool) -> tuple[ControlWord, float]:
        """The control word and torque of this cycle; carries out the supervisor's requests."""
        sup = self.supervisor
        if x is None:  # safe stop: the drive disabled every cycle until an operator's reset
            sup.enable_requested = sup.disable_requested = sup.quick_stop_requested = False
            if sup.take("reset_requested") and self.fault is not None and not self._aborted():
                log.info("fault reset by the operator at cycle %d (was: %s)", i, self.fault)
                self.fault = self.fault_cycle = None
                self._misses_in_row = 0
                self._resetting = RESET_GRACE_CYCLES
                sup.mode = Mode.DISABLED
                # What it followed before the fault is gone: status shows where the joint is.
                fb = self.last_feedback
                at = (fb.x - self.zero if self.zero is not None else fb.x) if fb else self._x_last
                sup.reference = Hold(joint_angle(self.controller, at) if at is not None else 0.0)
                self.events.reset()
                return ControlWord.FAULT_RESET, 0.0
            return ControlWord.DISABLE, 0.0
        if self._resetting and fault_bit:
            return ControlWord.FAULT_RESET, 0.0  # the drive has not cleared it yet: again
        if sup.take("quick_stop_requested"):
            self._safe_stop(i, "quick stop by the operator")
            return ControlWord.QUICK_STOP, 0.0
        if self._fade is not None:
            return self._faded(i, x, ref)
        if sup.mode is Mode.DISABLED:
            sup.disable_requested = False  # disabled already
            if not sup.take("enable_requested") or not self._enable(i, x):
                return ControlWord.DISABLE, 0.0
            ref = self._reference_at(i, self.t)  # the hold, not what was asked before
        if sup.take("disable_requested"):
            n = self.settings.ramp_cycles
            if n <= 1:
                sup.mode = Mode.DISABLED
                return ControlWord.DISABLE, 0.0
            sup.mode = Mode.DISABLING
            self._fade = _Fade(n, "disable")
            return self._faded(i, x, ref)
        u = self._step(i, x, ref)
        return (ControlWord.ENABLE, u) if self.fault is None else (ControlWord.DISABLE, 0.0)

    def _faded(self, i: int, x: np.ndarray, ref: float) -> tuple[ControlWord, float]:
        """A fade's cycle: the controller's torque times the fade, the controller told what
        was applied (its DOB would read the difference as a disturbance)."""
        fade, sup = self._fade, self.supervisor
        assert fade is not None
        if fade.k == 0:  # hold the reference where it is now
            sup.reference = Hold(ref)
        u = fade.next() * self._step(i, x, self._reference_at(i, self.t))
        if self.fault is not None:
            return ControlWord.DISABLE, 0.0
        self.controller.applied(u)
        if fade.left == 0 and fade.then == "disable":
            self._fade = None
            sup.mode = Mode.DISABLED
            log.info("disabled by the operator at cycle %d", i)
            return ControlWord.DISABLE, 0.0
        if fade.left == 0 and fade.then == "fault":
            self._safe_stop(i, fade.cause)
            return ControlWord.DISABLE, 0.0
        return ControlWord.ENABLE, u

    def _reference_at(self, i: int, t: float) -> float:
        """The supervisor's reference at t. One that raises or is not finite is replaced by a
        hold of the last good value, and the torque fades into a safe stop (_fail_softly)."""
        reference = self.supervisor.reference
        try:
            value = float(reference(t))
            bad = None if math.isfinite(value) else f"gave {value}"
        except Exception as exc:  # noqa: BLE001 - whatever it is, the loop goes on
            bad = f"{type(exc).__name__}: {exc}"
        if bad is None:
            self._ref_good = value
            return value
        held = self._ref_good
        if held is None:
            held = joint_angle(self.controller, self._x_last) if self._x_last is not None else 0.0
        self.supervisor.reference = Hold(held)
        self._fail_softly(i, f"reference error: {reference.describe()} {bad} at t = {t:g} s")
        return held

    def _take_limits(self, i: int) -> None:
        """The operator's new soft limits into the controller; if they cannot be taken the old
        ones stay in force and the torque fades into a safe stop."""
        lim = self.supervisor.limits
        try:
            if not (math.isfinite(lim.lower) and math.isfinite(lim.upper)
                    and lim.lower < lim.upper):
                raise ValueError(f"[{lim.lower}, {lim.upper}] is not a finite band")
            self.controller.set_angle_limits(lim.lower, lim.upper)
        except Exception as exc:  # noqa: BLE001
            self._fail_softly(i, f"soft limits not taken: {type(exc).__name__}: {exc}")

    def _fail_softly(self, i: int, cause: str) -> None:
        """A fault the controller can still hold the joint through: enabled, the torque fades
        to zero with the reference held, then the safe stop for `cause`; otherwise (nothing
        commanded, or no ramp) the safe stop at once."""
        sup = self.supervisor
        if self.fault is not None or (self._fade is not None and self._fade.then == "fault"):
            return
        enabled = sup.mode in (Mode.ENABLED, Mode.DISABLING, Mode.STOPPING)
        if not enabled or self.settings.ramp_cycles <= 1:
            self._safe_stop(i, cause)
            return
        log.error("%s at cycle %d: fading the torque to zero, then safe stop", cause, i)
        if self._fade is None:
            self._fade = _Fade(self.settings.ramp_cycles, "fault", cause=cause)
        else:  # a stop or disable fading already: it ends in the safe stop instead
            self._fade.then, self._fade.cause = "fault", cause
        sup.mode = Mode.DISABLING

    def _step(self, i: int, x: np.ndarray, ref: float) -> float:
        # A bug in a step must stop the joint, not the loop.
        try:
            u = self.controller.step(x, ref)
        except Exception as exc:  # noqa: BLE001
            log.exception("controller step failed")
            self._safe_stop(i, f"controller error: {exc}")
            return 0.0
        if not math.isfinite(u):
            self._safe_stop(i, f"controller error: a torque of {u}")
            return 0.0
        return u

    def _enable(self, i: int, x: np.ndarray) -> bool:
        """Start the controller afresh, holding the angle the joint is at; refused (the
        operator's check is a cycle old) when that angle is outside the soft limits now."""
        sup = self.supervisor
        y = joint_angle(self.controller, x)
        if not sup.limits.lower <= y <= sup.limits.upper:
            log.warning("enable refused at cycle %d: the joint is at %.4f rad, outside the "
                        "soft limits [%g, %g]", i, y, sup.limits.lower, sup.limits.upper)
            return False
        self.controller.reset()
        sup.reference = Hold(y)
        sup.mode = Mode.ENABLED
        log.info("enabled by the operator at cycle %d: %s", i, sup.reference.describe())
        return True

    def _measurement(self, i: int, fb: Feedback | None) -> np.ndarray | None:
        """The measured state, the model's prediction on a miss, or None: safe stop now."""
        if fb is not None:
            if fb.status & StatusBits.FAULT:
                if self._resetting:  # a reset the drive has not taken yet (a lost frame)
                    self._resetting -= 1
                    if not self._resetting:
                        self._safe_stop(i, f"reset failed: the drive still reports "
                                           f"{fault_name(fb.fault_code)} after "
                                           f"{RESET_GRACE_CYCLES} cycles")
                        return None
                else:
                    self._safe_stop(i, f"drive fault {fault_name(fb.fault_code)}")
                    return None
            else:
                self._resetting = 0
            self._misses_in_row = 0
            return fb.x - self.zero if self.zero is not None else fb.x
        self.jitter.feedback_misses += 1
        self._misses_in_row += 1
        if self._misses_in_row >= self.settings.watchdog_cycles:
            self._safe_stop(i, f"no valid feedback for {self._misses_in_row} cycles")
            return None
        return predict(self.controller, self._x_last, self._u_last, self._u_before)

    def _warm_up(self, fb: Feedback) -> None:
        """A controller's first steps take milliseconds (first solves, first uses of numpy's
        paths): a paced loop skipped two periods at its start for it. Taken before the timer
        starts, on the drive's first sample, then forgotten (reset: the first cycle starts
        the controller afresh, as an enable does)."""
        x = fb.x - self.zero if self.zero is not None else fb.x
        y = joint_angle(self.controller, x)
        for _ in range(WARM_UP_STEPS):
            self.controller.step(x, y)
        self.controller.reset()

    def _trip_beyond_the_limits(self, i: int, x: np.ndarray) -> None:
        """A measured angle past the soft limits by more than trip_rad: the safe stop."""
        lim, trip = self.supervisor.limits, self.settings.trip_rad
        y = joint_angle(self.controller, x)
        if not lim.lower - trip <= y <= lim.upper + trip:  # NaN too
            side, by = (("upper", y - lim.upper) if y > lim.upper else ("lower", lim.lower - y))
            self._safe_stop(i, f"the joint angle {y:.4f} rad is {by * 1e3:.0f} mrad past its "
                               f"{side} limit (trip at {trip * 1e3:.0f} mrad): the limit is "
                               "lost, torque off")

    def _safe_stop(self, i: int, cause: str) -> None:
        if self.fault is None:
            self.fault, self.fault_cycle = cause, i
            self.faults += 1
            self.supervisor.mode = Mode.FAULT
            if self._fade is not None and self._fade.then in ("disable", "fault"):
                self._fade = None
            log.error("safe stop at cycle %d: %s", i, cause)
            self.events.safe_stop(cause)

    def _disable(self, counter: int) -> None:
        """Leave the drive disabled with zero torque whatever ended the loop."""
        self.link.send_torque(0.0, ControlWord.DISABLE, counter)


def joint_angle(controller: Controller, x: np.ndarray) -> float:
    """The limited angle y = C x of the controller's model (the link angle without one)."""
    m = controller.model  # C of a delayed model has a fifth entry, 0, for the torque in flight
    return float(m.C[:N_JOINT] @ x[:N_JOINT]) if m is not None else float(x[2])


def fault_name(code: int) -> str:
    """A drive fault code as status names it (FaultCode), so a fault has one name everywhere."""
    try:
        return FaultCode(code).name
    except ValueError:
        return f"fault code {code}"
