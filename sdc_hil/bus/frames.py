"""CAN frame codec of the rig: pure functions from SI values to frame bytes and back.

The frame spec is ``data/sdc_hil.dbc`` (:data:`DBC_PATH`). This module mirrors it with
``struct`` to keep cantools out of the 1 kHz path; tests/test_protocol.py checks every frame
byte for byte against the DBC. Nothing here does I/O: the async layer sends what ``encode_*``
return (moteus style) and hands what it receives to :func:`decode`.

Conventions (CANopen-like, classic CAN, 11-bit identifiers, little-endian, SI units):

* counters run 1..240 and wrap to 1, like the CANopen SYNC counter with overflow value 240;
  0 means "none yet" where a frame echoes a counter;
* every value is range-checked: encoding out of range raises :class:`RejectedFrameError` (a
  :class:`~sdc_hil.errors.FrameError`) naming the signal, nothing wraps silently; torques are
  clipped only if the caller passes ``clip=True``;
* signed signals have symmetric ranges (the most negative raw value is invalid), so negating a
  valid value stays valid;
* reserved bytes are sent as 0 and ignored on receive; reserved status bits are rejected,
  because a flag we do not know may be a fault we would otherwise ignore.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.resources import files
from typing import TYPE_CHECKING, ClassVar, Final, TypeAlias, TypeVar

from sdc_hil.errors import FrameError
from sdc_hil.schema.values import ENCODER_COUNT_RAD, NODE_IDS

if TYPE_CHECKING:  # python-can is only the carrier type of decode_message
    import can

#: The frame spec as a package resource (a ``pathlib.Path`` on a normal install; use
#: ``importlib.resources.as_file`` where a real file is needed and the package may be zipped).
DBC_PATH: Final = files("sdc_hil") / "data" / "sdc_hil.dbc"

Buffer: TypeAlias = bytes | bytearray | memoryview

COUNTER_FIRST: Final = 1
COUNTER_LAST: Final = 240  # CANopen's largest SYNC counter overflow value
SYNC_ID: Final = 0x080  # CANopen SYNC has no node id


class Reject(enum.StrEnum):
    """Why a frame was rejected: the key of :class:`RejectCounters`."""

    UNKNOWN_ID = "unknown id"
    DLC = "wrong DLC"
    RANGE = "out of range"
    ENUM = "unknown enum value"
    FRAME_TYPE = "not a classic data frame"
    SEQUENCE = "counter out of sequence"
    OTHER = "other"


class RejectedFrameError(FrameError):
    """A FrameError that carries its :class:`Reject` reason, so rejects can be counted by kind."""

    def __init__(self, reason: Reject, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


# --- enumerations: the DBC VAL_ tables (the tests check that they agree) ----------------------


class ControlWord(enum.IntEnum):
    """TORQUE_CMD control word, with CiA 402 controlword command values."""

    DISABLE = 0x00  # disable voltage: no torque
    QUICK_STOP = 0x02  # stop now and latch the quick stop
    ENABLE = 0x0F  # enable operation: apply the commanded torque
    FAULT_RESET = 0x80  # clear a latched fault


class StatusBits(enum.IntFlag):
    """FEEDBACK_VEL status byte; bit 7 is reserved."""

    ENABLED = 0x01
    FAULT = 0x02  # latched, see fault_code
    WATCHDOG_TRIPPED = 0x04
    TORQUE_LIMITED = 0x08
    QUICK_STOP = 0x10
    STALE_COMMAND = 0x20  # no command for the current SYNC arrived in time: previous torque held
    # Synchronous application only: a setpoint arrived after the SYNC that was its deadline, in
    # the period before this SYNC; it acts from this SYNC on, a period late (if not superseded).
    LATE_COMMAND = 0x40


_STATUS_MASK: Final = 0x7F


class FaultCode(enum.IntEnum):
    """Latched drive fault, in FEEDBACK_VEL and in the EMCY manufacturer bytes."""

    NONE = 0
    WATCHDOG_TIMEOUT = 1
    MALFORMED_COMMAND = 2
    OVER_TORQUE_REQUEST = 3
    QUICK_STOP = 4  # emergency stop or commanded quick stop
    COUNTER_SEQUENCE = 5
    OVER_VELOCITY = 6


class NmtState(enum.IntEnum):
    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class EmcyCode(enum.IntEnum):
    """The CiA 301/402 emergency error codes our drive sends (any code is accepted on receive)."""

    NO_ERROR = 0x0000  # error reset
    GENERIC = 0x1000
    PROTOCOL = 0x8200
    RPDO_TIMEOUT = 0x8250
    TORQUE_CONTROL = 0x8300
    VELOCITY_CONTROL = 0x8400
    EXTERNAL = 0x9000  # an emergency stop is an external error


class ErrorRegister(enum.IntFlag):
    """CANopen error register (object 0x1001); bit 6 is reserved."""

    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    DEVICE_PROFILE = 0x20
    MANUFACTURER = 0x80


_COMM: Final = ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION
_PROFILE: Final = ErrorRegister.GENERIC | ErrorRegister.DEVICE_PROFILE
_EMCY_FOR_FAULT: Final[Mapping[FaultCode, tuple[EmcyCode, ErrorRegister]]] = {
    FaultCode.NONE: (EmcyCode.NO_ERROR, ErrorRegister(0)),
    FaultCode.WATCHDOG_TIMEOUT: (EmcyCode.RPDO_TIMEOUT, _COMM),
    FaultCode.MALFORMED_COMMAND: (EmcyCode.PROTOCOL, _COMM),
    FaultCode.OVER_TORQUE_REQUEST: (EmcyCode.TORQUE_CONTROL, _PROFILE),
    FaultCode.QUICK_STOP: (EmcyCode.EXTERNAL, ErrorRegister.GENERIC),
    FaultCode.COUNTER_SEQUENCE: (EmcyCode.PROTOCOL, _COMM),
    FaultCode.OVER_VELOCITY: (EmcyCode.VELOCITY_CONTROL, _PROFILE),
}


# --- scaling ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scaling:
    """Signed linear scaling, physical = raw * scale, range +-raw_limit (all offsets are 0)."""

    scale: float
    raw_limit: int
    unit: str

    @property
    def maximum(self) -> float:  # the DBC minimum is -maximum
        return self.raw_limit * self.scale

    def to_raw(self, name: str, value: float, clip: bool = False) -> int:
        # The physical range check and round() (half to even) are what cantools does, so
        # both accept and produce exactly the same values.
        if not math.isfinite(value):
            raise RejectedFrameError(Reject.RANGE, f"{name}={value!r} is not finite")
        limit = self.maximum
        if clip:
            value = min(max(value, -limit), limit)
        elif not -limit <= value <= limit:
            raise RejectedFrameError(
                Reject.RANGE, f"{name}={value!r} {self.unit} outside +-{limit} {self.unit}"
            )
        return round(value / self.scale)

    def to_si(self, name: str, raw: int) -> float:
        if not -self.raw_limit <= raw <= self.raw_limit:
            raise RejectedFrameError(Reject.RANGE, f"{name} raw {raw} outside +-{self.raw_limit}")
        return raw * self.scale


#: One bit is one count of the rig's 2^17 counts/rev encoders, so the frame loses nothing and
#: int32 covers +-16384 rev (+-102943.7 rad), far beyond the few hundred rad of the rig.
POSITION: Final = Scaling(ENCODER_COUNT_RAD, 2**31 - 1, "rad")
VELOCITY: Final = Scaling(0.01, 2**15 - 1, "rad/s")  # +-327.67 rad/s
TORQUE: Final = Scaling(0.001, 2**15 - 1, "N.m")  # +-32.767 N m


# --- decoded frames and identifiers -----------------------------------------------------------
# NAME is the DBC message name, DLC its length, BASE the CANopen COB-ID base (plus node id).
# Field names are the DBC signal names (FEEDBACK_VEL's status byte is one DBC signal per bit).


@dataclass(frozen=True)
class Sync:
    NAME: ClassVar[str] = "SYNC"
    DLC: ClassVar[int] = 1
    BASE: ClassVar[int] = SYNC_ID  # the node id is not added
    counter: int


@dataclass(frozen=True)
class FeedbackPos:
    NAME: ClassVar[str] = "FEEDBACK_POS"
    DLC: ClassVar[int] = 8
    BASE: ClassVar[int] = 0x180  # TPDO1
    motor_position: float  # rad
    link_position: float  # rad


@dataclass(frozen=True)
class FeedbackVel:
    NAME: ClassVar[str] = "FEEDBACK_VEL"
    DLC: ClassVar[int] = 8
    BASE: ClassVar[int] = 0x280  # TPDO2
    motor_velocity: float  # rad/s
    link_velocity: float  # rad/s
    status: StatusBits
    fault_code: FaultCode
    sync_counter: int  # the SYNC this answers; 0 before the first SYNC


@dataclass(frozen=True)
class TorqueCommand:
    NAME: ClassVar[str] = "TORQUE_CMD"
    DLC: ClassVar[int] = 4
    BASE: ClassVar[int] = 0x200  # RPDO1
    torque: float  # N m
    control_word: ControlWord
    counter: int  # the SYNC this command was computed for


@dataclass(frozen=True)
class LoadCommand:
    NAME: ClassVar[str] = "LOAD_CMD"
    DLC: ClassVar[int] = 3
    BASE: ClassVar[int] = 0x300  # sent by the bench to the load motor
    disturbance_torque: float  # N m
    counter: int


@dataclass(frozen=True)
class Emergency:
    NAME: ClassVar[str] = "EMCY"
    DLC: ClassVar[int] = 8
    BASE: ClassVar[int] = 0x080
    error_code: int  # an EmcyCode from our drive; any uint16 is accepted
    error_register: ErrorRegister
    fault_code: FaultCode
    sync_counter: int = 0  # the last SYNC before the fault


@dataclass(frozen=True)
class Heartbeat:
    NAME: ClassVar[str] = "HEARTBEAT"
    DLC: ClassVar[int] = 1
    BASE: ClassVar[int] = 0x700
    nmt_state: NmtState


Frame: TypeAlias = (
    Sync | FeedbackPos | FeedbackVel | TorqueCommand | LoadCommand | Emergency | Heartbeat
)
_ID_FIELDS: Final[Mapping[str, type[Frame]]] = {
    "sync": Sync, "feedback_pos": FeedbackPos, "feedback_vel": FeedbackVel,
    "torque_cmd": TorqueCommand, "load_cmd": LoadCommand, "emcy": Emergency, "heartbeat": Heartbeat,
}  # fmt: skip
FRAME_TYPES: Final[tuple[type[Frame], ...]] = tuple(_ID_FIELDS.values())


@dataclass(frozen=True)
class FrameIds:
    """The 11-bit identifiers of one node (CANopen predefined connection set)."""

    node_id: int = 1
    sync: int = field(init=False)
    feedback_pos: int = field(init=False)
    feedback_vel: int = field(init=False)
    torque_cmd: int = field(init=False)
    load_cmd: int = field(init=False)
    emcy: int = field(init=False)
    heartbeat: int = field(init=False)
    by_id: Mapping[int, type[Frame]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.node_id
        if isinstance(n, bool) or not isinstance(n, int) or n not in NODE_IDS:
            raise RejectedFrameError(
                Reject.RANGE, f"node_id={n!r} outside {NODE_IDS.start}..{NODE_IDS.stop - 1}")
        for name, frame_type in _ID_FIELDS.items():
            object.__setattr__(self, name, self.id_of(frame_type))
        by_id = {getattr(self, name): frame_type for name, frame_type in _ID_FIELDS.items()}
        object.__setattr__(self, "by_id", by_id)

    def id_of(self, frame_type: type[Frame]) -> int:
        return frame_type.BASE + (0 if frame_type is Sync else self.node_id)


# --- field checks -----------------------------------------------------------------------------


def _uint(name: str, value: int, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RejectedFrameError(Reject.RANGE, f"{name}={value!r} is not an integer")
    if not lo <= value <= hi:
        raise RejectedFrameError(Reject.RANGE, f"{name}={value} outside {lo}..{hi}")
    return value


def _counter(name: str, value: int, echo: bool = False) -> int:
    return _uint(name, value, 0 if echo else COUNTER_FIRST, COUNTER_LAST)


_E = TypeVar("_E", bound=enum.IntEnum)


def _enum(cls: type[_E], name: str, value: int) -> _E:
    try:
        return cls(value)
    except ValueError:
        raise RejectedFrameError(Reject.ENUM, f"{name}={value!r} is not a {cls.__name__}") from None


def _status(value: int) -> StatusBits:
    if _uint("status", value, 0, 0xFF) & ~_STATUS_MASK:
        raise RejectedFrameError(Reject.ENUM, f"status={value:#04x} has reserved bits set")
    return StatusBits(value)


def next_counter(counter: int) -> int:
    """The counter after ``counter``: 1, 2, ..., 240, 1, ..."""
    return _counter("counter", counter) % COUNTER_LAST + 1


# --- encoding ---------------------------------------------------------------------------------

_SYNC = struct.Struct("<B")
_POS = struct.Struct("<ii")
_VEL = struct.Struct("<hhBBBx")  # byte 7 reserved
_TORQUE = struct.Struct("<hBB")
_LOAD = struct.Struct("<hB")
_EMCY = struct.Struct("<HBBB3x")  # bytes 5..7 reserved
_HEARTBEAT = struct.Struct("<B")


def encode_sync(counter: int) -> bytes:
    return _SYNC.pack(_counter("counter", counter))


def encode_feedback_pos(motor_position: float, link_position: float) -> bytes:
    return _POS.pack(
        POSITION.to_raw("motor_position", motor_position),
        POSITION.to_raw("link_position", link_position),
    )


def encode_feedback_vel(
    motor_velocity: float, link_velocity: float, status: int, fault_code: int, sync_counter: int
) -> bytes:
    return _VEL.pack(
        VELOCITY.to_raw("motor_velocity", motor_velocity),
        VELOCITY.to_raw("link_velocity", link_velocity),
        _status(status),
        _enum(FaultCode, "fault_code", fault_code),
        _counter("sync_counter", sync_counter, echo=True),
    )


def encode_torque_command(
    torque: float, control_word: int, counter: int, *, clip: bool = False
) -> bytes:
    return _TORQUE.pack(
        TORQUE.to_raw("torque", torque, clip),
        _enum(ControlWord, "control_word", control_word),
        _counter("counter", counter),
    )


def encode_load_command(disturbance_torque: float, counter: int, *, clip: bool = False) -> bytes:
    return _LOAD.pack(
        TORQUE.to_raw("disturbance_torque", disturbance_torque, clip), _counter("counter", counter)
    )


def encode_emergency(
    error_code: int, error_register: int, fault_code: int, sync_counter: int = 0
) -> bytes:
    return _EMCY.pack(
        _uint("error_code", error_code, 0, 0xFFFF),
        _uint("error_register", error_register, 0, 0xFF),
        _enum(FaultCode, "fault_code", fault_code),
        _counter("sync_counter", sync_counter, echo=True),
    )


def encode_heartbeat(nmt_state: int) -> bytes:
    return _HEARTBEAT.pack(_enum(NmtState, "nmt_state", nmt_state))


def emergency_for(fault: FaultCode, sync_counter: int = 0) -> Emergency:
    """The EMCY a drive sends for ``fault``; ``FaultCode.NONE`` gives the error-reset EMCY."""
    code, register = _EMCY_FOR_FAULT[fault]
    return Emergency(code, register, fault, sync_counter)


def encode(frame: Frame, ids: FrameIds, *, clip: bool = False) -> tuple[int, bytes]:
    """``(arbitration_id, data)`` of a frame object; ``clip`` applies to torques only."""
    match frame:
        case Sync():
            data = encode_sync(frame.counter)
        case FeedbackPos():
            data = encode_feedback_pos(frame.motor_position, frame.link_position)
        case FeedbackVel():
            data = encode_feedback_vel(
                frame.motor_velocity, frame.link_velocity, frame.status, frame.fault_code,
                frame.sync_counter,
            )  # fmt: skip
        case TorqueCommand():
            data = encode_torque_command(frame.torque, frame.control_word, frame.counter, clip=clip)
        case LoadCommand():
            data = encode_load_command(frame.disturbance_torque, frame.counter, clip=clip)
        case Emergency():
            data = encode_emergency(
                frame.error_code, frame.error_register, frame.fault_code, frame.sync_counter
            )
        case Heartbeat():
            data = encode_heartbeat(frame.nmt_state)
        case _:
            raise TypeError(f"not a frame: {frame!r}")
    return ids.id_of(type(frame)), data


# --- decoding ---------------------------------------------------------------------------------


def _decode_sync(data: Buffer) -> Sync:
    return Sync(_counter("counter", _SYNC.unpack(data)[0]))


def _decode_feedback_pos(data: Buffer) -> FeedbackPos:
    motor, link = _POS.unpack(data)
    return FeedbackPos(
        POSITION.to_si("motor_position", motor), POSITION.to_si("link_position", link)
    )


def _decode_feedback_vel(data: Buffer) -> FeedbackVel:
    motor, link, status, fault, sync = _VEL.unpack(data)
    return FeedbackVel(
        VELOCITY.to_si("motor_velocity", motor),
        VELOCITY.to_si("link_velocity", link),
        _status(status),
        _enum(FaultCode, "fault_code", fault),
        _counter("sync_counter", sync, echo=True),
    )


def _decode_torque_command(data: Buffer) -> TorqueCommand:
    torque, control_word, counter = _TORQUE.unpack(data)
    return TorqueCommand(
        TORQUE.to_si("torque", torque),
        _enum(ControlWord, "control_word", control_word),
        _counter("counter", counter),
    )


def _decode_load_command(data: Buffer) -> LoadCommand:
    torque, counter = _LOAD.unpack(data)
    return LoadCommand(TORQUE.to_si("disturbance_torque", torque), _counter("counter", counter))


def _decode_emergency(data: Buffer) -> Emergency:
    # Any error code and register are accepted: dropping an emergency because its code is
    # unfamiliar would hide the fault. Our own manufacturer bytes are checked strictly.
    code, register, fault, sync = _EMCY.unpack(data)
    return Emergency(
        code,
        ErrorRegister(register),
        _enum(FaultCode, "fault_code", fault),
        _counter("sync_counter", sync, echo=True),
    )


def _decode_heartbeat(data: Buffer) -> Heartbeat:
    return Heartbeat(_enum(NmtState, "nmt_state", _HEARTBEAT.unpack(data)[0]))


_DECODERS: Final[Mapping[type[Frame], Callable[[Buffer], Frame]]] = {
    Sync: _decode_sync, FeedbackPos: _decode_feedback_pos, FeedbackVel: _decode_feedback_vel,
    TorqueCommand: _decode_torque_command, LoadCommand: _decode_load_command,
    Emergency: _decode_emergency, Heartbeat: _decode_heartbeat,
}  # fmt: skip


def decode(arbitration_id: int, data: Buffer, ids: FrameIds) -> Frame:
    """The frame object for ``(arbitration_id, data)``; raises only RejectedFrameError."""
    frame_type = ids.by_id.get(arbitration_id)
    if frame_type is None:
        raise RejectedFrameError(
            Reject.UNKNOWN_ID, f"{arbitration_id:#05x} is not a frame of node {ids.node_id}"
        )
    if len(data) != frame_type.DLC:  # exact: another length means another layout
        raise RejectedFrameError(
            Reject.DLC,
            f"{frame_type.NAME} ({arbitration_id:#05x}) has DLC {frame_type.DLC}, got {len(data)}",
        )
    return _DECODERS[frame_type](data)


def decode_message(msg: can.Message, ids: FrameIds) -> Frame:
    """:func:`decode` for a python-can message; only classic 11-bit data frames pass."""
    flags = {"error": msg.is_error_frame, "remote": msg.is_remote_frame,
             "extended-id": msg.is_extended_id, "CAN FD": msg.is_fd}  # fmt: skip
    if kinds := [kind for kind, flag in flags.items() if flag]:
        raise RejectedFrameError(
            Reject.FRAME_TYPE, f"{msg.arbitration_id:#x} is a {'/'.join(kinds)} frame"
        )
    return decode(msg.arbitration_id, msg.data, ids)


# --- counters and reject statistics -----------------------------------------------------------


class CounterCheck:
    """Follows a 1..240 counter (SYNC echo, command counter) and reports gaps and repeats.

    The first counter after construction or :meth:`reset` is taken as is. A bad counter raises
    RejectedFrameError(SEQUENCE) and the check resynchronises on it, so one lost frame is
    reported once rather than on every later frame.
    """

    def __init__(self, name: str = "counter") -> None:
        self.name = name
        self.expected: int | None = None

    def reset(self) -> None:
        self.expected = None

    def expect(self, counter: int) -> None:
        """Set the next expected counter, e.g. to the SYNC counter just sent."""
        self.expected = _counter(self.name, counter)

    def check(self, counter: int) -> None:
        _counter(self.name, counter)
        expected, self.expected = self.expected, next_counter(counter)
        if expected is None or counter == expected:
            return
        ahead = (counter - expected) % COUNTER_LAST
        what = "repeated" if ahead == COUNTER_LAST - 1 else f"{ahead} missed"
        raise RejectedFrameError(
            Reject.SEQUENCE, f"{self.name}: expected {expected}, got {counter} ({what})"
        )


class RejectCounters(Counter[Reject]):
    """Rejected frames by reason: the loop records a bad frame and carries on."""

    def record(self, error: FrameError) -> None:
        self[error.reason if isinstance(error, RejectedFrameError) else Reject.OTHER] += 1

    def __str__(self) -> str:
        return ", ".join(f"{reason}: {n}" for reason, n in self.most_common()) or "no rejects"


# --- bus load ---------------------------------------------------------------------------------

#: Frames on the bus in every control cycle (LOAD_CMD only in disturbance experiments).
CYCLE_FRAMES: Final = (Sync, FeedbackPos, FeedbackVel, TorqueCommand, LoadCommand)
INTERMISSION_BITS: Final = 3  # follows every frame: not part of it, but the bus is busy


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic CAN data frame with an 11-bit identifier and ``dlc`` bytes.

    8n + 44 bits from start of frame to end of frame, plus at most floor((34 + 8n - 1) / 4)
    stuff bits: only the 34 + 8n bits before the CRC delimiter are stuffed, and in the worst
    case each stuff bit starts the next run of five (Davis, Burns, Bril, Lukkien 2007).
    """
    _uint("dlc", dlc, 0, 8)
    return 8 * dlc + 44 + (34 + 8 * dlc - 1) // 4


def cycle_bits(frames: tuple[type[Frame], ...] = CYCLE_FRAMES, *, intermission: bool = True) -> int:
    extra = INTERMISSION_BITS if intermission else 0
    return sum(frame_bits(frame_type.DLC) + extra for frame_type in frames)


def bus_load(
    rate_hz: float = 1000.0,
    bitrate: float = 1_000_000.0,
    frames: tuple[type[Frame], ...] = CYCLE_FRAMES,
    *,
    intermission: bool = True,
) -> float:
    """Worst-case fraction of the bus taken by ``frames`` sent once per cycle at ``rate_hz``."""
    return cycle_bits(frames, intermission=intermission) * rate_hz / bitrate
