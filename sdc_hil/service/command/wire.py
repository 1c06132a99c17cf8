"""The command socket's wire format: pure encoding and validation, no I/O.

One request per line, a UTF-8 JSON object of at most MAX_LINE bytes with its newline:

    {"id": 7, "cmd": "jog", "to": 0.2, "speed": 0.5}

``id`` (optional, a 64-bit integer or a string of at most 128 characters) is echoed in the
reply. Every number must be finite as a float. Verbs and their arguments (angles are link
angles in rad, speeds in rad/s, frequencies in Hz; only the form is checked here, what the rig
allows is the daemon's business):

    status | enable | disable | stop (quick stop) | reset (clear a drive fault)
    jog        exactly one of  to: angle | by: delta;  speed: > 0 (optional)
    limits     action: "show"  |  action: "set", lower, upper  (lower < upper)
    reference  kind: "hold" | "step", value | "sine", amplitude >= 0, frequency > 0,
               offset (optional, 0) | "file", path (a t,angle CSV, see trajectory.py)

One reply per request, one JSON line: ``{"id": 7, "ok": true, ...}`` or ``{"id": 7, "ok":
false, "error": "reason"}``. JSON has no NaN: a non-finite float in a reply is sent as null,
which reads "unknown"; numpy scalars and arrays are sent as numbers and lists. An action
verb's reply may carry ``"message"``: one line for the operator. ``limits`` (show and set)
replies ``soft`` and ``hard``, each ``[lower, upper]`` in rad. ``status`` replies (null where
not known, e.g. before the first feedback):

    service     str    "running", or "safe stop" from a safe stop until `reset`
    controller  str    controller name, e.g. "sdc_mpc"
    rate_hz     float  loop rate
    bus         str    "interface:channel", e.g. "socketcan:can0"
    state       str    the supervisor's mode: "disabled", "enabled", "disabling", "fault",
                       "stopping"
    fault       str    the cause of the present safe stop
    faults      int    safe stops since the daemon started
    drive       {"state": "enabled" | "disabled" | "fault", "fault": str | null}   as the
                drive reports it
    joint       {"link": rad, "motor": rad (motor angle / gear ratio), "velocity": rad/s (link)}
    reference   {"text": str, "value": rad}   what the joint follows, as one line (e.g. "jog to
                0.2000 rad at 0.50 rad/s"), and its value at the next cycle
    limits      {"soft": [rad, rad], "hard": [rad, rad], "angle": str}   "angle": what they
                bound: "link angle", "motor angle / N" or both (limits.output)
    torque      N m    the last commanded motor torque
    disturbance {"motor": rad/s^2, "link": rad/s^2}   the DOB's estimate d_hat = [d1, d2]
    slack       float  the CBF slack of the last step
    loop        {"cycles": int, "deadline_misses": int, "deadline_miss_ratio": float,
                 "feedback_misses": int,            as in jitter.JitterLog.summary()
                 "late_commands": int,              sent later after their SYNC than
                 "modelled_delay_us": float | null, the controller's modelled input delay
                 "commands_without_idle": int}      pieces of command work that found no idle
                                                    time in the loop (idle.py) and ran anyway
    realtime    str    the real-time settings in effect, e.g. "SCHED_FIFO 80, CPU 1, mlockall"
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sdc_hil.errors import SdcError
from sdc_hil.fileio import finite_or_null

MAX_LINE = 4096
MAX_ID_CHARS = 128
VERBS = ("status", "enable", "disable", "stop", "reset", "jog", "limits", "reference")
RequestId = int | str


class RequestError(SdcError, ValueError):
    """A request that cannot be taken as it stands; the message says what is wrong."""


class ReplyError(SdcError, ValueError):
    """A reply line that is not a JSON object with a boolean "ok"."""


@dataclass(frozen=True)
class Peer:
    """The connecting process, from SO_PEERCRED (the kernel's word, not the client's)."""

    pid: int
    uid: int
    gid: int


@dataclass(frozen=True)
class Jog:
    """Exactly one of `to` (target link angle) and `by` (delta) is set; `speed` None: default."""

    to: float | None = None
    by: float | None = None
    speed: float | None = None


@dataclass(frozen=True)
class LimitsShow:
    pass


@dataclass(frozen=True)
class LimitsSet:
    lower: float
    upper: float


@dataclass(frozen=True)
class HoldReference:
    pass


@dataclass(frozen=True)
class StepReference:
    value: float


@dataclass(frozen=True)
class SineReference:
    amplitude: float
    frequency: float
    offset: float = 0.0


@dataclass(frozen=True)
class FileReference:
    path: str


Reference = HoldReference | StepReference | SineReference | FileReference
Args = Jog | LimitsShow | LimitsSet | Reference | None


@dataclass(frozen=True)
class Request:
    """`args` is None for status, enable, disable, stop and reset. `peer` is set by the server."""

    verb: str
    args: Args = None
    id: RequestId | None = None
    peer: Peer | None = None


def shown(value: object) -> str:
    """A value from a request as an error message may show it: short, one line, and never a
    conversion that can fail (a 4000-digit integer, a structure nested a thousand deep)."""
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int):
        return repr(value) if abs(value) < 10**20 else "an integer too large"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return repr(value) if len(value) <= 40 else repr(value[:40]) + "..."
    return "a JSON object" if isinstance(value, dict) else "a JSON array"


def _number(verb: str, obj: Mapping[str, Any], key: str, *, positive: bool = False,
            non_negative: bool = False) -> float:
    """The one path every number of a request takes: finite as a float (JSON's integers are
    unbounded: float() of a 400-digit one overflows), then its sign."""
    value = obj[key]
    number: float | None = None
    # bool is an int in Python, but `true` is not an angle.
    if isinstance(value, int | float) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:
            number = None
    if number is None or not math.isfinite(number):
        raise RequestError(f"{verb}: {key!r} must be a finite number, got {shown(value)}")
    if positive and not number > 0:
        raise RequestError(f"{verb}: {key!r} must be positive, got {shown(value)}")
    if non_negative and number < 0:
        raise RequestError(f"{verb}: {key!r} must not be negative, got {shown(value)}")
    return number


def _keys(verb: str, obj: Mapping[str, Any], required: tuple[str, ...],
          optional: tuple[str, ...] = ()) -> None:
    """Every required key present and nothing unknown: a typo must not pass as a default."""
    missing = [k for k in required if k not in obj]
    if missing:
        raise RequestError(f"{verb}: missing {', '.join(map(repr, missing))}")
    extra = sorted(set(obj) - set(required) - set(optional))
    if extra:
        raise RequestError(f"{verb}: unexpected argument {', '.join(map(shown, extra[:3]))}"
                           + (f" and {len(extra) - 3} more" if len(extra) > 3 else ""))


def _jog(obj: Mapping[str, Any]) -> Jog:
    _keys("jog", obj, (), ("to", "by", "speed"))
    if ("to" in obj) == ("by" in obj):
        raise RequestError("jog: give exactly one of 'to' (angle) and 'by' (delta)")
    speed = _number("jog", obj, "speed", positive=True) if "speed" in obj else None
    if "to" in obj:
        return Jog(to=_number("jog", obj, "to"), speed=speed)
    return Jog(by=_number("jog", obj, "by"), speed=speed)


def _limits(obj: Mapping[str, Any]) -> LimitsShow | LimitsSet:
    action = obj.get("action")
    if action == "show":
        _keys("limits", obj, ("action",))
        return LimitsShow()
    if action == "set":
        _keys("limits", obj, ("action", "lower", "upper"))
        lower, upper = _number("limits", obj, "lower"), _number("limits", obj, "upper")
        if not lower < upper:
            raise RequestError(f"limits: lower {lower:g} must be below upper {upper:g}")
        return LimitsSet(lower, upper)
    raise RequestError(f"limits: 'action' must be \"show\" or \"set\", got {shown(action)}")


def _reference(obj: Mapping[str, Any]) -> Reference:
    kind = obj.get("kind")
    v = f"reference {kind}"
    if kind == "hold":
        _keys(v, obj, ("kind",))
        return HoldReference()
    if kind == "step":
        _keys(v, obj, ("kind", "value"))
        return StepReference(_number(v, obj, "value"))
    if kind == "sine":
        _keys(v, obj, ("kind", "amplitude", "frequency"), ("offset",))
        return SineReference(_number(v, obj, "amplitude", non_negative=True),
                             _number(v, obj, "frequency", positive=True),
                             _number(v, obj, "offset") if "offset" in obj else 0.0)
    if kind == "file":
        _keys(v, obj, ("kind", "path"))
        path = obj["path"]
        if not isinstance(path, str) or not path or "\0" in path:
            raise RequestError(f"{v}: 'path' must be a non-empty string, got {shown(path)}")
        return FileReference(path)
    raise RequestError(
        f"reference: 'kind' must be one of \"hold\", \"step\", \"sine\", \"file\", got "
        f"{shown(kind)}")


_NO_ARGS = ("status", "enable", "disable", "stop", "reset")
_PARSERS = {"jog": _jog, "limits": _limits, "reference": _reference}


def request_id(obj: object) -> RequestId | None:
    """The request's id if it has a valid one: a reply to a bad request still echoes it."""
    if isinstance(obj, dict):
        rid = obj.get("id")
        if isinstance(rid, str) and len(rid) <= MAX_ID_CHARS:
            return rid
        if isinstance(rid, int) and not isinstance(rid, bool) and abs(rid) < 2**63:
            return rid
    return None


def decode_line(line: bytes) -> object:
    """The JSON value of one request line (with or without its newline)."""
    if len(line) > MAX_LINE:
        raise RequestError(f"request larger than {MAX_LINE} bytes")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(f"request is not valid UTF-8: {exc.reason} at byte {exc.start}") \
            from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"request is not valid JSON: {exc}") from None
    except RecursionError:  # deeply nested [[[[...: a hostile line, not a crash
        raise RequestError("request is not valid JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer past sys.get_int_max_str_digits()
        raise RequestError(f"request is not valid JSON: {str(exc)[:80]}") from None


def parse_request(line: bytes) -> Request:
    return request_from(decode_line(line))


def request_from(obj: object) -> Request:
    """The Request a decoded JSON value stands for."""
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object, got {type(obj).__name__}")
    rid = obj.get("id")
    if "id" in obj and request_id(obj) is None:
        raise RequestError(f"'id' must be a 64-bit integer or a string of at most "
                           f"{MAX_ID_CHARS} characters, got {shown(rid)}")
    verb = obj.get("cmd")
    if not isinstance(verb, str) or verb not in VERBS:
        what = "missing 'cmd'" if verb is None else f"unknown command {shown(verb)}"
        raise RequestError(f"{what}; expected one of {', '.join(VERBS)}")
    args = {k: v for k, v in obj.items() if k not in ("id", "cmd")}
    if verb in _NO_ARGS:
        _keys(verb, args, ())
        return Request(verb, None, rid)
    return Request(verb, _PARSERS[verb](args), rid)


def _line(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(finite_or_null(obj), separators=(",", ":"), allow_nan=False).encode() \
        + b"\n"


def encode_reply(reply: Mapping[str, Any]) -> bytes:
    return _line(reply)


def error_reply(rid: RequestId | None, reason: str) -> bytes:
    return _line({"id": rid, "ok": False, "error": reason})


def encode_request(verb: str, /, **args: Any) -> bytes:
    """One request line; validated as the server will, so a bad one fails here already."""
    line = _line({"cmd": verb, **args})
    parse_request(line)
    return line


def parse_reply(line: bytes) -> dict[str, Any]:
    try:
        reply = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReplyError(f"reply is not valid JSON: {exc}") from None
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise ReplyError(f"reply is not an object with a boolean 'ok': {line[:200]!r}")
    return reply
