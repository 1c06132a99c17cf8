"""Fuzz campaign: hypothesis-generated requests over every verb, sent to a running daemon on the
emulated rig (`sdc-hil run --config ... --emulate`, its own process as under systemd).

The requests mix sensible ones (so the joint is enabled, jogged, given sines, trajectories and
new limits, stopped and reset) with extreme and non-finite numbers, integers of hundreds of
digits, wrong types, deep nesting, unknown keys, paths outside the trajectory directory, bytes
that are not JSON and lines over the size limit. Each goes on a connection of its own, as the
CLI's do. Checked: every request gets exactly one well-formed reply line; after each one
status is answered and, while enabled, the bounded angle is inside the soft limits; at the end
the process is still running, its log holds no traceback, and over every cycle it recorded
while enabled the bounded angle stayed inside the soft limits of that cycle (the run's JSON).

Duration: SDC_HIL_FUZZ_SECONDS, default 30 s under CI=true and 5 s otherwise. The requests
come in batches of BATCH, batch k from hypothesis seed k, so a run repeats the same requests in
the same order; a slower machine only sends fewer of them. The count is printed (`pytest -s`)
and, with SDC_HIL_FUZZ_REPORT=FILE, written there as JSON.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from sdc_hil.service.command.client import request
from sdc_hil.service.command.wire import MAX_LINE, VERBS
from tests.test_service import Daemon, start_daemon

FUZZ_SECONDS = float(os.environ.get("SDC_HIL_FUZZ_SECONDS")
                     or (30.0 if os.environ.get("CI") == "true" else 5.0))
BATCH = 25
REPLY_TIMEOUT_S = 60.0  # a hang, not a speed limit: the daemon shares 2 cores with the test
# The CBF is softened (slack) and the joint is measured through an encoder: how far outside
# the soft limits the bounded angle may be seen while enabled.
LIMIT_TOLERANCE = 5e-3  # rad
pytestmark = pytest.mark.timeout(int(FUZZ_SECONDS) + 300)

HUGE = st.integers(min_value=10**20, max_value=10**400).map(str) | st.just("9" * 4000)
EXTREME = st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1e308",
                           "-1.7976931348623157e308", "5e-324", "-0.0", "0"])
ANGLE = st.floats(-0.7, 0.7).map(repr)
SMALL = st.floats(1e-3, 2.0).map(repr)
WRONG = st.sampled_from(['"0.1"', "true", "false", "null", "[]", "{}", '[0.1]', '{"a": 1}',
                        '"' + "x" * 300 + '"'])
DEEP = st.integers(10, 3000).map(lambda n: "[" * n + "]" * n)
VALUE = st.one_of(ANGLE, ANGLE, SMALL, EXTREME, HUGE, WRONG, DEEP)
KEYS = ("to", "by", "speed", "action", "lower", "upper", "kind", "value", "amplitude",
        "frequency", "offset", "path", "id", "bogus")


def _line(fields: list[tuple[str, str]]) -> bytes:
    """A request line from (key, JSON text) pairs, the text as generated (NaN, deep nesting)."""
    return ("{" + ", ".join(f"{json.dumps(k)}: {v}" for k, v in fields) + "}\n").encode()


@st.composite
def well_formed(draw: st.DrawFn, trajectories: Path) -> list[tuple[str, str]]:
    """Requests an operator might send, the numbers from anywhere."""
    verb = draw(st.sampled_from(VERBS + ("enable", "reset", "jog", "jog", "reference")))
    fields = [("cmd", json.dumps(verb))]
    if verb == "jog":
        fields.append((draw(st.sampled_from(["to", "by"])), draw(VALUE)))
        if draw(st.booleans()):
            fields.append(("speed", draw(st.one_of(SMALL, VALUE))))
    elif verb == "limits":
        if draw(st.booleans()):
            fields.append(("action", '"show"'))
        else:
            fields += [("action", '"set"'), ("lower", draw(VALUE)), ("upper", draw(VALUE))]
    elif verb == "reference":
        kind = draw(st.sampled_from(["hold", "step", "sine", "sine", "file"]))
        fields.append(("kind", json.dumps(kind)))
        if kind == "step":
            fields.append(("value", draw(VALUE)))
        elif kind == "sine":
            fields += [("amplitude", draw(st.one_of(st.floats(0, 0.1).map(repr), VALUE))),
                       ("frequency", draw(st.one_of(SMALL, VALUE, st.just("1e300")))),
                       ("offset", draw(st.one_of(st.just("0.0"), VALUE)))]
        elif kind == "file":
            path = draw(st.sampled_from([
                trajectories / "slow.csv", trajectories / "fast.csv", trajectories / "binary.csv",
                trajectories / "missing.csv", trajectories / "link.csv", trajectories,
                "/etc/shadow", "/dev/zero", "../etc/passwd"]))
            fields.append(("path", json.dumps(str(path))))
    if draw(st.integers(0, 3)) == 0:
        fields.append((draw(st.sampled_from(KEYS)), draw(VALUE)))  # one too many, or an id
    return fields


@st.composite
def any_line(draw: st.DrawFn, trajectories: Path) -> bytes:
    kind = draw(st.integers(0, 19))
    if kind == 0:  # not JSON at all (one line: the server takes a newline as the request's end)
        return draw(st.binary(max_size=200)).replace(b"\n", b" ") + b"\n"
    if kind == 1:  # over the size limit
        return b'{"cmd": "status", "pad": "' + b"x" * MAX_LINE + b'"}\n'
    if kind == 2:  # a JSON value that is not an object, or an object with any keys
        return _line([(draw(st.sampled_from(KEYS + ("cmd",))), draw(VALUE))
                      for _ in range(draw(st.integers(0, 4)))]) if draw(st.booleans()) \
            else (draw(VALUE) + "\n").encode()
    return _line(draw(well_formed(trajectories)))


def ask(path: Path, line: bytes) -> list[dict[str, Any]]:
    """Send one line on a connection of its own; the reply lines until the daemon closes."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(REPLY_TIMEOUT_S)
        s.connect(str(path))
        s.sendall(line)
        s.shutdown(socket.SHUT_WR)  # one request: the daemon closes once it has answered
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return [json.loads(x) for x in data.splitlines()]


def write_files(tmp: Path) -> Path:
    trajectories = tmp / "trajectories"
    trajectories.mkdir()
    (trajectories / "slow.csv").write_text("t,angle\n0, 0\n2, 0.1\n4, 0\n")
    (trajectories / "fast.csv").write_text("0, 0\n0.01, 0.3\n")
    (trajectories / "binary.csv").write_bytes(b"0, 0\n\xff\xfe\x00\n")
    (trajectories / "link.csv").symlink_to("/etc/passwd")
    (tmp / "daemon.yaml").write_text(textwrap.dedent(f"""\
        scenario: table2_group1
        start: disabled
        socket: {{path: sdc-hil.sock, mode: 0660, trajectory_dirs: [{trajectories}]}}
        limits:
          hard: {{lower: -0.6, upper: 0.6}}
          soft_file: limits.yaml
        jog: {{speed: 0.5, max_speed: 1.0}}
        loop: {{record_s: {FUZZ_SECONDS + 300:g}}}
    """))
    return trajectories


def test_fuzzed_requests_never_break_the_daemon(tmp_path: Path, daemons: list[Daemon]) -> None:
    trajectories = write_files(tmp_path)
    d = start_daemon(tmp_path, None, "--config", str(tmp_path / "daemon.yaml"),
                     "--seconds", "36000")
    daemons.append(d)
    sock = tmp_path / "sdc-hil.sock"
    deadline = time.monotonic() + 120
    while not sock.exists() or request(sock, "status", timeout_s=30)["joint"] is None:
        assert d.proc.poll() is None, d.stderr
        assert time.monotonic() < deadline, "the daemon did not answer on its socket"
        time.sleep(0.2)

    counts = {"requests": 0, "ok": 0, "enabled_checks": 0}
    worst = {"outside": 0.0}

    def send(line: bytes) -> None:
        replies = ask(sock, line)
        counts["requests"] += 1
        assert replies, f"no reply to {line[:120]!r}"
        # One reply; a line over the limit also gets none other before the close.
        assert len(replies) == 1, (line[:120], replies)
        reply = replies[0]
        assert isinstance(reply.get("ok"), bool), reply
        if not reply["ok"]:
            error = reply.get("error")
            assert isinstance(error, str) and error and "\n" not in error, reply
            assert "Traceback" not in error and "internal error" not in error, (line[:120], reply)
        counts["ok"] += reply["ok"]
        status = request(sock, "status", timeout_s=REPLY_TIMEOUT_S)
        assert status["ok"] is True, status
        if status["state"] == "enabled" and status["joint"] is not None:
            counts["enabled_checks"] += 1
            lower, upper = status["limits"]["soft"]
            y = status["joint"]["motor"]
            worst["outside"] = max(worst["outside"], lower - y, y - upper)

    lines = any_line(trajectories)
    batch = 0
    end = time.monotonic() + FUZZ_SECONDS
    while time.monotonic() < end:
        run = settings(max_examples=BATCH, deadline=None, database=None, derandomize=False,
                       phases=[Phase.generate], suppress_health_check=list(HealthCheck))(
            seed(batch)(given(lines)(send)))
        run()
        batch += 1
        assert d.proc.poll() is None, d.stderr

    final = request(sock, "status", timeout_s=REPLY_TIMEOUT_S)
    assert final["ok"] is True and d.proc.poll() is None
    d.proc.send_signal(signal.SIGTERM)
    code = d.wait(120)
    log = d.stderr
    assert "Traceback" not in log and "Unhandled exception" not in log, log[-3000:]
    assert code in (0, 3), log[-3000:]  # 3: it ended in a safe stop (a fuzzed `stop`)
    tracking = d.result()["measured_tracking"]
    recorded = tracking["max_violation"] if tracking["max_violation"] is not None else 0.0
    assert worst["outside"] <= LIMIT_TOLERANCE and recorded <= LIMIT_TOLERANCE, (worst, tracking)
    report = {"seconds": FUZZ_SECONDS, "batches": batch, **counts,
              "max_outside_soft_limits_status_rad": worst["outside"],
              "max_violation_recorded_rad": recorded}
    print(f"\nfuzz campaign: {json.dumps(report)}")
    if os.environ.get("SDC_HIL_FUZZ_REPORT"):
        Path(os.environ["SDC_HIL_FUZZ_REPORT"]).write_text(json.dumps(report) + "\n")
    assert counts["requests"] >= BATCH and not math.isnan(worst["outside"])
