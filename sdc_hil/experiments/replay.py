"""`sdc-hil replay`: re-run the controller offline on a CAN capture of a live run.

The capture (sdc_hil/capture.py, or any ASC/BLF log of the bus) is read with `can.LogReader`
and decoded with the frame codec. The control cycles are rebuilt as the live loop lived them:

* a cycle is one TORQUE_CMD; its measurement is the FEEDBACK_POS + FEEDBACK_VEL answering that
  cycle's SYNC, matched as ControllerLink.feedback() matches them (the last POS before the VEL
  whose echoed counter is the SYNC's; a VEL without a POS, or no VEL before the command, is a
  missed sample). Frames that arrive while the loop is not waiting stay queued for the next
  wait, as in the link's reader.
* this is exact for captures of sdc_hil/capture.py: received and sent frames are logged in
  the event loop's order, the link reads the frames it already has when its deadline passes,
  and the loop sends the cycle's command without awaiting anything after the wait, so the
  frames between a SYNC and its command are the frames that wait read (tests: frames delayed
  to the deadline are replayed as the loop took them). Captures by other tools are in bus
  order and may differ where a frame came right at a deadline.
* SYNC and TORQUE_CMD are known to be the controller's by their identifiers, whatever
  direction the log gives them, so a capture taken by another node on the bus works too.
* startup probes (SYNCs before the first command) are no cycles; in lockstep the answer to the
  last probe is cycle 0's sample, paced the loop sends a fresh SYNC for cycle 0
  (runtime/loop.py), and the capture shows which: this tells a paced run from a lockstep one.
* the DISABLE the loop sends after its last cycle (no SYNC of its own) is no cycle.

A fresh controller from the scenario then takes each cycle's measurement, or on a miss the
live loop's one-step prediction, and the scenario's reference at the cycle's time, until the
first cycle the live loop commanded other than ENABLE (its safe stop). The time of cycle i is
i Ts in lockstep; paced, the loop's period index is recovered from the SYNC timestamps, so
skipped periods shift the reference as they did live.

Reading and replaying need nothing of firmware_sim; only :func:`replay_metrics` (through
experiments.metrics, whose Trace lives in experiments/runner.py) imports it.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np
from can.io.blf import BLFParseError

from sdc_hil.bus.capture import CaptureError, check_capture_path
from sdc_hil.bus.frames import (
    TORQUE,
    ControlWord,
    Emergency,
    FeedbackPos,
    FeedbackVel,
    FrameIds,
    Reject,
    RejectCounters,
    StatusBits,
    Sync,
    TorqueCommand,
    decode_message,
    next_counter,
)
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import FrameError
from sdc_hil.runtime.loop import predict, ramp_torque
from sdc_hil.schema.loop import ramp_cycles
from sdc_hil.schema.scenario import Scenario

if TYPE_CHECKING:
    from .runner import Trace

#: One torque LSB of TORQUE_CMD (1 mN m): replayed and captured torques agree to it or not.
TORQUE_LSB = TORQUE.scale


# --- reading ---------------------------------------------------------------------------------


_READ_ERRORS = (BLFParseError, can.CanError, struct.error, zlib.error, UnicodeDecodeError,
                ValueError, OSError, IndexError)


def read_messages(path: str | Path) -> list[can.Message]:
    """Every frame of an ASC or BLF capture, in file order (see read_capture_file)."""
    return read_capture_file(path)[0]


def read_capture_file(path: str | Path) -> tuple[list[can.Message], bool]:
    """Every frame of a capture and whether its writer closed it.

    A capture never closed (its writer killed: a BLF without a frame count in its header, an
    ASC without its end line) is read up to the last whole frame: what reached the disk. One
    closed and then cut (a BLF with fewer frames than its header counts: copied short, a disk
    error) is refused, as is anything python-can cannot read from its start.
    """
    path = check_capture_path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: no such capture file")
    messages: list[can.Message] = []
    closed = True
    try:
        reader = can.LogReader(path)
        closed = _closed(path, reader)
        with reader:
            for msg in reader:
                messages.append(msg)
    except _READ_ERRORS as exc:
        why = f"{type(exc).__name__}: {exc}"
        if not closed and messages:  # the writer was killed mid-frame: the rest is lost
            pass
        elif _asc_cut_short(path):  # cut mid-line: python-can fails on the partial last line
            raise CaptureError(f"{path}: truncated capture: no 'End TriggerBlock' line, and "
                               f"its last line does not parse ({why})") from exc
        else:
            raise CaptureError(f"{path}: not a readable {path.suffix[1:].upper()} capture "
                               f"({why})") from exc
    if closed:
        _check_complete(path, reader, len(messages))
    if not messages:
        raise CaptureError(f"{path}: no CAN frames in the capture"
                           + ("" if closed else " (never closed: nothing reached the disk)"))
    return messages, closed


def _closed(path: Path, reader: Any) -> bool:
    if path.suffix.lower() == ".blf":
        # BLF writes its frame count into the header when the writer stops.
        return int(getattr(reader, "object_count", 0)) > 0
    return _asc_ended(path)


def _check_complete(path: Path, reader: Any, frames: int) -> None:
    """A closed BLF cut short (copied mid-run, a disk error) is refused."""
    if path.suffix.lower() == ".blf":
        declared = int(getattr(reader, "object_count", frames))
        if frames < declared:
            raise CaptureError(f"{path}: truncated capture: its header counts {declared} "
                               f"frames, {frames} are readable")


def _asc_ended(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 256))
        return b"end triggerblock" in f.read().lower()


def _asc_cut_short(path: Path) -> bool:
    """An ASC file that starts as python-can writes one (a `date` line) but has no end."""
    if path.suffix.lower() != ".asc":
        return False
    try:
        with open(path, "rb") as f:
            started = f.read(5).lower() == b"date "
        return started and not _asc_ended(path)
    except OSError:  # unreadable: the caller reports the parse error it has
        return False


# --- the control cycles of a capture -------------------------------------------------------


@dataclass(frozen=True)
class CapturedRun:
    """The live loop's cycles as the capture shows them (arrays of length `cycles`)."""

    path: Path | None
    frames: int
    counter: np.ndarray  # the cycle's SYNC / command counter
    sync_time: np.ndarray  # capture timestamp of the cycle's SYNC (NaN: not in the capture)
    x: np.ndarray  # (n, 4) the sample answering the SYNC, NaN on a miss
    valid: np.ndarray  # a sample arrived
    fault: np.ndarray  # its status had FAULT set
    torque: np.ndarray  # the captured TORQUE_CMD torque (N m, as quantized on the bus)
    control: np.ndarray  # its control word
    paced: bool  # cycle 0 had a SYNC of its own (the loop was paced), else lockstep
    start_answer_time: float  # paced: when the answer the loop started its timer on came
    counter_gaps: int  # commands missing from the capture (a counter skipped)
    rejects: dict[str, int]
    emergencies: int
    closed: bool = True  # False: the writer never closed it (killed): read to its last cycle

    @property
    def cycles(self) -> int:
        return int(self.counter.size)


@dataclass(frozen=True)
class _Cycle:
    """One command as read: its counter, its own SYNC's time (NaN: none), the sample that
    answered that SYNC (both frames, or neither: a miss) and the command itself."""

    counter: int
    sync_time: float
    pos: FeedbackPos | None
    vel: FeedbackVel | None
    command: TorqueCommand


class _CycleReader:
    """The link's wait and the loop's startup, replayed frame by frame (the rules are the
    module docstring's); `cycles` collects each command the loop sent."""

    def __init__(self, ids: FrameIds) -> None:
        self.ids = ids
        self.rejects = RejectCounters()
        self.emergencies = 0
        self.frames = 0
        self.waiting: int | None = None  # the SYNC counter the loop waits on, None between waits
        self.pos: FeedbackPos | None = None
        self.sample: tuple[int, FeedbackPos, FeedbackVel] | None = None  # the last wait's answer
        # Arrived between waits (with their timestamps): still in the link's reader queue.
        self.queued: list[tuple[FeedbackPos | FeedbackVel, float]] = []
        self.sync: tuple[int, float] | None = None  # the last SYNC since the last command
        # Before the first command: was a SYNC answered, and did SYNCs follow that answer? In
        # lockstep the answered probe is cycle 0's SYNC; paced, cycle 0 sends one more.
        self.answered = False
        self.syncs_after_answer = 0
        self.answer_time = math.nan  # of the last completed sample
        self.start_answer_time = math.nan  # of the last sample completed before cycle 0's SYNC
        self.cycles: list[_Cycle] = []

    def read(self, msg: can.Message) -> None:
        self.frames += 1
        now = float(msg.timestamp)
        try:
            frame = decode_message(msg, self.ids)
        except FrameError as exc:
            self.rejects.record(exc)
            return
        if isinstance(frame, Sync):
            self._sync(frame, now)
        elif isinstance(frame, (FeedbackPos, FeedbackVel)):
            if self.waiting is not None:
                self._consume(frame, now)
            else:
                self.queued.append((frame, now))
        elif isinstance(frame, TorqueCommand):
            self._command(frame)
        elif isinstance(frame, Emergency):
            self.emergencies += 1
        # heartbeats, LOAD_CMD and frames of other nodes play no part in a cycle

    def _sync(self, frame: Sync, now: float) -> None:
        """The loop starts a wait; what is queued is read first."""
        if not self.cycles:
            self.syncs_after_answer += self.answered
            self.start_answer_time = self.answer_time
        self.waiting, self.pos, self.sample = frame.counter, None, None
        self.sync = (frame.counter, now)
        backlog, self.queued = self.queued, []
        for i, (f, when) in enumerate(backlog):
            if self.waiting is None:  # the wait ended: the rest stays queued
                self.queued = backlog[i:]
                break
            self._consume(f, when)

    def _consume(self, f: FeedbackPos | FeedbackVel, when: float) -> None:
        if isinstance(f, FeedbackPos):
            self.pos = f
        elif f.sync_counter != self.waiting:
            self.rejects[Reject.SEQUENCE] += 1  # a stale answer: the link rejects it, waits on
        else:
            if self.pos is None:
                self.rejects[Reject.SEQUENCE] += 1  # an incomplete sample: the wait misses
            else:
                self.sample = (self.waiting, self.pos, f)
                if not self.answered:  # the drive answered the startup probes: as the loop
                    self.rejects.clear()  # does, forget stale answers to earlier probes
                self.answered = True
                self.answer_time = when
            self.waiting = None

    def _command(self, frame: TorqueCommand) -> None:
        self.waiting = None  # the wait (if still on) timed out before the loop commanded
        c = frame.counter
        got = self.sample if self.sample is not None and self.sample[0] == c else None
        own = self.sync if self.sync is not None and self.sync[0] == c else None
        self.cycles.append(_Cycle(c, own[1] if own else math.nan, got[1] if got else None,
                                  got[2] if got else None, frame))
        self.sample, self.sync = None, None


def rebuild_cycles(messages: Iterable[can.Message], ids: FrameIds,
                   path: Path | None = None) -> CapturedRun:
    """The control cycles in a capture's messages (see the module docstring for the rules)."""
    reader = _CycleReader(ids)
    for msg in messages:
        reader.read(msg)
    cycles = reader.cycles
    # The loop's final DISABLE (after the last cycle, with no SYNC of its own) is no cycle.
    if (cycles and math.isnan(cycles[-1].sync_time)
            and cycles[-1].command.control_word is not ControlWord.ENABLE):
        cycles.pop()
    if not cycles:
        raise CaptureError(f"{path or 'capture'}: no control cycles (no TORQUE_CMD of node "
                           f"{ids.node_id} answering a SYNC) among its {reader.frames} frames")
    return _captured_run(cycles, reader, path)


def _captured_run(cycles: list[_Cycle], reader: _CycleReader, path: Path | None) -> CapturedRun:
    n = len(cycles)
    x = np.full((n, 4), np.nan)
    valid = np.zeros(n, dtype=bool)
    fault = np.zeros(n, dtype=bool)
    for i, cy in enumerate(cycles):
        p, v = cy.pos, cy.vel
        if p is not None and v is not None:
            x[i] = (p.motor_position, v.motor_velocity, p.link_position, v.link_velocity)
            valid[i] = True
            fault[i] = bool(v.status & StatusBits.FAULT)
    counter = np.array([cy.counter for cy in cycles])
    gaps = sum(int(b != next_counter(int(a))) for a, b in zip(counter[:-1], counter[1:],
                                                                strict=True))
    return CapturedRun(
        path=path, frames=reader.frames, counter=counter,
        sync_time=np.array([cy.sync_time for cy in cycles]), x=x, valid=valid, fault=fault,
        torque=np.array([cy.command.torque for cy in cycles]),
        control=np.array([int(cy.command.control_word) for cy in cycles]),
        paced=reader.syncs_after_answer > 0, start_answer_time=reader.start_answer_time,
        counter_gaps=gaps, rejects={r.value: k for r, k in reader.rejects.items()},
        emergencies=reader.emergencies,
    )


def read_capture(path: str | Path, ids: FrameIds | None = None) -> CapturedRun:
    path = Path(path)
    messages, closed = read_capture_file(path)
    run = rebuild_cycles(messages, ids or FrameIds(), path)
    return run if closed else dataclasses.replace(run, closed=False)


# --- cycle times -----------------------------------------------------------------------------


class Timing(enum.StrEnum):
    AUTO = "auto"  # from the capture: paced runs by their SYNC times, lockstep by index
    CYCLES = "cycles"  # t = i Ts (lockstep, or paced without skipped periods)
    CAPTURE = "capture"  # the period index from the SYNC timestamps (paced runs)


def period_index(sync_time: np.ndarray, ts: float,
                 start_answer_time: float = math.nan) -> np.ndarray:
    """The loop's period index of each cycle of a paced run, from its SYNC's timestamp.

    A paced SYNC goes out a wake-up latency (0 to under one period) after its period's
    deadline, so modulo Ts the SYNC times crowd just after the deadlines' phase, with the
    late wake-ups thinly spread behind: the phase is where that density jumps up most.
    Period 0 is the first deadline a period after the drive's first answer (the loop starts
    its timer on it; without that answer, the deadline of cycle 0's SYNC). Each index is then
    the floor of the time since period 0 in periods: exact while most wake-ups are prompt (a
    loop overrunning all the time wakes at every phase and hides it), none is a period late,
    and the timer started within a period of the answer. A cycle whose SYNC is not in the
    capture comes one period after the one before it.
    """
    n = sync_time.size
    have = np.isfinite(sync_time)
    if n == 0 or not have[0]:
        return np.arange(n)
    t0 = float(sync_time[0])
    rel = sync_time - t0  # relative times keep the precision of epoch timestamps
    r = np.sort(np.mod(rel[have], ts))
    ring = np.concatenate([r - ts, r, r + ts])  # residues on the circle, unrolled
    w = 0.1 * ts
    at = np.searchsorted(ring, r)
    jump = (np.searchsorted(ring, r + w) - at) - (at - np.searchsorted(ring, r - w))
    phase = float(r[int(np.argmax(jump))]) - 0.01 * ts  # a little before the earliest wake
    tol = 0.05 * ts  # cycle 0's SYNC may come a little before the estimated earliest wake
    if math.isfinite(start_answer_time):
        # The first deadline: the first on the grid a period or more after the answer (the
        # timer started after it: never later than this, earlier only by a phase error).
        origin = phase + ts * math.ceil((start_answer_time - t0 + ts - phase) / ts - 0.02)
    else:
        origin = phase + ts * math.floor((tol - phase) / ts)  # at or before cycle 0's SYNC
    out = np.empty(n, dtype=np.int64)
    prev = -1
    for i in range(n):
        ki = math.floor((rel[i] - origin) / ts) if have[i] else prev + 1
        prev = out[i] = max(ki, prev + 1)  # at least one period per cycle
    return out


def cycle_times(run: CapturedRun, ts: float, timing: Timing = Timing.AUTO) -> np.ndarray:
    """t of each cycle as the live loop computed it: (period index) * Ts."""
    timing = Timing(timing)
    if timing is Timing.AUTO:
        timing = Timing.CAPTURE if run.paced else Timing.CYCLES
    if timing is Timing.CAPTURE:
        k = period_index(run.sync_time, ts, run.start_answer_time)
    else:
        k = np.arange(run.cycles)
    return np.array([int(ki) * ts for ki in k])  # int * float, as the loop's t


# --- the replay ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TorqueAgreement:
    """Replayed against captured torques over the replayed cycles (a stop ramp's too)."""

    cycles: int
    max_abs_diff: float  # N m
    over_lsb: int  # cycles differing by more than one torque LSB

    @property
    def within_lsb(self) -> float:
        return 1.0 - self.over_lsb / self.cycles if self.cycles else math.nan

    def as_dict(self) -> dict[str, float | int]:
        return {"cycles": self.cycles, "max_abs_diff": self.max_abs_diff,
                "over_lsb": self.over_lsb, "within_lsb": self.within_lsb, "lsb": TORQUE_LSB}


@dataclass(frozen=True)
class Replay:
    """The controller re-run on a capture; arrays over the cycles the live loop commanded
    ENABLE (its safe stop or an abort ends them: ``disabled_from``), a stop ramp's included:
    the metrics cover the run as the joint moved, up to the drive's disable."""

    controller: str
    captured: CapturedRun
    t: np.ndarray
    reference: np.ndarray
    x: np.ndarray  # what the controller was given: the sample, or the prediction on a miss
    valid: np.ndarray
    u: np.ndarray  # replayed torques (the stop ramp's from ``ramp_from`` on)
    u_captured: np.ndarray
    d_hat: np.ndarray
    slack: np.ndarray
    margin: np.ndarray
    step_time: np.ndarray
    solver_failures: int
    slack_steps: int
    disabled_from: int | None  # first cycle the live loop commanded other than ENABLE
    ramp_from: int | None  # first cycle of the stop ramp (a stopped daemon), if there was one
    agreement: TorqueAgreement

    @property
    def steps(self) -> int:
        return int(self.t.size)

    def skipped_periods(self, ts: float) -> int:
        """Periods without a cycle, as the cycle times have it (0 in lockstep)."""
        return int(round(float(self.t[-1]) / ts)) - (self.steps - 1) if self.steps else 0


def replay(run: CapturedRun, s: Scenario, controller: str = "sdc_mpc",
           timing: Timing = Timing.AUTO, stop_ramp_s: float = 0.2) -> Replay:
    """Feed the captured measurements into a fresh controller, as the live loop did.

    A run that ends in a completed stop fade (a daemon stopped by SIGTERM: its last `n`
    commands are the controller's, holding the reference of the fade's first cycle, scaled
    down to exactly zero) is replayed with that fade, if the fade of ``stop_ramp_s``
    reproduces those commands; otherwise every cycle is the controller's.
    """
    stopped = np.nonzero((run.control != int(ControlWord.ENABLE)) | run.fault)[0]
    disabled_from = int(stopped[0]) if stopped.size else None
    m = disabled_from if disabled_from is not None else run.cycles
    n_ramp = ramp_cycles(stop_ramp_s, s.ts)
    if 0 < n_ramp < m and run.torque[m - 1] == 0.0:
        r = _replay(run, s, controller, timing, m, m - n_ramp, n_ramp)
        ramp = slice(m - n_ramp, m)
        if np.all(np.abs(r.u[ramp] - r.u_captured[ramp]) <= TORQUE_LSB):
            return r
    return _replay(run, s, controller, timing, m, None, n_ramp)


def _replay(run: CapturedRun, s: Scenario, controller: str, timing: Timing, n: int,
            ramp_from: int | None, n_ramp: int) -> Replay:
    ctrl = scenario_controller(s, controller)
    t_all = cycle_times(run, s.ts, timing)
    ref, x, u = np.zeros(n), np.zeros((n, 4)), np.zeros(n)
    d_hat, slack, margin, step_time = np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n)
    x_last: np.ndarray | None = None
    u_last = u_before = hold = 0.0
    info = ctrl.info
    for i in range(n):
        xi = run.x[i] if run.valid[i] else predict(ctrl, x_last, u_last, u_before)
        r = float(s.reference(np.asarray(t_all[i])))  # one t at a time, as the loop does
        if ramp_from is not None and i >= ramp_from:  # the stop fade, holding as the loop
            hold = r if i == ramp_from else hold
            r = hold
            ui = ramp_torque(1.0, i - ramp_from + 1, n_ramp) * ctrl.step(xi, r)
            ctrl.applied(ui)
        else:
            ui = ctrl.step(xi, r)
        d_hat[i], slack[i], margin[i] = info.d_hat, info.slack, info.margin
        step_time[i] = info.step_time
        ref[i], x[i], u[i] = r, xi, ui
        x_last, u_before, u_last = xi, u_last, ui
    diff = np.abs(u - run.torque[:n])
    agreement = TorqueAgreement(n, float(diff.max()) if n else 0.0,
                                int(np.count_nonzero(diff > TORQUE_LSB)))
    c = ctrl.counters
    disabled_from = n if n < run.cycles else None
    return Replay(controller, run, t_all[:n], ref, x, run.valid[:n].copy(), u, run.torque[:n],
                  d_hat, slack, margin, step_time, c.solver_failures, c.slack_steps,
                  disabled_from, ramp_from, agreement)


def replay_capture(path: str | Path, s: Scenario, controller: str = "sdc_mpc", *,
                   ids: FrameIds | None = None, timing: Timing = Timing.AUTO,
                   stop_ramp_s: float = 0.2) -> Replay:
    return replay(read_capture(path, ids), s, controller, timing, stop_ramp_s)


# --- metrics and report ----------------------------------------------------------------------


def replay_trace(s: Scenario, r: Replay) -> Trace:
    """The replay in the experiment runner's Trace form: x are the *measured* states."""
    from .runner import Trace  # imports firmware_sim.plant: only here

    return Trace(controller=r.controller, seed=-1, t=r.t, reference=r.reference, x=r.x,
                 u=r.u_captured, d_hat=r.d_hat, slack=r.slack, margin=r.margin,
                 step_time=r.step_time, solver_failures=r.solver_failures,
                 slack_steps=r.slack_steps)


def replay_metrics(s: Scenario, r: Replay) -> dict[str, float | None]:
    """The metrics of `experiment` (experiments.metrics.compute) on the measured angles."""
    from .metrics import compute

    if r.steps == 0:
        raise CaptureError("the live loop disabled the drive from its first cycle: "
                           "nothing to replay")
    return compute(s, replay_trace(s, r))


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def report(s: Scenario, r: Replay, metrics: dict[str, float | None]) -> str:
    c = r.captured
    a = r.agreement
    misses = int(np.count_nonzero(~r.valid))
    where = c.path if c.path is not None else "capture"
    mode = (f"paced, {r.skipped_periods(s.ts)} skipped periods by the SYNC times" if c.paced
            else "lockstep")
    lines = [
        f"{where}: {c.frames} frames, {c.cycles} cycles ({mode}), "
        f"{misses} missed samples (predicted), rejected frames: "
        f"{', '.join(f'{k}: {v}' for k, v in c.rejects.items()) or 'none'}"
        + (f", {c.counter_gaps} counter gaps" if c.counter_gaps else ""),
        f"replayed {r.controller} on {s.name} for {r.steps} cycles"
        + (f", the last {r.steps - r.ramp_from} the stop ramp" if r.ramp_from is not None
           else "")
        + (f" (the live loop disabled the drive from cycle {r.disabled_from})"
           if r.disabled_from is not None else ""),
        "tracking (measured): " + ", ".join(
            f"{k} {_fmt(metrics[k])}" for k in ("rmse", "mae", "iae", "mvf", "mad", "msf",
                                                 "settling_time", "max_violation",
                                                 "steady_state_error")),
        f"solver failures {r.solver_failures}, slack steps {r.slack_steps}",
        f"torque agreement: max |replayed - captured| {a.max_abs_diff * 1e3:.3g} mN m; "
        f"{a.over_lsb} of {a.cycles} cycles differ by more than one LSB "
        f"({TORQUE_LSB * 1e3:g} mN m): {100 * a.within_lsb:.2f} % agree",
    ]
    return "\n".join(lines) + "\n"


def as_json(s: Scenario, r: Replay, metrics: dict[str, float | None]) -> dict[str, object]:
    c = r.captured
    return {
        "capture": str(c.path) if c.path is not None else None, "scenario": s.name,
        "controller": r.controller, "frames": c.frames, "cycles": c.cycles,
        "paced": c.paced, "skipped_periods": r.skipped_periods(s.ts), "steps": r.steps,
        "missed": int(np.count_nonzero(~r.valid)),
        "disabled_from": r.disabled_from, "ramp_from": r.ramp_from,
        "counter_gaps": c.counter_gaps, "rejects": c.rejects,
        "emergencies": c.emergencies, "metrics": metrics, "agreement": r.agreement.as_dict(),
    }

