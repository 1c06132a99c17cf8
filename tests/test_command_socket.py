"""The command socket: wire format, server, client and CLI verbs, against a fake handler.

The daemon's Operator is not here: a FakeHandler records each Request and answers with fixed
figures, refusing a jog outside its soft limits and limits outside its hard ones as the
Operator would. Most tests run the server on its own event loop in a thread, so the blocking
client and the CLI can be called directly. The hostile-client tests run the server in the
test's event loop next to a 1 ms heartbeat task, the in-process stand-in for the control loop:
while the client (another process) misbehaves, no tick may be held up by more than
HEARTBEAT_MAX_LATE_S of work on the loop's thread. That is its CPU time within the tick, not
the tick's wall-clock lateness: other processes of a loaded host delay a tick too, which is
not the server's doing. The permission tests need root (to chown the socket, to run a client
as nobody).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import grp
import json
import logging
import math
import multiprocessing
import os
import shutil
import socket
import stat
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sdc_hil.errors import ConfigError, SdcError
from sdc_hil.runtime.idle import IdleTime
from sdc_hil.service.command import trajectory, verbs
from sdc_hil.service.command.client import BadReply, DaemonTimeout, DaemonUnavailable, request
from sdc_hil.service.command.server import COST_HALF_LIFE_S, CommandServer, CommandSocketError
from sdc_hil.service.command.trajectory import load_trajectory, parse_trajectory
from sdc_hil.service.command.wire import (
    FileReference,
    HoldReference,
    Jog,
    LimitsSet,
    LimitsShow,
    Request,
    RequestError,
    SineReference,
    StepReference,
    encode_reply,
    encode_request,
    parse_reply,
    parse_request,
)
from sdc_hil.threads import BACKGROUND_NICE

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]
HEARTBEAT_MAX_LATE_S = 0.020  # asyncio.sleep is ms-granular; a stall would show as tens of ms
NOBODY = 65534
root_only = pytest.mark.skipif(os.geteuid() != 0,
                               reason="needs root: chown the socket, run a client as nobody")

STATUS = {
    "service": "running", "controller": "sdc_mpc", "rate_hz": 1000.0, "bus": "socketcan:can0",
    "state": "enabled", "drive": {"state": "enabled", "fault": None},
    "joint": {"link": 0.1234, "motor": 0.12341, "velocity": 0.01},
    "reference": {"text": "jog to 0.2000 rad at 0.50 rad/s", "value": 0.1},
    "limits": {"soft": [-0.45, 0.45], "hard": [-0.6, 0.6]},
    "torque": 0.123, "disturbance": {"motor": 0.001, "link": -0.02},
    "loop": {"cycles": 123456, "deadline_misses": 12, "deadline_miss_ratio": 12 / 123456,
             "feedback_misses": 3},
}


class FakeHandler:
    """Records requests; refuses what the Operator would refuse, with a reason."""

    def __init__(self, status: dict[str, Any] | None = None) -> None:
        self.calls: list[Request] = []
        self.status = status or STATUS
        self.soft, self.hard = (-0.45, 0.45), (-0.6, 0.6)

    async def __call__(self, req: Request) -> dict[str, Any]:
        self.calls.append(req)
        a = req.args
        if req.verb == "status":
            return self.status
        if isinstance(a, Jog) and a.to is not None and not self.soft[0] <= a.to <= self.soft[1]:
            return {"ok": False, "error": f"target {a.to:g} rad is outside the soft limits "
                    f"[{self.soft[0]:g}, {self.soft[1]:g}]"}
        if isinstance(a, LimitsSet):
            if a.lower < self.hard[0] or a.upper > self.hard[1]:
                raise SdcError(f"[{a.lower:g}, {a.upper:g}] is outside the hard limits "
                               f"[{self.hard[0]:g}, {self.hard[1]:g}]")
            self.soft = (a.lower, a.upper)
        if isinstance(a, LimitsSet):
            return {"message": "saved", "soft": list(self.soft), "hard": list(self.hard)}
        if req.verb == "limits":
            return {"soft": list(self.soft), "hard": list(self.hard)}
        if req.verb == "reset":
            raise RuntimeError("boom")
        return {"message": f"{req.verb}: done"}


@contextlib.contextmanager
def serving(path: Path, handler: Any = None, **kw: Any) -> Iterator[CommandServer]:
    """The server on its own event loop in a thread."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    server = CommandServer(path, handler or FakeHandler(), **kw)
    try:
        asyncio.run_coroutine_threadsafe(server.start(), loop).result(5)
        yield server
    finally:
        asyncio.run_coroutine_threadsafe(server.close(), loop).result(5)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    return tmp_path / "sdc-hil.sock"


@pytest.fixture
def handler() -> FakeHandler:
    return FakeHandler()


@pytest.fixture
def server(sock_path: Path, handler: FakeHandler) -> Iterator[CommandServer]:
    with serving(sock_path, handler, idle_timeout_s=0.2, max_clients=3) as s:
        yield s


def connect(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(str(path))
    return s


def read_lines(s: socket.socket, n: int) -> list[dict[str, Any]]:
    """n reply lines, fewer if the server closes first."""
    data = b""
    while data.count(b"\n") < n:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    return [json.loads(line) for line in data.splitlines()]


def closed_by_server(s: socket.socket) -> bool:
    try:
        return s.recv(1) == b""
    except ConnectionResetError:
        return True


# --- wire format ------------------------------------------------------------------------------

PARSED = [
    ({"cmd": "status"}, Request("status")),
    ({"cmd": "enable", "id": 3}, Request("enable", None, 3)),
    ({"cmd": "disable", "id": "a"}, Request("disable", None, "a")),
    ({"cmd": "stop"}, Request("stop")),
    ({"cmd": "reset"}, Request("reset")),
    ({"cmd": "jog", "to": 0.2}, Request("jog", Jog(to=0.2))),
    ({"cmd": "jog", "by": -1, "speed": 0.5}, Request("jog", Jog(by=-1.0, speed=0.5))),
    ({"cmd": "limits", "action": "show"}, Request("limits", LimitsShow())),
    ({"cmd": "limits", "action": "set", "lower": -0.4, "upper": 0.4},
     Request("limits", LimitsSet(-0.4, 0.4))),
    ({"cmd": "reference", "kind": "hold"}, Request("reference", HoldReference())),
    ({"cmd": "reference", "kind": "step", "value": 0.1},
     Request("reference", StepReference(0.1))),
    ({"cmd": "reference", "kind": "sine", "amplitude": 0.1, "frequency": 0.5},
     Request("reference", SineReference(0.1, 0.5, 0.0))),
    ({"cmd": "reference", "kind": "sine", "amplitude": 0, "frequency": 2, "offset": -0.1},
     Request("reference", SineReference(0.0, 2.0, -0.1))),
    ({"cmd": "reference", "kind": "file", "path": "/tmp/t.csv"},
     Request("reference", FileReference("/tmp/t.csv"))),
]


@pytest.mark.parametrize(("obj", "expected"), PARSED)
def test_parse_request(obj: dict[str, Any], expected: Request) -> None:
    assert parse_request(json.dumps(obj).encode() + b"\n") == expected
    args = {k: v for k, v in obj.items() if k != "cmd"}
    assert parse_request(encode_request(obj["cmd"], **args)) == expected


# Numbers Python cannot convert, wrong types, deep nesting: once, a 400-digit integer raised
# OverflowError in the handler (no reply, a traceback in the log).
HUGE = b"9" * 400
CLASS_2 = [
    (b'{"cmd": "jog", "to": ' + HUGE + b'}\n', "jog: 'to' must be a finite number, got an "
     "integer too large"),
    (b'{"cmd": "jog", "by": -' + HUGE + b', "speed": 1}\n', "jog: 'by' must be a finite"),
    (b'{"cmd": "jog", "to": 0.1, "speed": ' + HUGE + b'}\n', "jog: 'speed' must be a finite"),
    (b'{"cmd": "limits", "action": "set", "lower": -' + HUGE + b', "upper": ' + HUGE + b'}\n',
     "limits: 'lower' must be a finite number, got an integer too large"),
    (b'{"cmd": "reference", "kind": "sine", "amplitude": ' + HUGE + b', "frequency": 1}\n',
     "reference sine: 'amplitude' must be a finite number, got an integer too large"),
    (b'{"cmd": "reference", "kind": "step", "value": ' + HUGE + b'}\n', "reference step: "),
    (b'{"cmd": "status", "id": ' + HUGE + b'}\n', "'id' must be a 64-bit integer"),
    (b'{"cmd": "status", "id": "' + b"x" * 200 + b'"}\n', "'id' must be a 64-bit integer"),
    (b'{"cmd": ["jog"]}\n', "unknown command a JSON array; expected"),
    (b'{"cmd": {"jog": 1}}\n', "unknown command a JSON object; expected"),
    (b'{"cmd": "jog", "to": {"a": 1}}\n', "jog: 'to' must be a finite number, got a JSON object"),
    (b'{"cmd": "jog", "to": ' + b"[" * 500 + b"]" * 500 + b'}\n',
     "jog: 'to' must be a finite number, got a JSON array"),
    (b'{"cmd": "limits", "action": ' + b"[" * 900 + b"]" * 900 + b'}\n',
     "limits: 'action' must be \"show\" or \"set\", got a JSON array"),
    (b'{"cmd": "reference", "kind": "file", "path": ["/etc/shadow"]}\n',
     "reference file: 'path' must be a non-empty string, got a JSON array"),
    (b'{"cmd": "reference", "kind": "x' + b"y" * 3000 + b'"}\n',
     "reference: 'kind' must be one of"),
    (b'{"cmd": "enable", "' + b"k" * 3000 + b'": 1}\n', "enable: unexpected argument 'kkkk"),
]


BAD = [
    (b"{not json\n", "request is not valid JSON"),
    (b"[1, 2]\n", "request must be a JSON object, got list"),
    (b'"status"\n', "request must be a JSON object, got str"),
    (b'{"id": 1}\n', "missing 'cmd'; expected one of status, enable"),
    (b'{"cmd": "fly"}\n', "unknown command 'fly'; expected one of status, enable, disable"),
    (b'{"cmd": "status", "id": 1.5}\n', "'id' must be a 64-bit integer or a string of at most "
     "128 characters, got 1.5"),
    (b'{"cmd": "enable", "now": true}\n', "enable: unexpected argument 'now'"),
    (b'{"cmd": "jog", "to": "abc"}\n', "jog: 'to' must be a finite number, got 'abc'"),
    (b'{"cmd": "jog", "to": true}\n', "jog: 'to' must be a finite number, got True"),
    (b'{"cmd": "jog", "to": NaN}\n', "jog: 'to' must be a finite number, got nan"),
    (b'{"cmd": "jog", "by": Infinity}\n', "jog: 'by' must be a finite number, got inf"),
    (b'{"cmd": "jog", "to": 1e999}\n', "jog: 'to' must be a finite number, got inf"),
    (b'{"cmd": "jog", "to": 0.1, "by": 0.1}\n', "jog: give exactly one of 'to' (angle) and"),
    (b'{"cmd": "jog"}\n', "jog: give exactly one of"),
    (b'{"cmd": "jog", "to": 0.1, "speed": 0}\n', "jog: 'speed' must be positive, got 0"),
    (b'{"cmd": "jog", "to": 0.1, "sped": 1}\n', "jog: unexpected argument 'sped'"),
    (b'{"cmd": "limits"}\n', "limits: 'action' must be \"show\" or \"set\", got None"),
    (b'{"cmd": "limits", "action": "set", "lower": 1}\n', "limits: missing 'upper'"),
    (b'{"cmd": "limits", "action": "set", "lower": 1, "upper": 1}\n',
     "limits: lower 1 must be below upper 1"),
    (b'{"cmd": "limits", "action": "show", "lower": 1}\n', "limits: unexpected argument"),
    (b'{"cmd": "reference"}\n', "reference: 'kind' must be one of"),
    (b'{"cmd": "reference", "kind": "sine", "amplitude": -1, "frequency": 1}\n',
     "reference sine: 'amplitude' must not be negative, got -1"),
    (b'{"cmd": "reference", "kind": "sine", "amplitude": 1, "frequency": 0}\n',
     "reference sine: 'frequency' must be positive"),
    (b'{"cmd": "reference", "kind": "file", "path": ""}\n',
     "reference file: 'path' must be a non-empty string"),
    (b'{"cmd": "reference", "kind": "step"}\n', "reference step: missing 'value'"),
    (b'\xff\xfe{"cmd": "status"}\n', "request is not valid UTF-8: invalid start byte at byte 0"),
    (b"[" * 100_000 + b"\n", "request larger than 4096 bytes"),
    (b"[" * 4000 + b"]" * 4000 + b"\n", "request larger than 4096 bytes"),
    (b"[" * 2000 + b"]" * 2000 + b"\n", "request is not valid JSON: nested too deeply"),
    (b"[" * 100 + b"]" * 100 + b"\n", "request must be a JSON object, got list"),
] + CLASS_2



@pytest.mark.parametrize(("line", "message"), BAD)
def test_parse_request_refuses_with_a_reason(line: bytes, message: str) -> None:
    with pytest.raises(RequestError, match="^" + _re(message)):
        parse_request(line)


def _re(text: str) -> str:
    import re

    return re.escape(text)


def test_encode_request_validates() -> None:
    with pytest.raises(RequestError, match="jog: 'speed' must be positive"):
        encode_request("jog", to=0.1, speed=-1.0)
    with pytest.raises(RequestError, match="must be a finite number"):
        encode_request("jog", to=math.nan)


@given(st.binary(max_size=300))
def test_parse_request_only_raises_request_error_on_bytes(line: bytes) -> None:
    with contextlib.suppress(RequestError):
        parse_request(line)


NUMBERS = (st.integers() | st.integers(min_value=10**300, max_value=10**1000).map(
    lambda n: n * (-1) ** (n % 2)) | st.floats())
JSON = st.recursive(st.none() | st.booleans() | NUMBERS | st.text(),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(), c, max_size=3),
                    max_leaves=10)


@given(st.sampled_from(["status", "jog", "limits", "reference", "x"]),
       st.dictionaries(st.sampled_from(["id", "to", "by", "speed", "action", "lower", "upper",
                                        "kind", "value", "amplitude", "frequency", "offset",
                                        "path"]), JSON, max_size=5))
def test_parse_request_only_raises_request_error_on_objects(verb: str,
                                                            args: dict[str, Any]) -> None:
    with contextlib.suppress(RequestError):
        parse_request(json.dumps({"cmd": verb, **args}).encode())


def test_replies() -> None:
    line = encode_reply({"id": 1, "ok": True, "x": math.nan, "y": [math.inf, 1.5],
                         "n": np.int64(3), "a": np.array([0.5, np.nan])})
    assert line == b'{"id":1,"ok":true,"x":null,"y":[null,1.5],"n":3,"a":[0.5,null]}\n'
    assert parse_reply(line)["a"] == [0.5, None]
    for bad in (b"nope\n", b"[1]\n", b'{"ok": 1}\n', b"\xff\n"):
        with pytest.raises(SdcError, match="reply is not"):
            parse_reply(bad)


# --- trajectory files -------------------------------------------------------------------------

def test_trajectory_interpolates_and_holds_the_last_value(tmp_path: Path) -> None:
    f = tmp_path / "t.csv"
    f.write_text("# a ramp\nt,angle\n0.0, 0.0\n\n0.5,0.2  # up\n2.0,0.2\n3.0,-0.1\n")
    tr = load_trajectory(f)
    np.testing.assert_allclose(tr.t, [0.0, 0.5, 2.0, 3.0], rtol=0, atol=0)
    assert tr.duration == 3.0
    for t, want in [(-1.0, 0.0), (0.25, 0.1), (1.0, 0.2), (2.5, 0.05), (3.0, -0.1), (99, -0.1)]:
        np.testing.assert_allclose(tr(t), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("text", "message"), [
    ("", "no points"),
    ("0,1,2\n", "line 1: expected 't,angle'"),
    ("0,a\n", "line 1: expected two numbers"),
    ("0,nan\n", "line 1: values must be finite"),
    ("-1,0\n", "line 1: the first t must be >= 0"),
    ("0,0\n1,0\n1,0\n", "line 3: t must increase strictly, got 1 after 1"),
])
def test_trajectory_errors_name_the_line(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=_re(f"f.csv: {message}")):
        parse_trajectory(text, "f.csv")


def test_trajectory_file_missing(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_trajectory(tmp_path / "none.csv")


# --- server and client ------------------------------------------------------------------------

@pytest.mark.parametrize(("obj", "expected"), PARSED)
def test_every_verb_round_trips(server: CommandServer, handler: FakeHandler,
                                obj: dict[str, Any], expected: Request) -> None:
    args = {k: v for k, v in obj.items() if k not in ("cmd", "id")}
    reply = request(server.path, obj["cmd"], **args)
    got = handler.calls[-1]
    assert got.verb == expected.verb and got.args == expected.args
    assert got.peer is not None
    assert (got.peer.pid, got.peer.uid, got.peer.gid) == (os.getpid(), os.getuid(),
                                                          os.getgid())
    if obj["cmd"] == "reset":
        assert reply["ok"] is False and reply["error"] == "internal error in reset: " \
            "RuntimeError: boom"
    else:
        assert reply["ok"] is True


def test_bad_requests_get_a_reason_and_the_connection_stays(server: CommandServer,
                                                            handler: FakeHandler,
                                                            caplog: pytest.LogCaptureFixture
                                                            ) -> None:
    lines = [b"garbage\n", b"[]\n", b'{"id": 7, "cmd": "fly"}\n', b"\xc3\x28\n",
             b'{"id": 8, "cmd": "jog", "to": 0.1, "by": 0.1}\n', b'{"id": 9, "cmd": "status"}\n']
    with caplog.at_level(logging.WARNING), connect(server.path) as s:
        s.sendall(b"".join(lines))
        replies = read_lines(s, len(lines))
    assert [r["ok"] for r in replies] == [False] * 5 + [True]
    assert [r["id"] for r in replies] == [None, None, 7, None, 8, 9]
    assert replies[0]["error"].startswith("request is not valid JSON")
    assert replies[2]["error"].startswith("unknown command 'fly'")
    assert replies[3]["error"].startswith("request is not valid UTF-8")
    assert [c.verb for c in handler.calls] == ["status"]  # nothing malformed reached it
    assert f"bad request from pid {os.getpid()} uid {os.getuid()}" in caplog.text


def test_unconvertible_numbers_wrong_types_and_nesting_are_bad_requests(
        sock_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Every member of CLASS_2 over the socket: one error reply each (its id echoed where it
    has a valid one), counted as a bad request, and nothing logged at ERROR or with a
    traceback; the handler never sees one."""
    handler = FakeHandler()
    lines = [line[:-1].replace(b'{"cmd"', b'{"id": %d, "cmd"' % i, 1) + b"\n"
             if b'"id"' not in line else line for i, (line, _) in enumerate(CLASS_2)]
    with caplog.at_level(logging.DEBUG), serving(sock_path, handler, max_bad=1000) as server:
        with connect(server.path) as s:
            s.sendall(b"".join(lines) + b'{"id": "last", "cmd": "status"}\n')
            replies = read_lines(s, len(lines) + 1)
        for _ in range(100):  # the disconnect is logged once the server has seen it
            if "bad requests in all" in caplog.text:
                break
            time.sleep(0.01)
    assert len(replies) == len(lines) + 1
    for i, (reply, (line, message)) in enumerate(zip(replies, CLASS_2, strict=False)):
        assert reply["ok"] is False and reply["error"].startswith(message), line[:60]
        assert "\n" not in reply["error"] and len(reply["error"]) < 200
        assert reply["id"] == (i if b'"id"' not in line else None)
    assert replies[-1]["ok"] is True and [c.verb for c in handler.calls] == ["status"]
    assert f"sent {len(CLASS_2)} bad requests in all" in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    assert "Traceback" not in caplog.text


def test_oversized_request_is_refused_and_closed(server: CommandServer,
                                                 handler: FakeHandler) -> None:
    with connect(server.path) as s:
        s.sendall(b'{"cmd": "status", "pad": "' + b"x" * 5000)
        assert read_lines(s, 1) == [{"id": None, "ok": False,
                                     "error": "request larger than 4096 bytes"}]
        assert closed_by_server(s)
    with connect(server.path) as s:  # a long line that does end, in one chunk
        s.sendall(b'{"cmd": "status", "pad": "' + b"x" * 5000 + b'"}\n')
        assert read_lines(s, 1)[0]["error"] == "request larger than 4096 bytes"
        assert closed_by_server(s)
    assert handler.calls == []


def test_half_written_request_times_out(server: CommandServer, handler: FakeHandler) -> None:
    with connect(server.path) as s:
        s.sendall(b'{"cmd": "sta')
        t0 = time.monotonic()
        reply = read_lines(s, 1)
        waited = time.monotonic() - t0
        assert reply == [{"id": None, "ok": False,
                          "error": "request not finished by a newline within 0.2 s"}]
        assert closed_by_server(s)
    assert 0.15 < waited < 2.0
    assert handler.calls == []


def test_a_trickled_request_has_one_deadline_from_its_first_byte(sock_path: Path) -> None:
    """A byte now and then does not keep a line open: the deadline runs from its start."""
    with serving(sock_path, idle_timeout_s=0.3) as server, connect(server.path) as s:
        t0 = time.monotonic()
        with contextlib.suppress(OSError):
            for byte in b'{"cmd": "status"':
                s.sendall(bytes([byte]))
                time.sleep(0.05)
                if time.monotonic() - t0 > 3:
                    break
        waited = time.monotonic() - t0
        assert read_lines(s, 1) == [{"id": None, "ok": False,
                                     "error": "request not finished by a newline within 0.3 s"}]
    # 16 bytes 50 ms apart take 0.8 s, and a deadline per byte would cut 0.3 s after the last.
    assert waited < 0.7


def test_idle_connection_without_a_started_line_stays_open(server: CommandServer) -> None:
    with connect(server.path) as s:
        time.sleep(0.4)  # twice the idle timeout
        s.sendall(b'{"cmd": "status"}\n')
        assert read_lines(s, 1)[0]["ok"] is True


def test_when_full_the_client_idle_longest_makes_room(sock_path: Path) -> None:
    with serving(sock_path, max_clients=2, evict_after_s=0.3) as server:
        old, recent = connect(server.path), connect(server.path)
        try:
            time.sleep(0.5)
            recent.sendall(b'{"cmd": "status"}\n')
            assert read_lines(recent, 1)[0]["ok"] is True
            assert request(server.path, "status")["ok"]  # a third: room made
            assert read_lines(old, 1) == [{"id": None, "ok": False, "error":
                                           "closed after 0.3 s idle to make room (2 clients "
                                           "at most)"}]
            assert closed_by_server(old)
            recent.sendall(b'{"cmd": "status"}\n')  # the active one was kept
            assert read_lines(recent, 1)[0]["ok"] is True
        finally:
            old.close()
            recent.close()


def test_an_evicted_client_makes_room_once(sock_path: Path) -> None:
    # The idle ones are made idle for longer than evict_after_s by moving their last activity
    # back, not by a wait: the burst's clients, new, then stay far from idle however long a
    # loaded host takes between their connects and their requests.
    with serving(sock_path, max_clients=2, evict_after_s=10.0) as server:
        idle = [connect(server.path), connect(server.path)]
        deadline = time.monotonic() + 10
        while len(server._clients) < 2:
            assert time.monotonic() < deadline, "the idle clients were not accepted"
            time.sleep(0.01)
        for _, client in server._clients.values():
            client.active -= 20.0
        burst = [connect(server.path) for _ in range(3)]  # at once: in the same accept
        time.sleep(0.1)  # all three accepted before any request
        try:
            for s in burst:
                s.sendall(b'{"cmd": "status"}\n')
            replies = [read_lines(s, 1)[0] for s in burst]
            # Two take the idle ones' places; the third finds no idle one left to close.
            assert sorted(r["ok"] for r in replies) == [False, True, True], replies
            assert sum("too many clients (2)" in r.get("error", "") for r in replies) == 1
            for s in idle:
                assert "closed after 10 s idle" in read_lines(s, 1)[0]["error"]
                assert closed_by_server(s)
        finally:
            for s in idle + burst:
                s.close()


@pytest.mark.parametrize("others", ["pollers", "pollers and silent connects", "deaf clients"])
def test_stop_and_disable_get_through_whatever_the_other_clients_do(
        sock_path: Path, others: str) -> None:
    """Every slot held by clients that poll status (never idle long enough to be closed), and
    then also every overflow place by connections that send nothing, or by clients that send
    requests and never read the replies: stop and disable are carried out on every try, while
    any other verb is refused as too many clients. (Once, 8 pollers locked `stop` out.)"""
    handler = FakeHandler()
    with serving(sock_path, handler, max_clients=3, idle_timeout_s=1.0,
                 evict_after_s=10.0) as server:
        quit_ = threading.Event()

        def poll(s: socket.socket) -> None:
            with contextlib.suppress(OSError):
                while not quit_.wait(0.02):
                    s.sendall(b'{"cmd": "status"}\n')
                    read_lines(s, 1)

        held = [connect(server.path) for _ in range(3)]
        for s in held:
            s.sendall(b'{"cmd": "status"}\n')
            assert read_lines(s, 1)[0]["ok"] is True
        if others == "deaf clients":
            for s in held:  # asks on and on, reads nothing
                s.setblocking(False)
                with contextlib.suppress(BlockingIOError):
                    s.sendall(b'{"cmd": "status"}\n' * 200)
            pollers = []
        else:
            pollers = [threading.Thread(target=poll, args=(s,)) for s in held]
        for t in pollers:
            t.start()
        silent = ([connect(server.path) for _ in range(6)]
                  if others == "pollers and silent connects" else [])
        try:
            for attempt in range(4):
                for verb in ("stop", "disable"):
                    reply = request(server.path, verb)
                    assert reply["ok"] is True, (attempt, verb, reply)
                    assert reply["message"] == f"{verb}: done"
                if others == "pollers and silent connects":  # the flood goes on meanwhile
                    silent += [connect(server.path) for _ in range(3)]
            if others != "deaf clients":
                refused = request(server.path, "enable")
                assert refused["ok"] is False and "too many clients (3)" in refused["error"]
        finally:
            quit_.set()
            for t in pollers:
                t.join(5)
            for s in held + silent:
                s.close()
    assert [c.verb for c in handler.calls].count("stop") == 4
    assert [c.verb for c in handler.calls].count("disable") == 4


def test_a_flood_of_refused_connections_logs_one_warning_a_second(
        server: CommandServer, caplog: pytest.LogCaptureFixture) -> None:
    held = [connect(server.path) for _ in range(3)]
    try:
        for s in held:
            s.sendall(b'{"cmd": "status"}\n')
            assert read_lines(s, 1)[0]["ok"] is True
        with caplog.at_level(logging.WARNING, logger="sdc_hil.service.command.server"):
            for _ in range(20):
                with connect(server.path) as extra:
                    extra.sendall(b'{"cmd": "enable"}\n')
                    assert "too many clients" in read_lines(extra, 1)[0]["error"]
        refusals = [r for r in caplog.records if "refused" in r.getMessage()]
        assert 1 <= len(refusals) <= 3, [r.getMessage() for r in refusals]
    finally:
        for s in held:
            s.close()


def test_a_request_still_waiting_for_idle_time_at_close_is_not_executed(
        sock_path: Path, handler: FakeHandler) -> None:
    idle = IdleTime(max_wait_s=0.05)  # its waits all end within close()'s second
    idle.close()  # a loop whose cycles never end in time
    with serving(sock_path, handler, loop_idle=idle) as server:
        s = connect(server.path)
        s.sendall(b'{"cmd": "enable"}\n')
        time.sleep(0.05)
    s.close()
    assert handler.calls == []


def test_the_learnt_cost_of_a_piece_of_work_halves_every_half_life() -> None:
    server = CommandServer("/nonexistent/s.sock", FakeHandler())
    server._cost_ns, server._cost_at = 1_000_000, time.monotonic() - COST_HALF_LIFE_S
    assert server._need() == pytest.approx(500_000, rel=0.05)


def test_too_many_clients_are_refused_politely(server: CommandServer) -> None:
    held = [connect(server.path) for _ in range(3)]
    try:
        for s in held:  # each accepted and served
            s.sendall(b'{"cmd": "status"}\n')
            assert read_lines(s, 1)[0]["ok"] is True
        too_many = {"id": None, "ok": False, "error": "too many clients (3): only stop and "
                    "disable are taken now; try again later"}
        with connect(server.path) as extra:
            extra.sendall(b'{"cmd": "status"}\n')
            assert read_lines(extra, 1) == [too_many]
            assert closed_by_server(extra)
        with connect(server.path) as silent:  # no request within idle_timeout_s
            assert read_lines(silent, 1) == [too_many]
            assert closed_by_server(silent)
    finally:
        for s in held:
            s.close()
    for _ in range(100):  # the slots free up once the server has seen them go
        if request(server.path, "status")["ok"]:
            break
        time.sleep(0.01)


def test_handler_refusal_and_crash_become_error_replies(server: CommandServer,
                                                        caplog: pytest.LogCaptureFixture
                                                        ) -> None:
    with caplog.at_level(logging.WARNING):
        refused = request(server.path, "limits", action="set", lower=-1.0, upper=0.3)
        crashed = request(server.path, "reset")
        after = request(server.path, "status")
    assert refused == {"id": refused["id"], "ok": False,
                       "error": "[-1, 0.3] is outside the hard limits [-0.6, 0.6]"}
    assert crashed["ok"] is False and "RuntimeError: boom" in crashed["error"]
    assert after["ok"] is True
    crash = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(crash) == 1 and crash[0].exc_info is not None  # the traceback is logged


def test_jog_beyond_soft_limits_is_refused_with_a_reason(server: CommandServer) -> None:
    reply = request(server.path, "jog", to=0.9)
    assert reply["ok"] is False
    assert reply["error"] == "target 0.9 rad is outside the soft limits [-0.45, 0.45]"


def test_close_ends_clients_and_a_stuck_handler(sock_path: Path,
                                                caplog: pytest.LogCaptureFixture) -> None:
    async def stuck(req: Request) -> dict[str, Any]:
        await asyncio.Event().wait()
        return {}

    async def main() -> float:
        server = CommandServer(sock_path, stuck)
        await server.start()
        idle = await asyncio.to_thread(connect, sock_path)
        busy = await asyncio.to_thread(connect, sock_path)
        busy.sendall(b'{"cmd": "enable"}\n')
        await asyncio.sleep(0.1)
        t0 = time.monotonic()
        await server.close()
        took = time.monotonic() - t0
        assert closed_by_server(idle) and closed_by_server(busy)
        idle.close()
        busy.close()
        return took

    with caplog.at_level(logging.DEBUG):
        took = asyncio.run(main())
    assert 0.9 < took < 3.0
    assert not sock_path.exists()
    assert "its request was cancelled at close" in caplog.text
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR] == []


# --- hostile clients next to a 1 ms heartbeat -------------------------------------------------

async def heartbeat(stop: asyncio.Event, late: list[float]) -> None:
    """Ticks every 1 ms; records how late each tick woke through work on this thread: the
    wall-clock lateness, but at most the thread's CPU time spent meanwhile."""
    loop = asyncio.get_running_loop()
    while not stop.is_set():
        due = loop.time() + 0.001
        cpu = time.thread_time()
        await asyncio.sleep(0.001)
        late.append(min(loop.time() - due, time.thread_time() - cpu))


def never_reads(path: Path, data: bytes) -> None:
    with connect(path) as s, contextlib.suppress(OSError):
        s.sendall(data)
        time.sleep(10)  # until the server drops us, never reading (recv would show EOF)


def half_writes(path: Path, data: bytes) -> None:
    with connect(path) as s, contextlib.suppress(OSError):
        s.sendall(data)
        s.recv(4096)


BIG_STATUS = {**STATUS, "pad": "x" * 8000}  # so that few replies fill the socket buffers
HOSTILE = {
    # A status flood whose replies (8 KB each) no one reads: dropped at the buffer limit.
    "never reads": (never_reads, b'{"cmd": "status"}\n' * 3000, "does not read its replies"),
    # Garbage lines: the connection is closed after max_bad of them.
    "garbage flood": (never_reads, b"garbage\n" * 200_000, "bad requests: closing"),
    "oversized": (half_writes, b"x" * 1_000_000, "larger than 4096 bytes"),
    "half-written": (half_writes, b'{"cmd": "status"', "unfinished"),
}


@pytest.mark.parametrize("case", HOSTILE)
def test_hostile_client_cannot_stall_the_event_loop(sock_path: Path, case: str,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    client, data, logged = HOSTILE[case]
    handler = FakeHandler(BIG_STATUS)

    async def main() -> list[float]:
        stop, late = asyncio.Event(), []
        async with CommandServer(sock_path, handler, idle_timeout_s=0.3) as server:
            # Another process, as a hostile client would be: a thread would share our GIL.
            hostile = multiprocessing.get_context("fork").Process(target=client,
                                                                  args=(sock_path, data))
            hostile.start()
            # The heartbeat from here: forking the test process (the whole suite's memory)
            # is our work, not the client's (beside a CPU-bound job in CI one tick came 84 ms
            # late: this fork or a collection, not told apart).
            beat = asyncio.create_task(heartbeat(stop, late))
            t0 = time.monotonic()
            while time.monotonic() - t0 < 10 and (time.monotonic() - t0 < 0.5
                                                   or logged not in caplog.text):
                await asyncio.sleep(0.05)
            # A well-behaved client is still served meanwhile.
            ok = await asyncio.to_thread(request, server.path, "status")
            assert ok["ok"] is True
        stop.set()
        await beat
        hostile.kill()
        hostile.join()
        return late

    # The suite's objects out of the collector's way, as the daemon freezes its setup's: a
    # full collection over them is this process's pause, not the server's.
    gc.collect()
    gc.freeze()
    try:
        with caplog.at_level(logging.WARNING, logger="sdc_hil.service.command.server"):
            late = asyncio.run(main())
    finally:
        gc.unfreeze()
    assert logged in caplog.text
    assert len(late) > 50
    assert max(late) < HEARTBEAT_MAX_LATE_S, f"heartbeat late by up to {max(late) * 1e3:.1f} ms"
    if client is never_reads:
        assert len(handler.calls) < 2000  # dropped long before its requests were all answered


def test_a_client_is_served_at_most_rate_per_s(sock_path: Path) -> None:
    """A flood of valid requests waits in its own socket buffer, not in the loop's time."""
    handler = FakeHandler()
    with serving(sock_path, handler, rate_per_s=50.0, burst=5), connect(sock_path) as s:
        t0 = time.monotonic()
        s.sendall(b'{"cmd": "status"}\n' * 30)
        replies = b""
        while replies.count(b"\n") < 30:
            replies += s.recv(65536)
        took = time.monotonic() - t0
    assert len(handler.calls) == 30
    assert took >= (30 - 5) / 50.0 * 0.95  # the burst at once, then 50 a second


def test_a_connection_is_closed_after_max_bad_requests(sock_path: Path) -> None:
    with serving(sock_path, max_bad=3), connect(sock_path) as s:
        s.sendall(b"no\n" * 10)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    lines = data.decode().splitlines()
    assert len(lines) == 4 and "3 bad requests: closing" in lines[-1]


# --- the socket file --------------------------------------------------------------------------

def test_a_fifo_is_not_read_as_a_trajectory(tmp_path: Path) -> None:
    fifo = tmp_path / "t.csv"
    os.mkfifo(fifo)  # opening it to read would wait for a writer forever
    with pytest.raises(ConfigError, match="not a regular file"):
        asyncio.run(asyncio.wait_for(trajectory.load_elsewhere(fifo, [tmp_path]), 30))


@root_only
def test_the_trajectory_loader_leaves_the_loops_real_time_priority(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Forked from a SCHED_FIFO thread, as the daemon's loop thread is: the child is not."""
    monkeypatch.setattr(trajectory, "_LOADER", "import os, sys; print(os.sched_getscheduler(0), "
                        "os.getpriority(os.PRIO_PROCESS, 0), file=sys.stderr); sys.exit(2)")
    said: list[BaseException] = []

    def from_a_real_time_thread() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        try:
            trajectory._load_in_child(str(tmp_path / "t.csv"))
        except ConfigError as exc:
            said.append(exc)

    worker = threading.Thread(target=from_a_real_time_thread)
    worker.start()
    worker.join(60)
    assert len(said) == 1
    assert str(said[0]).endswith(f": {os.SCHED_OTHER} {BACKGROUND_NICE}"), said


def test_socket_mode_and_removal(sock_path: Path) -> None:
    with serving(sock_path):
        st_ = os.stat(sock_path)
        assert stat.S_ISSOCK(st_.st_mode) and stat.S_IMODE(st_.st_mode) == 0o660
    assert not sock_path.exists()


@root_only
def test_owner_and_group_applied(sock_path: Path) -> None:
    with serving(sock_path, owner="root", group=grp.getgrnam("daemon").gr_gid, mode=0o640):
        st_ = os.stat(sock_path)
        assert (st_.st_uid, st_.st_gid, stat.S_IMODE(st_.st_mode)) == (0, 1, 0o640)


@pytest.mark.parametrize("mode", [0o666, 0o777, 0o662, 0o604, 0o661, 0o7777])
def test_a_socket_mode_open_to_every_user_is_refused(sock_path: Path, mode: int) -> None:
    with pytest.raises(CommandSocketError, match="(lets every local user|not a permission)"):
        asyncio.run(CommandServer(sock_path, FakeHandler(), mode=mode).start())
    assert not sock_path.exists()


def test_an_owner_other_than_the_daemons_user_is_refused(sock_path: Path) -> None:
    other = NOBODY if os.geteuid() != NOBODY else 0
    for owner in (other, "nobody" if other == NOBODY else "root"):
        with pytest.raises(CommandSocketError, match="is not the daemon's user .* `group:`"):
            asyncio.run(CommandServer(sock_path, FakeHandler(), owner=owner).start())
    assert not sock_path.exists()
    with serving(sock_path, owner=os.geteuid(), mode=0o600):  # its own: taken
        assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o600


def test_trajectory_files_are_confined_to_their_directories(tmp_path: Path) -> None:
    """What a client names is read only inside the configured directories (symlinks
    resolved, before and after the open), and no error shows a byte of what was read or a
    descriptor number."""
    allowed, outside = tmp_path / "trajectories", tmp_path / "elsewhere"
    allowed.mkdir()
    outside.mkdir()
    secret = outside / "secret.csv"
    secret.write_text("0, 0\n1, 0.1\n")
    (allowed / "link.csv").symlink_to(secret)
    (allowed / "ok.csv").write_text("\ufeff0, 0\n1, 0.05\n")  # a byte-order mark: skipped
    (allowed / "binary.csv").write_bytes(b"0, 0\n\xff\xfe\x00secret\n")
    (allowed / "adir").mkdir()
    dirs = [allowed]
    assert list(load_trajectory(allowed / "ok.csv", dirs).angle) == [0.0, 0.05]
    for path in (secret, allowed / "link.csv", allowed / ".." / "elsewhere" / "secret.csv",
                 Path("/etc/shadow"), Path("/dev/zero")):
        with pytest.raises(ConfigError, match="not inside the trajectory directories"):
            load_trajectory(path, dirs)
    with pytest.raises(ConfigError, match="no points|not inside|file not found"):
        load_trajectory(allowed / "missing.csv", [])
    with pytest.raises(ConfigError) as binary:
        load_trajectory(allowed / "binary.csv", dirs)
    assert str(binary.value).endswith("not UTF-8 text (at byte 5)")
    assert "0xff" not in str(binary.value) and "secret" not in str(binary.value)
    with pytest.raises(ConfigError) as a_dir:
        load_trajectory(allowed / "adir", dirs)
    assert str(a_dir.value) == f"{allowed / 'adir'}: not a regular file (a directory)"
    # The daemon's loader process is confined the same way.
    with pytest.raises(ConfigError, match="not inside the trajectory directories"):
        asyncio.run(trajectory.load_elsewhere(allowed / "link.csv", dirs))
    with pytest.raises(ConfigError, match=r"not inside the trajectory directories \(none"):
        asyncio.run(trajectory.load_elsewhere(allowed / "ok.csv"))
    traj, _ = asyncio.run(trajectory.load_elsewhere(allowed / "ok.csv", dirs))
    assert list(traj.angle) == [0.0, 0.05]


def test_unknown_owner_group_and_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(CommandSocketError, match="unknown user 'no-such-user'"):
        asyncio.run(CommandServer(tmp_path / "s", FakeHandler(), owner="no-such-user").start())
    with pytest.raises(CommandSocketError, match="unknown group 'no-such-group'"):
        asyncio.run(CommandServer(tmp_path / "s", FakeHandler(), group="no-such-group").start())
    with pytest.raises(CommandSocketError, match=f"directory {tmp_path / 'none'} for the"):
        asyncio.run(CommandServer(tmp_path / "none" / "s", FakeHandler()).start())
    assert not (tmp_path / "s").exists()


def test_stale_socket_replaced_live_one_refused(sock_path: Path) -> None:
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_path))  # bound, never listening: what a crashed daemon leaves
    stale.close()
    with serving(sock_path) as first:
        with pytest.raises(CommandSocketError,
                           match=f"another sdc-hil daemon is listening on {sock_path}"):
            asyncio.run(CommandServer(sock_path, FakeHandler()).start())
        assert request(first.path, "status")["ok"] is True  # untouched by the second one


def test_a_file_that_is_not_a_socket_is_kept(sock_path: Path) -> None:
    sock_path.write_text("keep me")
    with pytest.raises(CommandSocketError, match="exists and is not a socket"):
        asyncio.run(CommandServer(sock_path, FakeHandler()).start())
    assert sock_path.read_text() == "keep me"


@pytest.fixture
def public_dir() -> Iterator[Path]:
    """A directory `nobody` can traverse (pytest's tmp_path is 0700)."""
    d = Path(tempfile.mkdtemp(prefix="sdc-hil-cmd-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d)


CLIENT_AS_USER = """
import sys
from sdc_hil.service.command.client import request, ClientError
try:
    print(request(sys.argv[1], "status")["ok"])
except ClientError as exc:
    print(type(exc).__name__, exc)
"""


def as_nobody(path: Path, **ids: Any) -> str:
    # The venv's interpreter may live where nobody may not go (pyenv under /root): use the
    # system's, which needs only the standard library for the client. The package is copied
    # beside the socket: the checkout may be where nobody may not go either (a mktemp dir).
    python = Path("/usr/bin/python3")
    if not os.access(python, os.X_OK):
        pytest.skip(f"needs {python} to run a client as nobody")
    lib = path.parent / "lib"
    if not lib.exists():
        shutil.copytree(REPO / "sdc_hil", lib / "sdc_hil",
                        ignore=shutil.ignore_patterns("__pycache__"))
        for d in (lib, *(p for p in lib.rglob("*") if p.is_dir())):
            d.chmod(0o755)
        for f in (p for p in lib.rglob("*") if p.is_file()):
            f.chmod(0o644)
    out = subprocess.run([str(python), "-c", CLIENT_AS_USER, str(path)], user=NOBODY,
                         capture_output=True, text=True, cwd="/", timeout=30,
                         env={"PYTHONPATH": str(lib)}, **ids)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@root_only
@pytest.mark.parametrize(("ids", "expected"), [
    ({"group": NOBODY, "extra_groups": []},
     "SocketPermissionError permission denied on {path}: add yourself to group daemon (the "
     "group of {path}) or use sudo"),
    ({"group": NOBODY, "extra_groups": [1]}, "True"),  # a member of the socket's group
    ({"group": 1, "extra_groups": []}, "True"),  # the socket's group as the primary group
])
def test_only_the_socket_group_can_connect(public_dir: Path, ids: dict[str, Any],
                                           expected: str) -> None:
    path = public_dir / "sdc-hil.sock"
    with serving(path, group="daemon"):
        assert as_nobody(path, **ids) == expected.format(path=path)


def test_client_errors(tmp_path: Path) -> None:
    missing = tmp_path / "none.sock"
    with pytest.raises(DaemonUnavailable, match=_re(
            f"no sdc-hil daemon at {missing}: is the service running? (systemctl status "
            "sdc-hil)")):
        request(missing, "status")
    stale = tmp_path / "stale.sock"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(stale))
    with pytest.raises(DaemonUnavailable, match="no sdc-hil daemon answers on"):
        request(stale, "status")


def fake_daemon(path: Path, answer: bytes | None) -> socket.socket:
    """A listener that accepts one client, reads its request and sends `answer` (None: never
    accept) then closes."""
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen()

    def serve() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.recv(4096)
            conn.sendall(answer or b"")

    if answer is not None:
        threading.Thread(target=serve, daemon=True).start()
    return srv


@pytest.mark.parametrize(("answer", "error", "message"), [
    (None, DaemonTimeout, "did not reply in time"),
    (b"", DaemonUnavailable, "closed the connection without a reply"),
    (b"hello\n", BadReply, "reply is not valid JSON"),
    (b'{"id": "other", "ok": true}\n', BadReply, "reply to request 'other'"),
])
def test_client_errors_from_a_bad_daemon(tmp_path: Path, answer: bytes | None,
                                         error: type[Exception], message: str) -> None:
    with fake_daemon(tmp_path / "d.sock", answer), pytest.raises(error, match=message):
        request(tmp_path / "d.sock", "status", timeout_s=0.3)


# --- CLI verbs --------------------------------------------------------------------------------

def cli(*argv: str) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="sdc-hil")
    verbs.register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(list(argv))
    return int(args.func(args))


STATUS_TEXT = """\
● sdc-hil — running: sdc_mpc at 1000 Hz on socketcan:can0
     State: enabled   Drive: enabled (no fault)
     Joint: link angle 0.1234 rad  motor angle / N 0.1234 rad  link velocity 0.01 rad/s
 Reference: jog to 0.2000 rad at 0.50 rad/s
    Limits: soft [-0.450, 0.450] rad  hard [-0.600, 0.600] rad
    Torque: 0.123 N m   Disturbance est.: motor 0.001, link -0.020 rad/s^2
      Loop: 123456 cycles, deadline misses 12 (0.010 %), feedback misses 3
"""


def test_cli_status(server: CommandServer, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("status", "--socket", str(server.path)) == 0
    assert capsys.readouterr().out == STATUS_TEXT
    assert cli("status", "--socket", str(server.path), "--json") == 0
    reply = json.loads(capsys.readouterr().out)
    assert reply["ok"] is True and reply["loop"]["deadline_misses"] == 12


def test_cli_status_names_commands_that_ran_without_idle_time() -> None:
    loop = {**STATUS["loop"], "commands_without_idle": 4}  # type: ignore[dict-item]
    text = verbs.format_status({"ok": True, **STATUS, "loop": loop})
    assert text.splitlines()[-1] == ("      Loop: 123456 cycles, deadline misses 12 (0.010 %), "
                                     "feedback misses 3, 4 commands ran without idle time")
    assert "idle" not in verbs.format_status({"ok": True, **STATUS})  # none: not shown


def test_cli_status_with_unknowns() -> None:
    text = verbs.format_status({"ok": True, "service": "starting", "joint": {"link": None},
                                "drive": {"state": "fault", "fault": "OVERCURRENT"}})
    assert text.splitlines()[1] == "     State: -   Drive: fault (fault OVERCURRENT)"
    assert text.splitlines()[2] == ("     Joint: link angle - rad  motor angle / N - rad  "
                                    "link velocity - rad/s")
    assert verbs.describe_reference({"kind": "x", "text": "file a.csv (2 s)"}) == \
        "file a.csv (2 s)"


@pytest.mark.parametrize(("argv", "expected"), [
    (["enable"], Request("enable")),
    (["disable"], Request("disable")),
    (["stop"], Request("stop")),
    (["jog", "--to", "-0.3", "--speed", "0.5"], Request("jog", Jog(to=-0.3, speed=0.5))),
    (["jog", "--by", "0.1"], Request("jog", Jog(by=0.1))),
    (["limits", "show"], Request("limits", LimitsShow())),
    (["limits", "set", "--lower", "-0.4", "--upper", "0.4"],
     Request("limits", LimitsSet(-0.4, 0.4))),
    (["reference", "hold"], Request("reference", HoldReference())),
    (["reference", "step", "-0.2"], Request("reference", StepReference(-0.2))),
    (["reference", "sine", "--amplitude", "0.1", "--frequency", "0.5"],
     Request("reference", SineReference(0.1, 0.5, 0.0))),
])
def test_cli_verbs(server: CommandServer, handler: FakeHandler,
                   capsys: pytest.CaptureFixture[str], argv: list[str],
                   expected: Request) -> None:
    assert cli(*argv, "--socket", str(server.path)) == 0
    got = handler.calls[-1]
    assert (got.verb, got.args) == (expected.verb, expected.args)
    out = capsys.readouterr().out
    if argv[0] == "limits":
        lo, hi = (-0.4, 0.4) if argv[1] == "set" else (-0.45, 0.45)
        saved = "saved\n" if argv[1] == "set" else ""
        assert out == f"{saved}soft [{lo:.3f}, {hi:.3f}] rad  hard [-0.600, 0.600] rad\n"
    else:
        assert out == f"{expected.verb}: done\n"


def test_cli_reference_file_is_checked_and_sent_absolute(
        server: CommandServer, handler: FakeHandler, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "ok.csv").write_text("0,0\n1,0.2\n")
    (tmp_path / "bad.csv").write_text("0,0\n0,0.2\n")
    monkeypatch.chdir(tmp_path)
    assert cli("reference", "file", "ok.csv", "--socket", str(server.path)) == 0
    assert handler.calls[-1].args == FileReference(str(tmp_path / "ok.csv"))
    n = len(handler.calls)
    assert cli("reference", "file", "bad.csv", "--socket", str(server.path)) == 2
    assert capsys.readouterr().err.startswith("sdc-hil: reference: ")
    assert len(handler.calls) == n


def test_cli_refusals_and_exit_codes(server: CommandServer, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    sock = ["--socket", str(server.path)]
    assert cli("jog", "--to", "0.9", *sock) == 1
    assert capsys.readouterr().err == \
        "sdc-hil: jog: target 0.9 rad is outside the soft limits [-0.45, 0.45]\n"
    assert cli("limits", "set", "--lower", "-0.7", "--upper", "0.4", *sock) == 1
    assert capsys.readouterr().err == \
        "sdc-hil: limits: [-0.7, 0.4] is outside the hard limits [-0.6, 0.6]\n"
    assert cli("limits", "set", "--lower", "0.4", "--upper", "0.4", *sock) == 2
    assert capsys.readouterr().err == "sdc-hil: limits: lower 0.4 must be below upper 0.4\n"
    assert cli("reset", *sock) == 1
    assert capsys.readouterr().err == "sdc-hil: reset: internal error in reset: RuntimeError: " \
        "boom\n"
    assert cli("jog", "--to", "0.9", "--json", *sock) == 1
    assert json.loads(capsys.readouterr().out)["ok"] is False
    assert cli("status", "--socket", str(tmp_path / "none.sock")) == 3
    assert capsys.readouterr().err.startswith(
        f"sdc-hil: status: no sdc-hil daemon at {tmp_path / 'none.sock'}")


@pytest.mark.parametrize("argv", [
    ["jog"], ["jog", "--to", "1", "--by", "1"], ["jog", "--to", "nan"],
    ["jog", "--by", "1", "--speed", "0"], ["limits"], ["limits", "set", "--lower", "1"],
    ["reference"], ["reference", "sine", "--amplitude", "1"],
])
def test_cli_usage_errors_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli(*argv)
    assert exc.value.code == 2


def test_cli_socket_default_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    monkeypatch.setenv("SDC_HIL_SOCKET", "/tmp/elsewhere.sock")
    p = argparse.ArgumentParser()
    verbs.register(p.add_subparsers(dest="command"))
    assert p.parse_args(["status"]).socket == Path("/tmp/elsewhere.sock")
    monkeypatch.delenv("SDC_HIL_SOCKET")
    p = argparse.ArgumentParser()
    verbs.register(p.add_subparsers(dest="command"))
    assert p.parse_args(["limits", "show"]).socket == Path(verbs.DEFAULT_SOCKET)
