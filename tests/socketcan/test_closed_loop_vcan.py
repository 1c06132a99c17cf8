"""The closed loop across processes over a kernel vcan0: emulator and controller apart.

Three acceptance checks of the SocketCAN path, each with ``python -m firmware_sim`` as its own
process and real kernel frames between the two ends:

1. Lockstep closed loop (emulator process + the control loop in this process): the true-plant
   trace reproduces the no-bus runner's metrics, so the code on the bus is the code measured.
2. The emulator dies (SIGKILL): the daemon (``sdc-hil run`` as its own process) safe-stops
   within K + 1 cycles of the last valid feedback, keeps the drive disabled and exits 3.
3. The daemon dies (SIGKILL): the emulator's drive watchdog zeroes the torque, sends an EMCY
   and latches the fault; watched from this process on vcan0 and in the emulator's trace.

Runs wherever vcan0 exists; here inside ``tools/vcan-vm`` (software emulation: Python 100-400x
slower, a process start with its imports 10-60 s), hence the generous timeouts.

The drive watchdog: the rig default ``drive.watchdog_s`` is 0.05 s, shorter than a lockstep
cycle with the MPC in the VM (docs/testing.md, "The SocketCAN tier"), so with it the drive trips
during a healthy run. These tests therefore write their own rig files: tests 1 and 2, where
the drive watchdog is not under test, with ``RUN_WATCHDOG_S`` (30 s); test 3 with
``DRIVE_WATCHDOG_S`` (2 s), and its timing check is against that value with a stated margin.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_sim.drive import DriveConfig
from firmware_sim.emulator import Clock
from firmware_sim.trace import RigTrace
from sdc_hil.bus.emulated import EmulatorProcess, rig_of, write_rig
from sdc_hil.bus.frames import (
    ControlWord,
    EmcyCode,
    Emergency,
    FaultCode,
    FeedbackVel,
    Frame,
    FrameIds,
    StatusBits,
    Sync,
    TorqueCommand,
    decode_message,
    encode_sync,
    encode_torque_command,
    next_counter,
)
from sdc_hil.bus.session import BusChannel, DriveSession
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import FrameError
from sdc_hil.experiments.metrics import compute
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.experiments.runner import Trace, run
from sdc_hil.runtime.loop import ControlLoop, LoopResult, LoopSettings
from sdc_hil.schema.scenario import Scenario

VCAN_CHANNEL = "vcan0"  # the conftest skips this module's tests when it is missing
SCENARIO = "table2_group1"  # hold 0.47 rad: the reference rises from 0.2 s to 0.8 s
MOVING_SCENARIO = "table1_limit_0.50"  # a 1 Hz sine from t = 0: the joint moves at once
CONTROLLER = "sdc_mpc"
IDS = FrameIds(1)  # the rig's node id (rig_of keeps the default)

# Same tolerances as tests/test_bus_runner.py (lockstep differs only by frame quantization).
REL_TRACKING = 0.02
REL_PEAK_SPEED = 0.10

# See the module docstring: the 0.05 s default trips in the VM.
RUN_WATCHDOG_S = 30.0  # tests 1 and 2: a stalled VM must not trip the drive
DRIVE_WATCHDOG_S = 2.0  # test 3: the watchdog under test
# The emulator checks its watchdog on a 2 ms asyncio ticker; it is idle once the controller
# died, but under emulation a wake-up can be several ms late.
WATCHDOG_MARGIN_S = 0.5

READY_TIMEOUT_S = 300.0  # a process start with imports took 10-60 s in the VM
EXIT_TIMEOUT_S = 120.0


# --- helpers ---------------------------------------------------------------------------------


def _scenario(cycles: int, name: str = SCENARIO) -> Scenario:
    s = load_named(name, trials=None)
    return dataclasses.replace(s, trials=1, duration=cycles * s.ts)


def _rig_file(s: Scenario, path: Path, watchdog_s: float = RUN_WATCHDOG_S) -> Path:
    rig = rig_of(s, s.seed, drive=DriveConfig(watchdog_s=watchdog_s))
    assert rig.ids == IDS
    return write_rig(rig, path)


def _emulator(rig_file: Path, trace: Path) -> EmulatorProcess:
    return EmulatorProcess(rig_file, BusChannel("socketcan", VCAN_CHANNEL), Clock.LOCKSTEP, trace)


class _Output:
    """A child's merged stdout/stderr, collected on a thread (so nothing blocks on a pipe)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _pump(self, stream) -> None:  # type: ignore[no-untyped-def]
        for line in stream:
            self.lines.append(line.rstrip("\n"))

    def text(self, timeout: float = 5.0) -> str:
        self._thread.join(timeout)
        return "\n".join(self.lines) or "(no output)"


def _daemon(scenario: str, *args: str) -> tuple[subprocess.Popen[str], _Output]:
    cmd = [sys.executable, "-u", "-m", "sdc_hil.cli", "run", "--scenario", scenario,
           "--interface", "socketcan", "--channel", VCAN_CHANNEL, "--lockstep", *args]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)
    return proc, _Output(proc)


def _end(proc: subprocess.Popen[str]) -> None:
    """Kill a child of ours that is still running (by its PID, through Popen)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=30)


@dataclass(frozen=True)
class Seen:
    timestamp: float  # kernel receive time (SO_TIMESTAMP), s
    frame: Frame


class BusWatch:
    """Every SYNC, FEEDBACK_VEL, TORQUE_CMD and EMCY on vcan0, decoded, from this process.

    Kernel filters keep heartbeats and FEEDBACK_POS out; a thread drains the socket so its
    receive queue never overflows while the test waits. Our own sends are not received.
    """

    IDS_WATCHED = (IDS.sync, IDS.feedback_vel, IDS.torque_cmd, IDS.emcy)

    def __init__(self) -> None:
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.IDS_WATCHED]
        self.bus = can.Bus(interface="socketcan", channel=VCAN_CHANNEL, can_filters=filters)
        self.seen: list[Seen] = []
        self.rejected: list[str] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._triggers: list[tuple[type, int, Callable[[], None]]] = []
        self._counts: dict[type, int] = {}
        self._thread = threading.Thread(target=self._pump, name="bus-watch", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is None:
                continue
            try:
                frame = decode_message(msg, IDS)
            except FrameError as exc:
                with self._cond:
                    self.rejected.append(str(exc))
                continue
            with self._cond:
                self.seen.append(Seen(msg.timestamp, frame))
                n = self._counts[type(frame)] = self._counts.get(type(frame), 0) + 1
                for trigger in [tr for tr in self._triggers if tr[:2] == (type(frame), n)]:
                    self._triggers.remove(trigger)
                    trigger[2]()  # at once, on this thread: no lag behind a fast loop
                self._cond.notify_all()

    def on_nth(self, kind: type, n: int, action: Callable[[], None]) -> None:
        """Call action() on the receive thread as soon as the n-th frame of `kind` arrives."""
        with self._cond:
            self._triggers.append((kind, n, action))

    def wait_for(self, predicate: Callable[[list[Seen]], bool], timeout: float,
                 alive: Callable[[], bool] = lambda: True) -> bool:
        """Until predicate(frames so far) holds; False at the timeout or when not alive()."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self.seen):
                left = deadline - time.monotonic()
                if left <= 0 or not alive():
                    return predicate(self.seen)
                self._cond.wait(min(left, 0.5))
            return True

    def frames(self) -> list[Seen]:
        with self._cond:
            return list(self.seen)

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                  is_extended_id=False))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def _of(seen: list[Seen], kind: type) -> list[Seen]:
    return [x for x in seen if isinstance(x.frame, kind)]


def _cycles_on_the_wire(seen: list[Seen]) -> tuple[list[int], int]:
    """The loop's cycles as seen on the bus: SYNC indices per cycle, from cycle 0 on.

    Cycle 0 is the start-up probe the drive answered (its answer is cycle 0's sample in
    lockstep); it is the last SYNC before the first TORQUE_CMD carrying that command's counter.
    Returns (indices into ``seen`` of each cycle's SYNC, index of the first TORQUE_CMD).
    """
    first_cmd = next(i for i, x in enumerate(seen) if isinstance(x.frame, TorqueCommand))
    c0 = seen[first_cmd].frame.counter  # type: ignore[union-attr]
    syncs = [i for i, x in enumerate(seen) if isinstance(x.frame, Sync)]
    start = max(i for i in syncs if i < first_cmd and seen[i].frame.counter == c0)  # type: ignore[union-attr]
    return [i for i in syncs if i >= start], first_cmd


# --- 1. lockstep closed loop: the SocketCAN path reproduces the no-bus metrics --------------

# 0.8 s of table2_group1, the whole rise of the reference: tens of seconds in the VM, a few
# minutes on a loaded host (docs/testing.md, "The SocketCAN tier").
LOOP_CYCLES = 800


async def _loop_against(s: Scenario, settings: LoopSettings,
                        cycles: int) -> tuple[LoopResult, int, int]:
    async with DriveSession(BusChannel("socketcan", VCAN_CHANNEL), IDS) as session:
        ctrl = scenario_controller(s, CONTROLLER)
        # the reference as bus_runner and the daemon pass it
        result = await ControlLoop(session.link, ctrl, lambda t: float(s.reference(t)),  # type: ignore[arg-type]
                                   settings, cycles).run()
        await asyncio.sleep(0.1)  # let the emulator take the final DISABLE first
    return result, ctrl.counters.solver_failures, ctrl.counters.slack_steps


@pytest.mark.socketcan
@pytest.mark.timeout(900)
def test_lockstep_loop_over_vcan0_reproduces_the_no_bus_metrics(tmp_path: Path) -> None:
    s = _scenario(LOOP_CYCLES)
    rig_file = _rig_file(s, tmp_path / "rig.yaml")
    t0 = time.monotonic()
    emu = _emulator(rig_file, tmp_path / "trace.npz")
    try:
        # The no-bus reference, computed while the emulator process starts (imports take long).
        ref = compute(s, run(s, CONTROLLER, s.seed))
        t_ref = time.monotonic() - t0
        emu.wait_ready(READY_TIMEOUT_S)
        t_ready = time.monotonic() - t0
        settings = LoopSettings(period_s=s.ts, lockstep=True, lockstep_timeout_s=10.0,
                                startup_timeout_s=60.0, summary_every_s=0.0)
        loop, failures, slack_steps = asyncio.run(_loop_against(s, settings, LOOP_CYCLES))
        t_loop = time.monotonic() - t0 - t_ready
    finally:
        code = emu.stop(timeout_s=EXIT_TIMEOUT_S)
    assert code == 0, f"emulator exited {code}"
    rig = RigTrace.from_file(tmp_path / "trace.npz")

    assert loop.fault is None, loop.fault
    assert loop.cycles == LOOP_CYCLES
    assert loop.jitter["feedback_misses"] == 0
    assert loop.emergencies == 0
    # One trace row per SYNC. A start-up probe answered too late would add a row before cycle 0
    # (a plant step at rest, an encoder draw): the loop's cycles are the last LOOP_CYCLES rows.
    # In lockstep the loop waits lockstep_timeout_s for each probe's answer, so there is none.
    extra = len(rig) - LOOP_CYCLES
    assert extra == 0, f"{extra} unanswered start-up probes stepped the lockstep plant"
    rows = slice(extra, extra + LOOP_CYCLES)
    assert np.allclose(np.diff(rig.t[rows]), s.ts), "one plant step per SYNC"
    assert np.allclose(rig.x[:extra], 0.0, atol=1e-9), "the joint moved before cycle 0"
    rec = loop.record
    n = LOOP_CYCLES
    bus_trace = Trace(
        controller=CONTROLLER, seed=s.seed, t=rec.t[:n], reference=rec.reference[:n],
        x=rig.x[rows], u=rig.u[rows], d_hat=np.zeros((n, 2)), slack=np.zeros(n),
        margin=np.zeros(n), step_time=np.nan_to_num(rec.compute_us[:n]) * 1e-6,
        solver_failures=failures, slack_steps=slack_steps,
    )
    bus = compute(s, bus_trace)
    print(f"\nclosed loop over vcan0: {n} cycles in {t_loop:.1f} s "
          f"({t_loop / n * 1e3:.1f} ms/cycle), emulator ready after {t_ready:.1f} s, "
          f"no-bus reference {t_ref:.1f} s; unanswered probes {extra}; "
          f"rmse bus {bus['rmse']:.5g} ref {ref['rmse']:.5g}, "
          f"mvf bus {bus['mvf']:.4g} ref {ref['mvf']:.4g}")
    for key in ("rmse", "mae", "iae", "mad"):
        if ref[key] is not None:
            assert bus[key] == pytest.approx(ref[key], rel=REL_TRACKING), key
    for key in ("mvf", "msf"):
        if ref[key] is not None:
            assert bus[key] == pytest.approx(ref[key], rel=REL_PEAK_SPEED), key
    assert bus["max_violation"] is not None and bus["max_violation"] <= 1e-3
    assert bus["solver_failures"] == 0
    assert bus["steady_state_error"] == pytest.approx(ref["steady_state_error"], abs=1e-4)
    # The torque the drive applied is the controller's (up to the 1 mN m frame quantization).
    assert np.allclose(rig.u[rows][:-1], rec.u[: n - 1], atol=1e-3)


# --- 2. the emulator dies: the daemon safe-stops within K + 1 cycles and exits 3 -------------

K = 5  # --watchdog-cycles
# A lockstep feedback in the VM takes up to tens of ms, a few over 250 ms on a loaded host
# (docs/testing.md, "The SocketCAN tier").
FEEDBACK_TIMEOUT_MS = 500
DAEMON_CYCLES = 100  # --seconds 0.1 at ts = 1 ms
KILL_AFTER = 80  # feedback frames before the emulator is killed; the daemon runs on after
# After the kill the daemon runs its remaining cycles to the end on its own, each waiting the
# feedback timeout: (DAEMON_CYCLES - KILL_AFTER) * 0.5 s at most.


@pytest.mark.socketcan
@pytest.mark.timeout(900)
def test_silent_emulator_process_gives_daemon_safe_stop_and_exit_3(tmp_path: Path) -> None:
    s = _scenario(DAEMON_CYCLES)
    rig_file = _rig_file(s, tmp_path / "rig.yaml")
    out_json = tmp_path / "run.json"
    watch = BusWatch()
    emu = _emulator(rig_file, tmp_path / "trace.npz")
    daemon: subprocess.Popen[str] | None = None
    try:
        emu.wait_ready(READY_TIMEOUT_S)
        # Only now: the daemon gives the drive startup_timeout_s (5 s) to answer its first SYNC.
        daemon, output = _daemon(SCENARIO, "--seconds", f"{DAEMON_CYCLES * s.ts:g}",
                                 "--lockstep-timeout-s", str(FEEDBACK_TIMEOUT_MS / 1e3),
                                 "--watchdog-cycles", str(K), "--json", str(out_json))
        proc = daemon
        killed = threading.Event()

        def kill_emulator() -> None:  # our child, by its PID: no trace, no DISABLE, silence
            os.kill(emu.proc.pid, signal.SIGKILL)
            killed.set()

        watch.on_nth(FeedbackVel, KILL_AFTER, kill_emulator)
        ran = watch.wait_for(lambda seen: killed.is_set(), READY_TIMEOUT_S,
                             alive=lambda: proc.poll() is None)
        assert ran, (f"the daemon did not run {KILL_AFTER} cycles (exit code {proc.poll()}); "
                     f"output:\n{output.text()}")
        emu.proc.wait(timeout=30)
        rc = daemon.wait(timeout=EXIT_TIMEOUT_S + DAEMON_CYCLES * FEEDBACK_TIMEOUT_MS / 1e3)
        text = output.text()
    finally:
        if daemon is not None:
            _end(daemon)
        emu.kill()
        time.sleep(0.2)  # the last frames reach our socket
        watch.close()
    seen = watch.frames()
    assert not watch.rejected, watch.rejected[:5]  # every frame on the wire decoded

    assert rc == 3, f"daemon exited {rc}, expected 3 (safe stop); output:\n{text}"
    report = json.loads(out_json.read_text())
    fault, fault_cycle = report["fault"], report["fault_cycle"]
    assert fault == f"no valid feedback for {K} cycles", text
    assert f"SAFE STOP at cycle {fault_cycle}: {fault}" in text, text
    assert report["cycles"] == DAEMON_CYCLES, "the loop ran on in safe stop, it did not die"
    # K in a row after the kill; a single late feedback before it is a miss too (seen in the VM
    # with a heavily loaded host), the wire check below tells them apart.
    assert report["jitter"]["feedback_misses"] >= K
    assert report["emergencies"] == 0

    # What happened on the wire, cycle by cycle (index 0: the answered start-up probe).
    cycle_syncs, _ = _cycles_on_the_wire(seen)
    assert len(cycle_syncs) == DAEMON_CYCLES, "one SYNC per cycle"

    def cycle_of(i: int, counter: int) -> int | None:
        """The cycle of the latest SYNC `counter` before seen[i]; None: no such SYNC."""
        mine = [j for j in cycle_syncs if j < i and seen[j].frame.counter == counter]  # type: ignore[union-attr]
        return cycle_syncs.index(mine[-1]) if mine else None

    answers = [(i, x.frame) for i, x in enumerate(seen) if isinstance(x.frame, FeedbackVel)]
    last_valid = cycle_of(answers[-1][0], answers[-1][1].sync_counter)
    # (late answers to start-up probes are FEEDBACK_VEL frames too: not all 100 are cycles)
    assert last_valid is not None and last_valid >= KILL_AFTER // 2, (
        "it ran normally before the emulator died")
    commands = [(i, x.frame) for i, x in enumerate(seen) if isinstance(x.frame, TorqueCommand)]
    # The loop's last word is a DISABLE with the counter after its last cycle's (no SYNC).
    *per_cycle, (_, exit_cmd) = commands
    assert exit_cmd.control_word is ControlWord.DISABLE
    cmd_cycles = [(cycle_of(i, c.counter), c.control_word) for i, c in per_cycle]
    assert [cycle for cycle, _ in cmd_cycles] == list(range(DAEMON_CYCLES)), "one per cycle"
    first_disable = next(cycle for cycle, word in cmd_cycles if word is ControlWord.DISABLE)
    assert first_disable == fault_cycle, "the daemon's report is what went over the wire"
    assert 1 <= fault_cycle - last_valid <= K + 1
    # Up to the safe stop it kept commanding (after the last feedback: on its prediction) ...
    assert all(word is ControlWord.ENABLE for cycle, word in cmd_cycles if cycle < fault_cycle)
    # ... and from the safe stop on, every cycle only disabled the drive.
    assert all(word is ControlWord.DISABLE for cycle, word in cmd_cycles if cycle >= fault_cycle)
    print(f"\nemulator killed after cycle {last_valid}; safe stop at cycle {fault_cycle} "
          f"(K = {K}); daemon exit {rc}")


# --- 3. the daemon dies: the drive watchdog zeroes the torque and latches --------------------


@pytest.mark.socketcan
@pytest.mark.timeout(900)
def test_killed_daemon_trips_the_emulator_watchdog_and_it_latches(tmp_path: Path) -> None:
    s = load_named(MOVING_SCENARIO, trials=None)
    rig_file = _rig_file(s, tmp_path / "rig.yaml", DRIVE_WATCHDOG_S)
    trace_path = tmp_path / "trace.npz"
    watch = BusWatch()
    emu = _emulator(rig_file, trace_path)
    daemon: subprocess.Popen[str] | None = None
    try:
        emu.wait_ready(READY_TIMEOUT_S)
        daemon, output = _daemon(MOVING_SCENARIO, "--seconds", "60",
                                 "--lockstep-timeout-s", "5")
        proc = daemon

        def moving(seen: list[Seen]) -> bool:  # past the first cycles, the joint moving fast
            fbs = _of(seen, FeedbackVel)
            return len(fbs) >= 40 and abs(fbs[-1].frame.link_velocity) > 1.0  # type: ignore[union-attr]

        def moving_or_fault(seen: list[Seen]) -> bool:
            return moving(seen) or bool(seen) and isinstance(seen[-1].frame, Emergency)

        ok = watch.wait_for(moving_or_fault, READY_TIMEOUT_S, alive=lambda: proc.poll() is None)
        early = _of(watch.frames(), Emergency)
        assert not early, (f"the drive faulted while the daemon ran: {early[0].frame} (a cycle "
                           f"longer than the drive watchdog?); output:\n{output.text()}")
        assert ok, (f"the joint never moved (daemon exit code {proc.poll()}); "
                    f"output:\n{output.text()}")
        last_fb = _of(watch.frames(), FeedbackVel)[-1].frame
        assert isinstance(last_fb, FeedbackVel) and last_fb.status & StatusBits.ENABLED
        os.kill(daemon.pid, signal.SIGKILL)  # our child: no DISABLE, no clean stop
        daemon.wait(timeout=30)
        killed = len(watch.frames())

        got = watch.wait_for(lambda seen: bool(_of(seen, Emergency)), 30.0)
        assert got, "no EMCY after the daemon died"
        seen = watch.frames()
        emcy = _of(seen, Emergency)[0]
        # Nothing but frames already under way went out after the kill, and no EMCY before.
        assert all(not isinstance(x.frame, Emergency) for x in seen[:killed])
        last_cmd = _of(seen, TorqueCommand)[-1]
        assert isinstance(last_cmd.frame, TorqueCommand)
        assert last_cmd.frame.control_word is ControlWord.ENABLE, "the daemon died mid-motion"
        assert last_cmd.timestamp < emcy.timestamp
        e = emcy.frame
        assert isinstance(e, Emergency)
        assert e.fault_code is FaultCode.WATCHDOG_TIMEOUT and e.error_code == EmcyCode.RPDO_TIMEOUT
        trip_s = emcy.timestamp - last_cmd.timestamp
        assert DRIVE_WATCHDOG_S - 0.005 <= trip_s <= DRIVE_WATCHDOG_S + WATCHDOG_MARGIN_S, trip_s

        # The fault stays latched: SYNC it ourselves, also after an ENABLE command of ours.
        last_sync = _of(seen, Sync)[-1].frame
        assert isinstance(last_sync, Sync)
        c1 = next_counter(last_sync.counter)
        c2 = next_counter(c1)
        statuses: list[FeedbackVel] = []
        for counter, then_enable in ((c1, True), (c2, False)):
            time.sleep(0.2)
            before = len(watch.frames())  # counters wrap at 240: the daemon used ours before
            watch.send(IDS.sync, encode_sync(counter))

            def answer(seen: list[Seen], c: int = counter, n: int = before) -> FeedbackVel | None:
                fbs = [x.frame for x in _of(seen[n:], FeedbackVel)
                       if x.frame.sync_counter == c]  # type: ignore[union-attr]
                return fbs[0] if fbs else None  # type: ignore[return-value]

            assert watch.wait_for(lambda seen: answer(seen) is not None, 60.0), (
                f"no feedback for our SYNC {counter}")
            fb = answer(watch.frames())
            assert fb is not None
            statuses.append(fb)
            if then_enable:  # ignored in FAULT: only FAULT_RESET leaves it
                watch.send(IDS.torque_cmd, encode_torque_command(1.0, ControlWord.ENABLE,
                                                                 counter))
        for fb in statuses:
            assert fb.status & StatusBits.FAULT and fb.status & StatusBits.WATCHDOG_TRIPPED
            assert not fb.status & StatusBits.ENABLED
            assert fb.fault_code is FaultCode.WATCHDOG_TIMEOUT
        time.sleep(0.2)
        assert len(_of(watch.frames(), Emergency)) == 1, "one fault, one EMCY"
        code = emu.stop(timeout_s=EXIT_TIMEOUT_S)
    finally:
        if daemon is not None:
            _end(daemon)
        emu.kill()
        watch.close()
    assert code == 0, f"emulator exited {code}"
    assert not watch.rejected, watch.rejected[:5]  # every frame on the wire decoded

    rig = RigTrace.from_file(trace_path)
    assert list(rig.sync_counter[-2:]) == [c1, c2], "the last two rows are our SYNCs"
    daemon_rows = slice(0, len(rig) - 2)
    assert np.any(np.abs(rig.u[daemon_rows]) > 0.01), "the controller did drive the joint"
    assert not np.any(rig.status[daemon_rows] & StatusBits.FAULT)
    # Every row closed after the trip (the daemon's last period, and ours) carries zero torque,
    # our ENABLE of 1 N m included; the fault is latched in the status of our rows.
    assert np.all(rig.u[-3:] == 0.0), rig.u[-3:]
    assert np.all(rig.status[-2:] & StatusBits.FAULT)
    assert np.all(rig.fault_code[-2:] == FaultCode.WATCHDOG_TIMEOUT)
    print(f"\ndaemon killed mid-motion; EMCY {trip_s * 1e3:.0f} ms after its last command "
          f"(watchdog {DRIVE_WATCHDOG_S * 1e3:.0f} ms); fault latched over our SYNCs")
