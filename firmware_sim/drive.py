"""Drive firmware logic: the state machine a joint drive runs on its TORQUE_CMD stream.

Pure logic, no I/O and no asyncio: every call takes the wall-clock time ``now`` (seconds, any
monotonic origin) and returns the frame objects (:mod:`sdc_hil.bus.frames`) the drive would send.
The emulator puts this behind a bus; the unit tests drive it with hand-picked times.

States (a reduced CiA 402 machine)::

    DISABLED --ENABLE--> ENABLED --DISABLE--> DISABLED
    DISABLED, ENABLED --QUICK_STOP--> FAULT(QUICK_STOP)
    ENABLED --no valid TORQUE_CMD for watchdog_s--> FAULT(WATCHDOG_TIMEOUT)
    FAULT --FAULT_RESET--> DISABLED       (any other command is ignored, torque 0)

Choices where the spec is silent (each one is what a careful drive does, and is tested):

* Over-torque commands are clipped to ``torque_limit`` and TORQUE_LIMITED is set for as long as
  the applied command is clipped; they do not fault (the controller's own bounds may sit at the
  drive limit, and a fault there would stop a legitimate saturated move).
* Malformed TORQUE_CMD frames (FrameError on decode) are counted by reason and ignored; they do
  not refresh the watchdog, so a stream of them ends in WATCHDOG_TIMEOUT rather than in a
  separate MALFORMED_COMMAND fault.
* A command whose counter is not the latest SYNC's is applied anyway (CAN does not reorder, so
  it is the newest thing the controller said; when, see below) and counted as stale. A SYNC that
  arrives before the command for the previous SYNC raises STALE_COMMAND in the feedback of that
  SYNC: the previous torque was held over a whole period.
* FAULT_RESET outside FAULT and DISABLE in DISABLED change nothing but refresh the watchdog.
* Entering FAULT sends one EMCY with the fault; FAULT_RESET sends the error-reset EMCY
  (error code 0x0000), as CiA 301 drives do.
* Heartbeats report OPERATIONAL from the first tick on, every ``heartbeat_s`` (0 = never),
  scheduled on a fixed grid so they do not drift with tick jitter.

When a setpoint takes effect (``DriveConfig.application``):

* ``on_receipt`` (default; moteus, ODrive): an ENABLE command's torque acts the moment the
  command arrives, held until the next one. The emulator integrates the plant up to that
  instant first (realtime clock), or lets it land ``latency_s`` into the period (lockstep).
* ``synchronous`` (CiA 402 cyclic synchronous torque, a synchronous RPDO): an ENABLE command
  is latched on receipt and takes effect at the next SYNC, so the command answering SYNC k acts
  from SYNC k+1 on: exactly one period of delay, wherever in the period it arrived. A newer
  command arriving before that SYNC replaces the latched one. A command that arrives after its
  deadline (its counter is not the latest SYNC's: the next SYNC came first) is *late*: counted
  (``late_commands``), it raises LATE_COMMAND in the next SYNC's feedback, and it is applied at
  that next SYNC, one period late, unless a newer command superseded it. It is never applied in
  the middle of a period. That is what CiA 301 prescribes for a synchronous RPDO (its data is
  actuated at the SYNC after reception, whenever it came), and the late setpoint is still the
  newest thing the controller said: dropping it would hold an even older torque instead.
  DISABLE, QUICK_STOP and FAULT_RESET act on receipt in both modes (stopping never waits for a
  SYNC) and discard a latched setpoint; the watchdog counts from the receipt of any valid
  command.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from sdc_hil.bus.frames import (
    ControlWord,
    FaultCode,
    Frame,
    FrameIds,
    Heartbeat,
    NmtState,
    RejectCounters,
    StatusBits,
    TorqueCommand,
    decode,
    emergency_for,
)
from sdc_hil.errors import FrameError
from sdc_hil.schema.drive import Application, DriveTiming


@dataclass(frozen=True)
class DriveConfig(DriveTiming):
    """Drive settings (the ``drive:`` section of a rig file): when a setpoint takes effect
    (`application`, `latency_s`, shared with scenarios) and the firmware's own limits."""

    torque_limit: float = 12.0  # N m, symmetric
    watchdog_s: float = 0.05  # s without a valid TORQUE_CMD while enabled -> fault
    heartbeat_s: float = 0.1  # s between heartbeats; 0 disables them

    def __post_init__(self) -> None:
        super().__post_init__()
        # Messages start with the field name: sdc_hil.schema.loader.build maps them to the YAML key.
        for name in ("torque_limit", "watchdog_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.heartbeat_s) and self.heartbeat_s >= 0.0):
            raise ValueError(f"heartbeat_s must be finite and >= 0, got {self.heartbeat_s!r}")


class DriveState(enum.Enum):
    DISABLED = "disabled"
    ENABLED = "enabled"
    FAULT = "fault"


@dataclass
class DriveCounters:
    """What the drive saw, for the emulator's statistics."""

    commands: int = 0  # valid TORQUE_CMD frames
    stale_commands: int = 0  # valid, but answering another SYNC than the latest
    late_commands: int = 0  # synchronous: setpoints latched after their deadline, a period late
    missed_commands: int = 0  # SYNC periods that ended without a command for their SYNC
    ignored_in_fault: int = 0  # commands other than FAULT_RESET while faulted
    clipped_commands: int = 0
    faults: int = 0
    malformed: RejectCounters = field(default_factory=RejectCounters)


class DriveFirmware:
    """The drive's state machine; feed it commands, SYNCs and ticks, send what it returns."""

    def __init__(self, ids: FrameIds, config: DriveConfig | None = None) -> None:
        self.ids = ids
        self.config = config or DriveConfig()
        self.counters = DriveCounters()
        self._state = DriveState.DISABLED
        self._fault = FaultCode.NONE
        self._torque = 0.0
        self._limited = False
        self._stale = False
        self._late = False  # LATE_COMMAND in the feedback of the latest SYNC
        self._late_latched = False  # a late setpoint was latched since the latest SYNC
        self._pending: float | None = None  # synchronous: the setpoint for the next SYNC
        self._last_command: float | None = None  # time of the last valid command
        self._sync_counter = 0  # latest SYNC, 0 before the first
        self._answered = True  # a command for the latest SYNC has arrived
        self._next_heartbeat: float | None = None

    # --- what the feedback reports --------------------------------------------------------

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def fault_code(self) -> FaultCode:
        return self._fault

    @property
    def applied_torque(self) -> float:
        """Torque the drive applies now, N m (0 unless ENABLED)."""
        return self._torque

    @property
    def sync_counter(self) -> int:
        return self._sync_counter

    @property
    def status_bits(self) -> StatusBits:
        bits = StatusBits(0)
        if self._state is DriveState.ENABLED:
            bits |= StatusBits.ENABLED
            if self._limited:
                bits |= StatusBits.TORQUE_LIMITED
        if self._state is DriveState.FAULT:
            bits |= StatusBits.FAULT
        if self._fault is FaultCode.WATCHDOG_TIMEOUT:
            bits |= StatusBits.WATCHDOG_TRIPPED
        if self._fault is FaultCode.QUICK_STOP:
            bits |= StatusBits.QUICK_STOP
        if self._stale:
            bits |= StatusBits.STALE_COMMAND
        if self._late:
            bits |= StatusBits.LATE_COMMAND
        return bits

    @property
    def pending_torque(self) -> float | None:
        """Synchronous: the latched setpoint that takes effect at the next SYNC (unclipped)."""
        return self._pending

    # --- inputs ---------------------------------------------------------------------------

    def on_sync(self, counter: int, now: float) -> list[Frame]:
        """A SYNC arrived: check the watchdog, note whether the last period got its command.

        Synchronous application: the latched setpoint takes effect now, at the SYNC.
        """
        out = self._check_watchdog(now)
        # Only an enabled drive waits for commands; a disabled one holding 0 N m is not stale.
        self._stale = self._state is DriveState.ENABLED and not self._answered
        if self._stale:
            self.counters.missed_commands += 1
        self._late, self._late_latched = self._late_latched, False
        if self._pending is not None:  # only latched outside FAULT, discarded on entering it
            self._state = DriveState.ENABLED
            self._apply(self._pending)
            self._pending = None
        self._sync_counter = counter
        self._answered = False
        return out

    def on_payload(self, data: bytes | bytearray | memoryview, now: float) -> list[Frame]:
        """Payload of a frame on our TORQUE_CMD identifier: decoded here, malformed ones ignored."""
        try:
            frame = decode(self.ids.torque_cmd, data, self.ids)
        except FrameError as exc:
            return self.on_malformed(exc, now)
        assert isinstance(frame, TorqueCommand)  # decode returns the type of the identifier
        return self.on_command(frame, now)

    def on_malformed(self, error: FrameError, now: float) -> list[Frame]:
        """A frame on our TORQUE_CMD identifier failed to decode: count it, change nothing."""
        self.counters.malformed.record(error)
        return self._check_watchdog(now)

    def on_command(self, cmd: TorqueCommand, now: float) -> list[Frame]:
        """A decoded, valid TORQUE_CMD: the control word drives the state machine."""
        # A command that arrives after the deadline does not rescue the drive: the watchdog
        # would have tripped on the tick in between on real firmware.
        out = self._check_watchdog(now)
        self.counters.commands += 1
        on_time = cmd.counter == self._sync_counter
        if on_time:
            self._answered = True
        else:
            self.counters.stale_commands += 1
        word = cmd.control_word
        if self._state is DriveState.FAULT:
            if word is ControlWord.FAULT_RESET:
                self._state, self._fault = DriveState.DISABLED, FaultCode.NONE
                out.append(emergency_for(FaultCode.NONE, self._sync_counter))
            else:
                self.counters.ignored_in_fault += 1
            self._torque, self._limited = 0.0, False
            return out
        self._last_command = now
        if word is ControlWord.QUICK_STOP:
            out += self._enter_fault(FaultCode.QUICK_STOP)
        elif word is ControlWord.DISABLE:
            self._state, self._torque, self._limited = DriveState.DISABLED, 0.0, False
            self._pending = None
        elif word is ControlWord.ENABLE:
            if self.config.application is Application.SYNCHRONOUS:
                self._pending = cmd.torque  # takes effect at the next SYNC
                if not on_time:
                    self.counters.late_commands += 1
                    self._late_latched = True
            else:
                self._state = DriveState.ENABLED
                self._apply(cmd.torque)
        # FAULT_RESET without a fault: nothing to reset, the torque is held.
        return out

    def tick(self, now: float) -> list[Frame]:
        """Periodic housekeeping: the command watchdog and the heartbeat."""
        out = self._check_watchdog(now)
        period = self.config.heartbeat_s
        if period > 0.0:
            if self._next_heartbeat is None:
                self._next_heartbeat = now
            if now >= self._next_heartbeat:
                out.append(Heartbeat(NmtState.OPERATIONAL))
                self._next_heartbeat += period
                if self._next_heartbeat <= now:  # far behind (a stall): restart the grid
                    self._next_heartbeat = now + period
        return out

    # --- internals --------------------------------------------------------------------------

    def _apply(self, torque: float) -> None:
        limit = self.config.torque_limit
        self._limited = abs(torque) > limit
        if self._limited:
            self.counters.clipped_commands += 1
        self._torque = min(max(torque, -limit), limit)

    def _check_watchdog(self, now: float) -> list[Frame]:
        if self._state is not DriveState.ENABLED or self._last_command is None:
            return []
        # 1 ns of slack: a command exactly watchdog_s after the last one is in time even when
        # the float difference of two wall-clock readings rounds up.
        if now - self._last_command > self.config.watchdog_s + 1e-9:
            return self._enter_fault(FaultCode.WATCHDOG_TIMEOUT)
        return []

    def _enter_fault(self, fault: FaultCode) -> list[Frame]:
        self._state, self._fault = DriveState.FAULT, fault
        self._torque, self._limited = 0.0, False
        self._pending = None
        self.counters.faults += 1
        return [emergency_for(fault, self._sync_counter)]
