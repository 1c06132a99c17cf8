"""The emulated rig on a CAN bus: Plant + Encoders + DriveFirmware behind python-can.

Receiving goes through python-can's own machinery: ``can.Notifier(bus, [listener], loop=...)``
hands each frame to the listener in its own event-loop callback (through a queue and a task, a
SYNC waited ~10 us longer for its answer); every frame is built and parsed by
:mod:`sdc_hil.bus.frames`. Per SYNC the emulator answers with FEEDBACK_POS then FEEDBACK_VEL
(echoing the SYNC counter, status and fault code); TORQUE_CMD goes to the drive logic, whose
``application`` says when its torque takes effect (on receipt, or at the next SYNC: see
:mod:`firmware_sim.drive`), held until the next one; LOAD_CMD overrides the rig's load profile.

On a bus the notifier watches by file descriptor (socketcan, udp_multicast) the listener also
takes the frames already waiting behind that one, and :meth:`Emulator.handle_batch` leaves a
SYNC unanswered when a newer one is among them. After a stall of the emulator's process those
answers would all come too late (the controller sends a SYNC only once it has given up on the
previous one), and each would hold back the newest one's answer.

Two clocks:

* ``LOCKSTEP``: plant time advances by exactly ``ts`` per SYNC (not on the first), with the load
  due at the plant time, *before* the encoders sample. On receipt with ``drive.latency_s`` = 0
  (the default) the torque of the command that answered the previous SYNC acts over the whole
  period: the order of :func:`sdc_hil.experiments.runner.run` (``x = plant.state``; measure;
  torque; ``plant.step``), so a bus run reproduces the no-bus run up to frame quantization. With
  latency_s = d the torque held at the previous SYNC acts for d, the new one for the rest
  (``Plant.step(delay=d)``). Synchronous application: the torque applied at the previous SYNC
  acts over the whole period, which is the command that answered the SYNC before it.
* ``REALTIME``: plant time follows the wall clock: before any event (SYNC, frame, tick) the
  plant integrates exactly up to the event's time (``Plant.advance_to``, sub-steps plus one
  shorter piece) with what acted until then, and only then does the event act. A torque applied
  on receipt switches at the arrival instant, not on a grid, and the load profile's step at its
  own plant time; the plant advances between two SYNCs by exactly their spacing. The controller
  then feels its own jitter and latency.

The drive watchdog and heartbeat always run on the wall clock (``time_fn``), in both modes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import can

from firmware_sim.drive import Application, DriveCounters, DriveFirmware
from firmware_sim.faults import FaultInjection, FaultInjector
from firmware_sim.rig import RigConfig
from firmware_sim.trace import RigTrace, TraceRecorder
from sdc_hil.bus.frames import (
    POSITION,
    VELOCITY,
    FeedbackPos,
    FeedbackVel,
    Frame,
    Heartbeat,
    LoadCommand,
    RejectCounters,
    Scaling,
    Sync,
    TorqueCommand,
    decode_message,
    encode,
)
from sdc_hil.errors import FrameError
from sdc_hil.schema.load import LoadChannel, LoadKind

log = logging.getLogger(__name__)


class Clock(str, Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@dataclass
class EmulatorStats:
    received: int = 0  # every frame the bus delivered
    rejected: RejectCounters = field(default_factory=RejectCounters)  # by reason
    ignored: int = 0  # valid frames that are not for the drive (e.g. another node's)
    syncs: int = 0
    superseded_syncs: int = 0  # not answered: a newer SYNC was already waiting behind them
    load_commands: int = 0
    plant_steps: int = 0  # plant integrations: lockstep, one per period; realtime, one per event
    feedback_sent: int = 0
    feedback_dropped: int = 0  # by fault injection
    malformed_sent: int = 0
    emcy_sent: int = 0
    heartbeats_sent: int = 0
    suppressed: int = 0  # frames not sent because the rig went silent
    send_errors: int = 0  # bus.send raised a CanError (bus full, interface down)
    drive: DriveCounters = field(default_factory=DriveCounters)  # commands, stale, faults

    @property
    def commands(self) -> int:
        return self.drive.commands

    @property
    def faults(self) -> int:
        return self.drive.faults

    def __str__(self) -> str:
        d = self.drive
        return (
            f"received {self.received} ({self.rejected}), syncs {self.syncs} (superseded "
            f"{self.superseded_syncs}), commands "
            f"{d.commands} (stale {d.stale_commands}, late {d.late_commands}, missed "
            f"{d.missed_commands}, malformed "
            f"{sum(d.malformed.values())}), faults {d.faults}, feedback sent "
            f"{self.feedback_sent} dropped {self.feedback_dropped}, malformed sent "
            f"{self.malformed_sent}, emcy {self.emcy_sent}, heartbeats {self.heartbeats_sent}, "
            f"suppressed {self.suppressed}, send errors {self.send_errors}"
        )


class _Handler(can.Listener):  # type: ignore[misc]
    """The Notifier's listener: each frame, with those waiting behind it when ``waiting``
    reads them, to ``handle`` at once; an error ends ``run``."""

    def __init__(self, handle: Callable[[list[can.Message]], None],
                 waiting: Callable[[], can.Message | None] | None) -> None:
        self.handle, self.waiting = handle, waiting
        self.error: BaseException | None = None
        self.failed = asyncio.Event()

    def on_message_received(self, msg: can.Message) -> None:
        if self.error is not None:
            return
        try:
            batch = [msg]
            if self.waiting is not None:
                while (more := self.waiting()) is not None:
                    batch.append(more)
            self.handle(batch)
        except Exception as exc:  # noqa: BLE001  # raised by run(), not lost in a callback
            self.error = exc
            self.failed.set()


def _watched_by_fd(bus: can.BusABC) -> bool:
    """Whether can.Notifier reads ``bus`` in the event loop (its test), not on a thread: only
    then may the listener read the bus too without taking frames out of order."""
    try:
        return bool(bus.fileno() >= 0)
    except NotImplementedError:
        return False


def _saturate(value: float, scaling: Scaling) -> float:
    # A real drive reports its measurement range's end, it does not stop talking.
    return min(max(value, -scaling.maximum), scaling.maximum)


class Emulator:
    """One emulated rig on ``bus``; :meth:`run` owns the bus and shuts it down at the end."""

    def __init__(
        self,
        rig: RigConfig,
        bus: can.BusABC,
        *,
        clock: Clock = Clock.LOCKSTEP,
        faults: FaultInjection | None = None,
        tick_s: float = 0.002,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        if not tick_s > 0.0:
            raise ValueError(f"tick_s must be > 0, got {tick_s!r}")
        self.rig = rig
        self.ids = rig.ids
        self.clock = Clock(clock)
        self.plant = rig.make_plant()
        self.encoders = rig.make_encoders()
        self.drive = DriveFirmware(self.ids, rig.drive)
        self.faults = FaultInjector(faults or FaultInjection(), self.ids, rig.seed)
        self.stats = EmulatorStats(drive=self.drive.counters)
        self.ready = asyncio.Event()  # set once the notifier is running
        self._bus = bus
        self._tick_s = tick_s
        self._time = time_fn
        self._trace = TraceRecorder()
        self._load_override: float | None = None  # latest LOAD_CMD, N m
        self._last_load = 0.0  # the load of the last plant step
        self._period_torque = 0.0  # lockstep: the drive's torque right after the latest SYNC
        # Realtime: plant times where the load profile switches (a LOAD_CMD overrides it).
        profile = rig.load
        self._load_edges: tuple[float, ...] = ()
        if profile.kind is LoadKind.STEP:
            end = (profile.time + profile.duration,) if profile.duration > 0.0 else ()
            self._load_edges = (profile.time, *end)
        drive = rig.drive
        # Lockstep, on receipt: where in the period a command lands (0 = at its start).
        self._latency = drive.latency_s if drive.application is Application.ON_RECEIPT else 0.0
        if self.clock is Clock.REALTIME and self._latency > 0.0:
            log.warning("drive.latency_s = %g s is ignored under the realtime clock: a command "
                        "lands when it arrives", self._latency)
        self._start: float | None = None  # wall-clock origin: run() start, else first event
        # Realtime: the plant's time 0 is the first SYNC, the master's first cycle. Set up at
        # run() start it ran on while the master set up (0.5-4 s for a daemon) and the load
        # profile acted before the controller's first cycle.
        self._plant_start: float | None = None
        self._closed = False  # the bus is shut down: delayed feedback is not sent any more
        self._notifier: can.Notifier | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = False

    # --- results ----------------------------------------------------------------------------

    def trace(self) -> RigTrace:
        return self._trace.snapshot(self.drive.applied_torque, self._load_now())

    def save_trace(self, path: str | Path) -> None:
        self.trace().save(path)

    # --- running ----------------------------------------------------------------------------

    async def run(
        self,
        stop: asyncio.Event | None = None,
        *,
        duration: float | None = None,
        on_ready: Callable[[], None] | None = None,
    ) -> EmulatorStats:
        """Serve the bus until ``stop`` is set or ``duration`` s passed (or forever).

        ``on_ready`` is called once the notifier is running: a frame sent to us before that is
        lost. The notifier is stopped and the bus shut down on every way out.
        """
        if self._started:
            raise RuntimeError("an Emulator runs once: its bus is shut down at the end")
        self._started = True
        self._loop = loop = asyncio.get_running_loop()
        bus = self._bus
        handler = _Handler(self.handle_batch,
                           (lambda: bus.recv(0.0)) if _watched_by_fd(bus) else None)
        tasks: list[asyncio.Task[Any]] = []
        try:
            # A short notifier timeout: stop() joins the receive thread of thread-based buses
            # (virtual) and would otherwise wait up to a second.
            self._notifier = can.Notifier(self._bus, [handler], timeout=0.05, loop=loop)
            self._start = self._time()
            self.ready.set()
            if on_ready is not None:
                on_ready()
            tasks = [loop.create_task(handler.failed.wait()), loop.create_task(self._ticker())]
            if stop is not None:
                tasks.append(loop.create_task(stop.wait()))
            done, _ = await asyncio.wait(
                tasks, timeout=duration, return_when=asyncio.FIRST_COMPLETED
            )
            if handler.error is not None:
                raise handler.error
            for task in done:  # the ticker ends only by an exception
                if not task.cancelled() and (error := task.exception()) is not None:
                    raise error
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            self._closed = True
            if self._notifier is not None:
                self._notifier.stop()
            self._bus.shutdown()
        return self.stats

    async def _ticker(self) -> None:
        while True:
            await asyncio.sleep(self._tick_s)
            notifier = self._notifier
            if notifier is not None and notifier.exception is not None:
                raise notifier.exception  # the receive thread died: the bus is gone
            self.tick(self._time())

    # --- events (synchronous, so tests can also call them directly) --------------------------

    def handle(self, msg: can.Message, now: float) -> None:
        """One received frame."""
        self._dispatch(msg, self._decode(msg), now)

    def handle_batch(self, msgs: list[can.Message]) -> None:
        """Frames that were waiting together, in order, each at its own handling time.

        A SYNC with a newer one behind it is taken (plant, drive, trace) but not answered:
        the controller sent the newer one only after it had stopped waiting for the older
        one's answer, so that answer could only be rejected there.
        """
        frames = [self._decode(msg) for msg in msgs]
        newest = max((i for i, f in enumerate(frames) if isinstance(f, Sync)), default=-1)
        for i, (msg, frame) in enumerate(zip(msgs, frames, strict=True)):
            self._dispatch(msg, frame, self._time(), answer=i >= newest)

    def _decode(self, msg: can.Message) -> Frame | FrameError:
        self.stats.received += 1
        try:
            return decode_message(msg, self.ids)
        except FrameError as exc:
            self.stats.rejected.record(exc)
            return exc

    def _dispatch(self, msg: can.Message, frame: Frame | FrameError, now: float,
                  answer: bool = True) -> None:
        self._follow_wall_clock(now)
        if isinstance(frame, FrameError):
            if msg.arbitration_id == self.ids.torque_cmd and not msg.is_extended_id:
                self._send_frames(self.drive.on_malformed(frame, now), now)
            return
        match frame:
            case Sync():
                self._on_sync(frame.counter, now, answer)
            case TorqueCommand():
                self._send_frames(self.drive.on_command(frame, now), now)
            case LoadCommand():
                self.stats.load_commands += 1
                self._load_override = frame.disturbance_torque
            case _:
                self.stats.ignored += 1

    def tick(self, now: float) -> None:
        """Periodic work: wall-clock plant (realtime), watchdog, heartbeat."""
        self._follow_wall_clock(now)
        self._send_frames(self.drive.tick(now), now)

    def _on_sync(self, counter: int, now: float, answer: bool) -> None:
        self.stats.syncs += 1
        if self._plant_start is None:
            self._plant_start = now
        if self.clock is Clock.LOCKSTEP and len(self._trace):
            self._step()  # the period of the previous SYNC ends now
        self._trace.close(self.drive.applied_torque, self._last_load)
        emcy = self.drive.on_sync(counter, now)
        self._period_torque = self.drive.applied_torque
        x = self.plant.state
        theta, theta_dot, q, q_dot = self.encoders.measure(x)
        status, fault = self.drive.status_bits, self.drive.fault_code
        self._trace.open(self.plant.time, self._elapsed(now), counter, x, status, fault)
        pos = FeedbackPos(_saturate(theta, POSITION), _saturate(q, POSITION))
        vel = FeedbackVel(
            _saturate(theta_dot, VELOCITY), _saturate(q_dot, VELOCITY), status, fault, counter
        )
        if answer:
            self._send_feedback(pos, vel, now)
        else:
            self.stats.superseded_syncs += 1
        self._send_frames(emcy, now)

    # --- plant ------------------------------------------------------------------------------

    def _elapsed(self, now: float) -> float:
        if self._start is None:  # events fed without run() (unit tests): time starts now
            self._start = now
        return now - self._start

    def _load_now(self) -> float:
        if self._load_override is not None:
            return self._load_override
        return self.rig.load.torque(self.plant.time)

    def _torques(self, motor: float, load: float) -> tuple[float, float]:
        """(motor, link) torques for the plant: the load goes where the rig's channel says."""
        if self.rig.load.channel is LoadChannel.LINK:
            return motor, load
        return motor + load, 0.0

    def _step(self) -> None:
        """Lockstep: the period of the previous SYNC ends now."""
        load = self._load_now()
        u, w = self._torques(self.drive.applied_torque, load)
        if self._latency > 0.0:
            u0, _ = self._torques(self._period_torque, load)
            self.plant.step(u, w, delay=self._latency, previous_torque=u0)
        else:
            self.plant.step(u, w)
        self._last_load = load
        self.stats.plant_steps += 1

    def _follow_wall_clock(self, now: float) -> None:
        """Realtime: integrate exactly up to the event at ``now``, with what acted until then.

        Plant time is set to the elapsed wall-clock time, not summed, so nothing drifts; an
        event stamped before the plant's time (a clock that stepped back) advances nothing.
        """
        if self.clock is not Clock.REALTIME or self._plant_start is None:
            return  # before the first SYNC the rig rests
        target = now - self._plant_start
        if not target > self.plant.time:
            return
        # The load profile's edges are events too: the plant stops there and the load switches.
        edges = [] if self._load_override is not None else [
            t for t in self._load_edges if self.plant.time < t < target
        ]
        for t in [*edges, target]:
            load = self._load_now()
            self.plant.advance_to(t, *self._torques(self.drive.applied_torque, load))
            self._last_load = load
            self.stats.plant_steps += 1

    # --- sending ----------------------------------------------------------------------------

    def _send_feedback(self, pos: FeedbackPos, vel: FeedbackVel, now: float) -> None:
        pos_msg, vel_msg = self._message(pos), self._message(vel)
        for arbitration_id, data in self.faults.junk(bytes(pos_msg.data), bytes(vel_msg.data)):
            junk = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
            if self._send(junk, now):
                self.stats.malformed_sent += 1
        for msg in (pos_msg, vel_msg):
            if self.faults.drop():
                self.stats.feedback_dropped += 1
                continue
            delay = self.faults.latency_s
            if delay > 0.0 and self._loop is not None:
                self._loop.call_later(delay, self._send_late, msg)
            elif self._send(msg, now):
                self.stats.feedback_sent += 1

    def _send_late(self, msg: can.Message) -> None:
        if not self._closed and self._send(msg, self._time()):
            self.stats.feedback_sent += 1

    def _send_frames(self, frames: list[Frame], now: float) -> None:
        for frame in frames:
            if self._send(self._message(frame), now):
                if isinstance(frame, Heartbeat):
                    self.stats.heartbeats_sent += 1
                else:
                    self.stats.emcy_sent += 1
                    log.info("EMCY sent: %s", frame)

    def _message(self, frame: Frame) -> can.Message:
        arbitration_id, data = encode(frame, self.ids)
        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)

    def _send(self, msg: can.Message, now: float) -> bool:
        if self.faults.silent(self._elapsed(now), self.stats.syncs):
            self.stats.suppressed += 1
            return False
        try:
            self._bus.send(msg)
        except can.CanError as exc:
            # One lost frame is what a real bus does under load; the rig keeps running.
            self.stats.send_errors += 1
            log.warning("send %#05x failed: %s", msg.arbitration_id, exc)
            return False
        return True
