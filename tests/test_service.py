"""The service: systemd notify protocol, stop ramp, real-time knobs and journald logs.

End to end, the daemon runs as its own process (`python -m sdc_hil.cli run --emulate`) under a
fake NOTIFY_SOCKET the test binds, with WATCHDOG_USEC set. Its drive is firmware_sim's emulator
inside the daemon's process (--emulate): python-can's virtual bus does not cross processes and
this host has no vcan. What the drive saw comes from the emulator's own state and trace
(--emulate-trace), what the daemon commanded from its --json. The loop's hooks, the ramp and
the protocol pieces are also tested in process, against the minimal responder of
test_loop_link.py and a fake clock.

The loop runs at 2 ms here: at 1 ms a 2-core VM misses a fifth of the deadlines with both
ends in one Python process (docs/realtime.md), and nothing under test depends on the rate.
Both watchdogs of the link are widened: the loop's feedback watchdog to 250 cycles (0.5 s),
the emulated drive's command watchdog to 1 s (--emulate-watchdog-ms). Sharing one process and
its GIL, on a 2-core machine that also runs other work (a software-emulated vcan VM took a
core and more), the two ends stall each other for tens of milliseconds now and then, and a drive
fault would end the run in a safe stop; those watchdogs are tested in test_loop_link.py,
test_bus_runner.py and test_emulator.py. The runs in motion also use --freeze-gc, as the unit
file does: a full collection of this process can outlast the drive's watchdog
(docs/realtime.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import errno
import gc
import io
import json
import logging
import os
import re
import resource
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from sdc_hil.bus.frames import ControlWord, Sync, decode_message
from sdc_hil.bus.session import DriveSession, InProcess
from sdc_hil.runtime import realtime
from sdc_hil.runtime.loop import ControlLoop, LoopEvents, LoopSettings
from sdc_hil.service.command.client import request
from sdc_hil.service.logs import (
    JournalFormatter,
    logging_off_the_loop,
    priority,
    setup_logging,
    stderr_is_journal,
)
from sdc_hil.service.notify import SystemdNotify, WatchdogPinger, watchdog_interval
from tests.harness import IDS, responding
from tests.test_loop_link import Constant, Responder

pytestmark = pytest.mark.timeout(120)
REPO = Path(__file__).resolve().parents[1]
PERIOD_MS = 2.0
WATCHDOG_USEC = 200_000  # pings expected every 100 ms
RAMP_S = 0.2  # the default --stop-ramp-s
SO_TIMESTAMPNS = 35  # <asm-generic/socket.h> (64-bit Linux); not in Python's socket module
TIMESTAMP = re.compile(r"\d{4}-\d\d-\d\d[ T]\d\d:\d\d:\d\d")


# --- a fake service manager ------------------------------------------------------------------


class FakeSystemd:
    """The receiving end of NOTIFY_SOCKET: every datagram with its time of sending."""

    def __init__(self, address: str) -> None:
        self.address = address  # as NOTIFY_SOCKET spells it ('@' for the abstract namespace)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + address[1:].encode() if address.startswith("@") else address)
        self.sock.settimeout(0.05)
        self._messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        # Each datagram's time is the kernel's stamp of its sending (SO_TIMESTAMPNS), so a
        # loaded host that is late to run this thread does not move it.
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        while not self._closed:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(65536, 64)
            except TimeoutError:
                continue
            except OSError:
                return
            sent = time.monotonic()
            for level, kind, value in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    seconds, nanoseconds = struct.unpack("qq", value[:16])
                    sent -= (time.time_ns() - (seconds * 1_000_000_000 + nanoseconds)) / 1e9
            with self._lock:
                self._messages.append((sent, data.decode()))

    @property
    def messages(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self._messages)

    def fields(self) -> list[tuple[float, str, str]]:
        """(time, key, value) of every line of every datagram."""
        out = []
        for t, text in self.messages:
            for line in text.split("\n"):
                key, _, value = line.partition("=")
                out.append((t, key, value))
        return out

    def statuses(self) -> list[str]:
        return [v for _, k, v in self.fields() if k == "STATUS"]

    def times(self, key: str, value: str = "1") -> list[float]:
        return [t for t, k, v in self.fields() if k == key and v == value]

    def wait_for(self, key: str, value: str = "1", timeout: float = 30.0,
                 proc: subprocess.Popen[bytes] | None = None) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if found := self.times(key, value):
                return found[0]
            if proc is not None and proc.poll() is not None:
                break
            time.sleep(0.01)
        raise AssertionError(f"no {key}={value} within {timeout} s; got {self.messages}")

    def wait_status(self, prefix: str, timeout: float = 10.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, k, v in self.fields():
                if k == "STATUS" and v.startswith(prefix):
                    return t
            time.sleep(0.01)
        raise AssertionError(f"no STATUS={prefix}... within {timeout} s; got {self.statuses()}")

    def close(self) -> None:
        self._closed = True
        self._thread.join(1.0)
        self.sock.close()


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[FakeSystemd]:
    fake = FakeSystemd(str(tmp_path / "notify.sock"))
    yield fake
    fake.close()


@dataclass
class Daemon:
    proc: subprocess.Popen[bytes]
    tmp: Path

    def wait(self, timeout: float = 30.0) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise

    @property
    def stderr(self) -> str:
        return (self.tmp / "stderr.txt").read_text()

    @property
    def stdout(self) -> str:
        return (self.tmp / "stdout.txt").read_text()

    def result(self) -> dict:
        return json.loads((self.tmp / "run.json").read_text())

    def rig_torque(self) -> np.ndarray:
        """The torque the emulated drive applied after each SYNC (its own trace)."""
        with np.load(self.tmp / "rig.npz") as trace:
            return trace["u"]


def start_daemon(tmp: Path, systemd: FakeSystemd | None, *args: str, emulate: bool = True,
                 journal: bool = False, preexec_fn: Callable[[], None] | None = None,
                 census: Path | None = None, stall_after: float | None = None) -> Daemon:
    """`census`: run it under tests/loop_census.py, which saves its event loop's record there;
    `stall_after`: under tests/stalling_daemon.py, its controller step hanging after so long."""
    run = ["-m", "sdc_hil.cli"]
    if census is not None:
        run = [str(REPO / "tests" / "loop_census.py"), str(census)]
    elif stall_after is not None:
        run = [str(REPO / "tests" / "stalling_daemon.py"), str(stall_after)]
    cmd = [sys.executable, *run, "run", "--scenario", "table2_group1",
           "--seconds", "60", "--period-s", str(PERIOD_MS / 1e3), "--watchdog-cycles", "250",
           "--json", str(tmp / "run.json")]
    if emulate:
        # In this process, on_receipt, lockstep: the service's behaviour, not the host's
        # timing (the default, a synchronous drive on the wall clock in its own process, is
        # test_run_emulate_defaults_to_a_synchronous_drive_on_the_wall_clock's).
        cmd += ["--emulate", "--emulate-trace", str(tmp / "rig.npz"), "--emulate-watchdog-ms",
                "1000", "--emulate-in-process", "--emulate-drive", "on_receipt",
                "--emulate-clock", "lockstep"]
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "JOURNAL_STREAM",
                        "INVOCATION_ID")}
    if systemd is not None:
        env |= {"NOTIFY_SOCKET": systemd.address, "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    stdout = open(tmp / "stdout.txt", "wb")  # noqa: SIM115 - handed to the child, closed below
    stderr = open(tmp / "stderr.txt", "wb")  # noqa: SIM115
    if journal:  # as systemd does: stderr's device and inode
        st = os.fstat(stderr.fileno())
        env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
    try:
        proc = subprocess.Popen([*cmd, *args], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                                stdout=stdout, stderr=stderr, preexec_fn=preexec_fn)
    finally:
        stdout.close()
        stderr.close()
    return Daemon(proc, tmp)


def sleep_until(t: float) -> None:
    time.sleep(max(0.0, t - time.monotonic()))


def wait_cycles(d: Daemon, sock: Path, n: int, timeout: float = 60.0) -> int:
    """Until the daemon's loop has run `n` cycles (its status on `sock`), the cycles then. With
    the lockstep emulator that is plant time n periods, however many periods a loaded host
    skipped meanwhile."""
    deadline = time.monotonic() + timeout
    while True:
        assert d.proc.poll() is None, d.stderr
        assert time.monotonic() < deadline, f"not {n} cycles within {timeout} s"
        with contextlib.suppress(Exception):  # not listening yet
            cycles = int(request(sock, "status")["loop"]["cycles"])
            if cycles >= n:
                return cycles
        time.sleep(0.01)


# --- the daemon under a fake service manager -------------------------------------------------


def test_ready_status_watchdog_stopping_and_the_torque_ramp(
        tmp_path: Path, systemd: FakeSystemd, daemons: list[Daemon]) -> None:
    sock = tmp_path / "sdc-hil.sock"
    d = start_daemon(tmp_path, systemd, "--freeze-gc", "--socket", str(sock), journal=True)
    daemons.append(d)
    ready = systemd.wait_for("READY", proc=d.proc)
    # Before READY: the starting states, and no watchdog ping (systemd arms it at READY).
    before = [(k, v) for t, k, v in systemd.fields() if t < ready]
    assert ("STATUS", "starting: opening the bus") in before
    assert any(k == "STATUS" and v.startswith("starting: waiting for the drive")
               for k, v in before)
    assert not any(k == "WATCHDOG" for k, _ in before)
    assert any(s.startswith("running: sdc_mpc at 500 Hz") for s in systemd.statuses())

    # Signal at 2.5 s of plant time: the joint holds 0.47 rad against the 6.66 N m load step
    # of 1.6 s (plant time counts SYNCs: periods a loaded machine skips do not advance it).
    wait_cycles(d, sock, round(2.5 / (PERIOD_MS / 1e3)))
    sigterm = time.monotonic()
    d.proc.send_signal(signal.SIGTERM)
    stopping = systemd.wait_for("STOPPING", proc=d.proc)
    assert d.wait() == 0, d.stderr

    # WATCHDOG=1 at half of WATCHDOG_USEC. The loop pings on its first cycle at or after each
    # due time of a 100 ms grid, so an interval is 100 ms +- one 2 ms period, longer only by
    # what the loop itself lost: a host that does not run the daemon for a while delays that
    # cycle (and a real systemd would rightly see the stall). Stated: median 100 +- 5 ms, and
    # none longer than 100 ms + a period + the loop's longest possible gap between two cycles
    # (its skipped periods and its longest cycle; 0 + ~1 ms on an idle host, well under the
    # 200 ms timeout). The times are the kernel's stamps of each sending.
    pings = np.array(systemd.times("WATCHDOG"))
    intervals = np.diff(pings[(pings > ready) & (pings < sigterm)])
    r = d.result()
    jitter = r["jitter"]
    period_s = PERIOD_MS / 1e3
    lost_s = jitter["skipped_periods"] * period_s + jitter["cycle_total"]["max"] / 1e6
    print(f"watchdog pings: interval median {1e3 * np.median(intervals):.2f} ms, min "
          f"{1e3 * intervals.min():.2f}, max {1e3 * intervals.max():.2f} ms over "
          f"{len(intervals)}; the loop skipped {jitter['skipped_periods']} periods")
    assert np.median(intervals) == pytest.approx(WATCHDOG_USEC / 2e6, abs=0.005)
    assert intervals.max() < WATCHDOG_USEC / 2e6 + period_s + lost_s

    assert 0 <= stopping - sigterm < 0.5
    assert any(s.startswith("stopping: SIGTERM, torque to zero over 0.2 s")
               for s in systemd.statuses())
    assert systemd.statuses()[-1].startswith("stopped: ramped to zero on request")

    # What the daemon commanded: the last torque, then the controller's torque (still holding)
    # faded by (1 - k/n) to exactly zero over the ramp: within that envelope of the 12 N m
    # torque bound, and on it near the start (the load step needs ~6.7 N m).
    assert r["stopped"] == "ramp" and r["fault"] is None
    n = round(RAMP_S / (PERIOD_MS / 1e3))
    u = np.array(r["stop_torques"])
    print(f"torque at SIGTERM {u[0]:.3f} N m")
    assert len(u) == n + 1 and abs(u[0]) > 0.01  # in motion: 10 counts of the torque frame
    envelope = 12.0 * (1 - np.arange(1, n + 1) / n)
    assert np.all(np.abs(u[1:]) <= envelope + 1e-6) and u[-1] == 0.0  # PIQP's bound tolerance
    assert abs(u[1]) > 0.9 * abs(u[0])
    # What the drive applied (its trace, 1 mN m resolution): the same, and then DISABLE (a
    # zero torque alone leaves it enabled).
    rig = np.abs(d.rig_torque()[-n:])
    assert np.all(rig <= envelope + 1e-3) and rig[-1] == 0
    assert r["emulated_drive"] == {"state": "disabled", "applied_torque": 0.0, "fault": "NONE"}
    assert r["watchdog_pings"] == len(pings)

    # journald: <N> priorities, no timestamps of ours.
    lines = d.stderr.splitlines()
    assert lines and all(re.match(r"<[2-7]>", line) for line in lines), lines[:5]
    assert not any(TIMESTAMP.search(line) for line in lines)
    assert any(line.startswith("<6>sdc_hil.service.daemon: SIGTERM: stopping, torque to zero")
               for line in lines)
    assert "stopped: ramped to zero on request" in d.stdout


def test_second_sigterm_during_the_ramp_disables_at_once(
        tmp_path: Path, systemd: FakeSystemd, daemons: list[Daemon]) -> None:
    sock = tmp_path / "sdc-hil.sock"
    d = start_daemon(tmp_path, systemd, "--stop-ramp-s", "5", "--freeze-gc", "--socket",
                     str(sock))
    daemons.append(d)
    systemd.wait_for("READY", proc=d.proc)
    wait_cycles(d, sock, round(2.5 / (PERIOD_MS / 1e3)))  # 2.5 s of plant time: in motion
    d.proc.send_signal(signal.SIGTERM)
    systemd.wait_for("STOPPING", proc=d.proc)
    at_stop = wait_cycles(d, sock, 0)
    wait_cycles(d, sock, at_stop + 150)  # 150 cycles into a 2500-cycle ramp
    d.proc.send_signal(signal.SIGTERM)
    assert d.wait() == 0, d.stderr
    r = d.result()
    assert r["stopped"] == "at once" and r["fault"] is None
    u = np.abs(np.array(r["stop_torques"]))
    ramp_cycles = 5.0 / (PERIOD_MS / 1e3)
    assert 3 <= len(u) < 0.5 * ramp_cycles  # the ramp had begun, and was cut short (~6 % in)
    assert u[0] > 0.01 and u[-2] > 0.8 * u[0]  # still most of the torque ...
    assert u[-1] == 0.0  # ... then zero at once, not ramped
    assert r["emulated_drive"]["state"] == "disabled"
    assert systemd.statuses()[-2:] == [
        "stopping at once: SIGTERM again",
        f"stopped: disabled at once on request at cycle {r['cycles']} (stop requested at "
        f"cycle {r['stop_cycle']}); drive disabled"]


def test_no_ready_without_valid_feedback(tmp_path: Path, systemd: FakeSystemd,
                                          daemons: list[Daemon]) -> None:
    # No drive at all on this (in-process, virtual) bus: the startup probe times out.
    d = start_daemon(tmp_path, systemd, "--interface", "virtual", "--channel",
                     f"nobody-{uuid.uuid4().hex}", "--startup-timeout-s", "0.5", emulate=False)
    daemons.append(d)
    assert d.wait() == 3, d.stderr
    keys = [k for _, k, _ in systemd.fields()]
    assert "READY" not in keys and "WATCHDOG" not in keys
    assert any(s.startswith("safe stop: no feedback from the drive within 0.5 s")
               for s in systemd.statuses())
    assert "STOPPING" in keys


def test_a_stalled_loop_stops_pinging(tmp_path: Path, systemd: FakeSystemd,
                                      daemons: list[Daemon]) -> None:
    # The controller step hangs 0.5 s in (tests/stalling_daemon.py), as a stuck solver would;
    # the emulator thread and python-can's receive thread go on, only the loop is stuck.
    d = start_daemon(tmp_path, systemd, "--freeze-gc", stall_after=0.5)
    daemons.append(d)
    ready = systemd.wait_for("READY", proc=d.proc)
    sleep_until(ready + 2.5)
    assert d.proc.poll() is None  # hung, not dead: only the watchdog can tell
    assert "the controller step hangs now" in d.stderr  # (not a safe stop: no step there)
    pings = np.array(systemd.times("WATCHDOG"))
    assert len(pings) >= 4  # it pinged while it ran, from the first cycle on
    assert pings[-1] < ready + 1.0  # 0.5 s of steps, a ping at most 0.1 s later, and slack
    assert time.monotonic() - pings[-1] > 1.4  # 7 watchdog half-periods without a ping
    d.proc.kill()  # what systemd's WatchdogSignal (SIGABRT) would do
    d.proc.wait()


CAP_IPC_LOCK, CAP_SYS_NICE, PR_CAPBSET_DROP = 14, 23, 24


def _has_rt_privileges() -> bool:
    caps = int(next(line.split()[1] for line in Path("/proc/self/status").read_text()
                    .splitlines() if line.startswith("CapEff:")), 16)
    return bool(caps >> CAP_SYS_NICE & 1 and caps >> CAP_IPC_LOCK & 1)


def _without_rt_privileges() -> None:
    """preexec_fn: the child as an unprivileged service user would be for real time: no
    RLIMIT_RTPRIO or RLIMIT_MEMLOCK, and (as root here) no CAP_SYS_NICE / CAP_IPC_LOCK."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
    if os.geteuid() == 0:
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (CAP_SYS_NICE, CAP_IPC_LOCK):
            if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


@pytest.mark.parametrize("privileged", [True, False], ids=["privileged", "unprivileged"])
def test_realtime_knobs_applied_or_refused_with_a_warning(
        tmp_path: Path, systemd: FakeSystemd, daemons: list[Daemon], privileged: bool) -> None:
    if privileged and not _has_rt_privileges():
        pytest.skip("needs CAP_SYS_NICE and CAP_IPC_LOCK (run as root) for the applied path")
    # A low priority: the test machine must stay usable. Ends by itself after 1 s.
    d = start_daemon(tmp_path, systemd, "--seconds", "1", "--sched-fifo", "10", "--cpu", "0",
                     "--mlockall", "--freeze-gc",
                     preexec_fn=None if privileged else _without_rt_privileges)
    daemons.append(d)
    assert d.wait() == 0, d.stderr
    running = next(s for s in systemd.statuses() if s.startswith("running:"))
    rt = d.result()["realtime"]
    if privileged:
        assert running.endswith("real time: SCHED_FIFO 10, CPU 0, mlockall, gc off")
        assert rt == {"applied": ["SCHED_FIFO 10", "CPU 0", "mlockall", "gc off"],
                      "refused": []}
        assert "not applied" not in d.stderr
    else:
        assert rt["applied"] == ["CPU 0", "gc off"]
        assert [r.split(":")[0] for r in rt["refused"]] == ["SCHED_FIFO 10", "mlockall"]
        assert "not applied: SCHED_FIFO 10: operation not permitted" in running
        warnings = [line for line in d.stderr.splitlines() if " WARNING " in line]
        assert len(warnings) == 2  # one clear line each
        assert "SCHED_FIFO 10 not applied: operation not permitted (needs CAP_SYS_NICE" \
            in warnings[0]
        assert "mlockall not applied" in warnings[1] and "LimitMEMLOCK" in warnings[1]
        assert TIMESTAMP.search(warnings[0])  # not under journald: our own timestamps
    assert "real time: " in d.stdout
    assert systemd.times("READY") and systemd.times("STOPPING")  # it ran either way
    assert systemd.statuses()[-1] == "stopped: run complete; drive disabled"


# --- the loop's hooks and stop ramp, in process ----------------------------------------------


class Recorder(LoopEvents):
    """Records the events; stops (or aborts) the loop after a given number of cycles."""

    def __init__(self, responder: Responder | None = None, stop_after: int | None = None,
                 abort_after: int | None = None) -> None:
        self.responder = responder
        self.stop_after, self.abort_after = stop_after, abort_after
        self.stop, self.abort = asyncio.Event(), asyncio.Event()
        self.events: list[tuple[str, int]] = []  # (event, answers the drive had given)
        self.cycles = 0

    def _answers(self) -> int:
        return self.responder.answered if isinstance(self.responder, LateResponder) else 0

    def started(self) -> None:
        self.events.append(("started", self._answers()))

    def cycle(self, now_ns: int) -> None:
        self.cycles += 1
        if self.cycles == self.stop_after:
            self.stop.set()
        if self.cycles == self.abort_after:
            self.abort.set()

    def safe_stop(self, cause: str) -> None:
        self.events.append((f"safe stop: {cause}", self._answers()))


class LateResponder(Responder):
    """Ignores the first `late` SYNCs, as a drive still booting would."""

    def __init__(self, bus: can.BusABC, late: int) -> None:
        super().__init__(bus)
        self.late = late
        self.answered = 0

    def on_message(self, msg: can.Message) -> None:
        if isinstance(decode_message(msg, IDS), Sync):
            if self.syncs < self.late:
                self.syncs += 1
                return
            self.answered += 1
        super().on_message(msg)


def run_with_events(events_of: Callable[[Responder], Recorder], settings: LoopSettings,
                    cycles: int, late: int = 0) -> tuple[object, Responder, Recorder]:
    async def main() -> tuple[object, Responder, Recorder]:
        async with responding(lambda bus: LateResponder(bus, late)) as (link, responder):
            events = events_of(responder)
            result = await ControlLoop(link, Constant(0.5), lambda t: 0.0, settings, cycles,
                                       events).run(events.stop, events.abort)
        return result, responder, events

    return asyncio.run(main())


def test_started_only_after_the_drive_answered() -> None:
    result, responder, events = run_with_events(
        lambda r: Recorder(r), LoopSettings(period_s=2e-3), 20, late=5)
    assert responder.syncs > 5
    [(event, answers)] = events.events  # once, and only after the drive answered
    assert event == "started" and answers >= 1
    assert events.cycles == 20


def test_stop_ramps_the_torque_linearly_then_disables() -> None:
    settings = LoopSettings(lockstep=True, period_s=1e-3, stop_ramp_s=0.01)
    result, responder, _ = run_with_events(lambda r: Recorder(r, stop_after=20), settings, 1000)
    assert result.stopped == "ramp" and result.stop_cycle == 20 and result.cycles == 30
    cmds = responder.commands
    torques = [c.torque for c in cmds if c.control_word is ControlWord.ENABLE]
    np.testing.assert_allclose(torques, [0.5] * 20 + [0.5 * (1 - k / 10) for k in range(1, 11)],
                               atol=1e-3)  # the frame's 1 mN m
    assert cmds[-1].control_word is ControlWord.DISABLE and cmds[-1].torque == 0.0
    assert len(cmds) == 31  # every ramp cycle commanded (with SYNC and feedback), then DISABLE


def test_abort_during_the_ramp_disables_at_the_next_command() -> None:
    settings = LoopSettings(lockstep=True, period_s=1e-3, stop_ramp_s=0.1)
    result, responder, _ = run_with_events(
        lambda r: Recorder(r, stop_after=20, abort_after=25), settings, 1000)
    assert result.stopped == "at once" and result.stop_cycle == 20 and result.cycles == 25
    words = [c.control_word for c in responder.commands]
    assert words == [ControlWord.ENABLE] * 25 + [ControlWord.DISABLE]
    assert responder.commands[24].torque == pytest.approx(0.5 * (1 - 5 / 100), abs=1e-3)


def test_no_ramp_configured_stops_as_before() -> None:
    settings = LoopSettings(lockstep=True, period_s=1e-3, stop_ramp_s=0.0)
    result, responder, _ = run_with_events(lambda r: Recorder(r, stop_after=20), settings, 1000)
    assert result.stopped == "at once" and result.cycles == 20
    assert responder.commands[-1].control_word is ControlWord.DISABLE
    assert len(responder.commands) == 21


def test_stop_before_the_drive_answered_ends_without_a_fault() -> None:
    def stopped_early(r: Responder) -> Recorder:
        rec = Recorder(r)
        rec.stop.set()
        return rec

    result, responder, events = run_with_events(
        stopped_early, LoopSettings(period_s=1e-3, lockstep=True), 10, late=1000)
    assert result.stopped == "at once" and result.cycles == 0 and result.fault is None
    assert events.events == []
    assert responder.commands[-1].control_word is ControlWord.DISABLE


def test_stop_ramp_setting_is_validated() -> None:
    with pytest.raises(ValueError, match="stop_ramp_s"):
        LoopSettings(stop_ramp_s=-0.1)
    assert LoopSettings(period_s=2e-3, stop_ramp_s=0.2).ramp_cycles == 100


# --- the notify protocol ---------------------------------------------------------------------


def test_notify_is_a_no_op_without_notify_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SystemdNotify()
    assert not n.enabled
    assert not n.ready("x") and not n.watchdog() and not n.stopping()


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_notify_sends_one_datagram_per_call(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            abstract: bool) -> None:
    address = f"@sdc-hil-test-{uuid.uuid4().hex}" if abstract else str(tmp_path / "n.sock")
    fake = FakeSystemd(address)
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", address)
        n = SystemdNotify()
        assert n.ready("running: two\nlines") and n.watchdog() and n.status("safe stop: x")
        assert n.stopping()
        deadline = time.monotonic() + 5
        while len(fake.messages) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [m for _, m in fake.messages] == [
            "READY=1\nSTATUS=running: two lines", "WATCHDOG=1", "STATUS=safe stop: x",
            "STOPPING=1"]
        n.close()
    finally:
        fake.close()


def test_notify_never_blocks_on_a_full_socket(tmp_path: Path) -> None:
    path = str(tmp_path / "full.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)  # and never read
    try:
        n = SystemdNotify(path)
        t0 = time.monotonic()
        sent = [n.watchdog() for _ in range(5000)]
        assert time.monotonic() - t0 < 1.0
        assert not all(sent) and n.dropped == sent.count(False) > 0
    finally:
        sock.close()


def test_notify_to_a_vanished_manager_does_not_raise(tmp_path: Path) -> None:
    n = SystemdNotify(str(tmp_path / "nobody.sock"))
    assert n.enabled and not n.watchdog() and n.dropped == 1


def test_watchdog_interval_from_the_environment() -> None:
    me = str(os.getpid())
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval({"WATCHDOG_USEC": "200000", "WATCHDOG_PID": me}) == 0.2
    assert watchdog_interval({"WATCHDOG_USEC": "200000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None


class CountingNotify(SystemdNotify):
    def __init__(self) -> None:
        super().__init__("")
        self.pings: list[int] = []
        self.now = 0

    def watchdog(self) -> bool:
        self.pings.append(self.now)
        return True


def test_pinger_pings_at_half_the_timeout_and_does_not_burst_after_a_stall() -> None:
    n = CountingNotify()
    pinger = WatchdogPinger(n, 0.2)
    for now in [*range(0, 1_000_000_000, 2_000_000), *range(1_500_000_000, 2_000_000_000,
                                                            2_000_000)]:
        n.now = now
        pinger.tick(now)
    ms = np.array(n.pings) / 1e6
    np.testing.assert_array_equal(ms[:10], np.arange(0, 1000, 100))  # on the 100 ms grid
    assert ms[10] == 1500  # after the 0.5 s stall: one ping, then 100 ms on
    np.testing.assert_array_equal(np.diff(ms[10:]), 100)
    assert WatchdogPinger(n, None).every_ns is None


# --- real-time knobs, in process with the system calls replaced ------------------------------


def _refuse(err: int) -> Callable[..., None]:
    def call(*args: object) -> None:
        raise OSError(err, os.strerror(err))

    return call


def test_each_refused_knob_is_one_warning_and_listed(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(realtime.os, "sched_setscheduler", _refuse(errno.EPERM))
    monkeypatch.setattr(realtime.os, "sched_setaffinity", _refuse(errno.EINVAL))
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: errno.ENOMEM)
    monkeypatch.setattr(realtime.os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    caplog.set_level(logging.WARNING, "sdc_hil.runtime.realtime")
    report = realtime.apply(realtime.RealtimeSettings(fifo_priority=80, cpus=(7,),
                                                      mlockall=True, freeze_gc=True))
    assert report.applied == ["gc off"]
    assert report.refused[0] == ("SCHED_FIFO 80: operation not permitted (needs CAP_SYS_NICE "
                                 "or an RLIMIT_RTPRIO of 80: LimitRTPRIO=80 in the unit)")
    assert report.refused[1].startswith("CPU affinity 7: no such CPU among")
    assert report.refused[2].startswith("mlockall: cannot allocate memory (needs CAP_IPC_LOCK")
    assert [r.levelno for r in caplog.records] == [logging.WARNING] * 3
    assert all("\n" not in r.getMessage() for r in caplog.records)
    assert report.summary().startswith("gc off; not applied: SCHED_FIFO 80: operation")


def test_applied_knobs_are_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, object]] = []
    monkeypatch.setattr(realtime.os, "sched_setscheduler",
                        lambda pid, policy, param: calls.append(("fifo", param.sched_priority)))
    monkeypatch.setattr(realtime.os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
    monkeypatch.setattr(realtime.os, "sched_getparam", lambda pid: os.sched_param(80))
    monkeypatch.setattr(realtime.os, "sched_setaffinity", lambda pid, cpus: calls.append(
        ("cpu", cpus)))
    monkeypatch.setattr(realtime.os, "sched_getaffinity", lambda pid: {1})
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: calls.append(("mlock", flags)) or 0)
    report = realtime.apply(realtime.RealtimeSettings(fifo_priority=80, cpus=(1,),
                                                      mlockall=True))
    assert calls == [("fifo", 80), ("cpu", (1,)), ("mlock", 3)]  # MCL_CURRENT | MCL_FUTURE
    assert report.summary() == "SCHED_FIFO 80, CPU 1, mlockall"


def test_a_cpu_that_does_not_exist_is_refused_for_real() -> None:
    why = realtime.set_affinity((4095,))
    assert why is not None and why.startswith("no such CPU")
    assert os.sched_getaffinity(0)  # unchanged, still runnable


def test_realtime_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="SCHED_FIFO priority"):
        realtime.RealtimeSettings(fifo_priority=100)
    with pytest.raises(ValueError, match="CPU"):
        realtime.RealtimeSettings(cpus=(-1,))
    assert not realtime.RealtimeSettings().requested
    assert realtime.apply(realtime.RealtimeSettings()).refused == []


def test_gc_frozen_during_the_block_and_restored_after() -> None:
    assert gc.isenabled()
    with realtime.gc_frozen(disable=True):
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
    with realtime.gc_frozen():  # setup frozen, collection left on
        assert gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.get_freeze_count() == 0


# --- logs ------------------------------------------------------------------------------------


def test_journal_format_has_priorities_on_every_line_and_no_timestamp(tmp_path: Path) -> None:
    with open(tmp_path / "err.txt", "w") as f:
        st = os.fstat(f.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert stderr_is_journal(env, f)
        assert not stderr_is_journal({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"}, f)
        assert not stderr_is_journal({"INVOCATION_ID": "abc"}, f)
        assert not stderr_is_journal({}, f)
        assert not stderr_is_journal({"JOURNAL_STREAM": "garbage"}, f)
        handler = setup_logging(stream=f, environ=env)
        try:
            assert isinstance(handler.formatter, JournalFormatter)
            log = logging.getLogger("sdc_hil.test")
            log.error("bad")
            log.warning("careful")
            log.info("table:\nrow 1")
            log.debug("hidden at INFO")
        finally:
            logging.getLogger().removeHandler(handler)
            logging.getLogger().setLevel(logging.WARNING)
    assert (tmp_path / "err.txt").read_text().splitlines() == [
        "<3>sdc_hil.test: bad", "<4>sdc_hil.test: careful", "<6>sdc_hil.test: table:",
        "<6>row 1"]
    assert [priority(lv) for lv in (logging.CRITICAL, logging.ERROR, logging.WARNING,
                                    logging.INFO, logging.DEBUG, 5, 25)] == [2, 3, 4, 6, 7, 7, 6]


def test_plain_format_outside_systemd() -> None:
    out = io.StringIO()
    handler = setup_logging(stream=out, environ={}, verbose=True)
    try:
        logging.getLogger("sdc_hil.test").debug("shown")
    finally:
        logging.getLogger().removeHandler(handler)
        logging.getLogger().setLevel(logging.WARNING)
    assert TIMESTAMP.match(out.getvalue()) and "DEBUG   sdc_hil.test: shown" in out.getvalue()


def test_log_lines_are_written_off_the_loops_thread() -> None:
    """Within logging_off_the_loop our handler runs on the listener's thread, not the caller's;
    every record is written by the block's end, in order, and the handler is put back."""
    writers: list[str] = []

    class Out(io.StringIO):
        def write(self, text: str) -> int:
            writers.append(threading.current_thread().name)
            return super().write(text)

    out = Out()
    handler = setup_logging(stream=out, environ={})
    try:
        with logging_off_the_loop():
            assert handler not in logging.getLogger().handlers
            for i in range(100):
                logging.getLogger("sdc_hil.test").info("line %d", i)
        assert handler in logging.getLogger().handlers
    finally:
        logging.getLogger().removeHandler(handler)
        logging.getLogger().setLevel(logging.WARNING)
    lines = out.getvalue().splitlines()
    assert [line.rsplit(" ", 1)[1] for line in lines] == [str(i) for i in range(100)]
    assert writers and threading.current_thread().name not in writers


def test_writer_threads_drop_to_background_priority() -> None:
    """The recording and capture writers run SCHED_OTHER at nice 10 even in a SCHED_FIFO
    process (threads inherit the policy): they must not compete with the loop."""
    import threading

    from sdc_hil.runtime.realtime import set_fifo
    from sdc_hil.threads import BACKGROUND_NICE, background_thread

    seen: dict[str, int] = {}

    def worker() -> None:
        fifo_refused = set_fifo(10)
        seen["fifo"] = int(fifo_refused is None and os.sched_getscheduler(0) == os.SCHED_FIFO)
        background_thread()
        seen["policy"] = os.sched_getscheduler(0)
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    if not seen["fifo"]:
        pytest.skip("SCHED_FIFO not permitted here: run as root or with CAP_SYS_NICE")
    assert seen["policy"] == os.SCHED_OTHER and seen["nice"] == BACKGROUND_NICE


def test_the_loops_summary_thread_runs_fifo_below_the_loop() -> None:
    """Started from a SCHED_FIFO thread, below_the_loop makes a thread FIFO at priority 1 (a
    loaded host cannot preempt it while it holds the interpreter lock the loop waits for);
    from an ordinary one, a background thread."""
    import threading

    from sdc_hil.runtime.realtime import set_fifo
    from sdc_hil.threads import BACKGROUND_NICE, BELOW_THE_LOOP_PRIORITY, below_the_loop

    seen: dict[str, int] = {}

    def worker(fifo: bool) -> None:
        if fifo and (set_fifo(10) is not None or os.sched_getscheduler(0) != os.SCHED_FIFO):
            return
        below_the_loop()
        key = "fifo" if fifo else "ordinary"
        seen[key] = os.sched_getscheduler(0)
        seen[key + " priority"] = os.sched_getparam(0).sched_priority
        seen[key + " nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    for fifo in (False, True):
        t = threading.Thread(target=worker, args=(fifo,))
        t.start()
        t.join()
    assert seen["ordinary"] == os.SCHED_OTHER and seen["ordinary nice"] == BACKGROUND_NICE
    if "fifo" not in seen:
        pytest.skip("SCHED_FIFO not permitted here: run as root or with CAP_SYS_NICE")
    assert seen["fifo"] == os.SCHED_FIFO and seen["fifo priority"] == BELOW_THE_LOOP_PRIORITY


def _fifo_permitted() -> bool:
    """Can a thread of this process take SCHED_FIFO? (Tried on a thread of its own.)"""
    from sdc_hil.runtime.realtime import set_fifo

    permitted: list[bool] = []
    probe = threading.Thread(target=lambda: permitted.append(set_fifo(1) is None))
    probe.start()
    probe.join()
    return permitted == [True]


def test_the_in_process_emulator_thread_runs_fifo_where_permitted() -> None:
    """Its thread and its bus's receive thread at EMULATOR_FIFO_PRIORITY, as the emulator's own
    process: ordinary, a CPU-bound job on the host starves them and the loop's feedback."""
    from firmware_sim.emulator import Clock, Emulator
    from sdc_hil.bus.emulated import EMULATOR_FIFO_PRIORITY, EmulatorThread, rig_of
    from sdc_hil.experiments.reproduce import load_named

    rig = rig_of(load_named("table2_group1", None), 1)
    bus = can.Bus(interface="virtual", channel=f"fifo-{uuid.uuid4().hex}")
    before = set(threading.enumerate())
    thread = EmulatorThread(Emulator(rig, bus, clock=Clock.LOCKSTEP))
    thread.start()
    try:
        started = [t for t in threading.enumerate() if t not in before]
        seen = {t.name: (os.sched_getscheduler(t.native_id),
                         os.sched_getparam(t.native_id).sched_priority)
                for t in started if t.native_id is not None}
    finally:
        thread.stop()
    assert "firmware_sim" in seen and len(seen) >= 2, seen  # it and its bus's receive thread
    if not _fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted here: run as root or with CAP_SYS_NICE")
    assert all(v == (os.SCHED_FIFO, EMULATOR_FIFO_PRIORITY) for v in seen.values()), seen


def test_the_emulated_rig_has_end_stops_beyond_the_hard_limits() -> None:
    """`run --emulate`: a joint left unpowered under a load comes to rest in an end stop, as
    on a rig, instead of spinning away (firmware_sim/plant.py has the contact)."""
    from sdc_hil.schema.limits import AngleLimits
    from sdc_hil.schema.scenario import find_scenario
    from sdc_hil.service import daemon

    s = find_scenario("table2_group1")
    drive = daemon.emulated_drive(s, 1, None, False, AngleLimits(-0.6, 0.55))

    async def main() -> None:
        async with DriveSession(InProcess(), IDS, emulate=drive) as session:
            assert session.emulated is not None
            emulator = session.emulated.emulator
            m = daemon.END_STOP_MARGIN
            assert emulator.rig.plant.end_stops == (-0.6 - m, 0.55 + m)
            assert emulator.plant.params.end_stops == (-0.6 - m, 0.55 + m)

    asyncio.run(main())
