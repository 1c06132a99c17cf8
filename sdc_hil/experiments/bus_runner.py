"""A scenario's closed loop over a CAN bus: the control loop against the drive emulator.

In process, over python-can's `virtual` interface (both ends in one event loop), or with the
emulator as its own process over SocketCAN (vcan0). The true plant states come from the
emulator's trace, one per SYNC, so the metrics are those of the no-bus runner: in lockstep the
two agree up to the frames' quantization (tests/test_bus_runner.py states the tolerance).

Each run function takes ``capture``: an .asc or .blf path for every frame the controller's
link saw and sent (sdc_hil/capture.py), closed however the run ends.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path

import can
import numpy as np

from firmware_sim.emulator import Clock, Emulator
from firmware_sim.faults import FaultInjection
from firmware_sim.trace import RigTrace
from sdc_hil.bus.emulated import rig_of, write_rig
from sdc_hil.bus.link import ControllerLink, open_bus
from sdc_hil.errors import BusError
from sdc_hil.runtime.foreground import run_in_foreground
from sdc_hil.runtime.loop import ControlLoop, LoopResult, LoopSettings
from sdc_hil.schema.scenario import Scenario

from .runner import Trace, controller_of

LOCKSTEP_WATCHDOG_S = 1.0


@dataclass(frozen=True)
class BusRun:
    loop: LoopResult
    rig: RigTrace
    trace: Trace  # in the no-bus runner's form, for metrics and plots
    emulator_stats: str


def _trace(name: str, seed: int, loop: LoopResult, rig: RigTrace, failures: int,
           slack_steps: int) -> Trace:
    n = min(loop.cycles, len(rig))
    rec = loop.record
    return Trace(
        controller=name, seed=seed, t=rec.t[:n], reference=rec.reference[:n], x=rig.x[:n],
        u=rig.u[:n], d_hat=np.zeros((n, 2)), slack=np.zeros(n), margin=np.zeros(n),
        step_time=np.nan_to_num(rec.compute_us[:n]) * 1e-6, solver_failures=failures,
        slack_steps=slack_steps,
    )


async def _run_in_process(s: Scenario, name: str, seed: int, clock: Clock,
                          settings: LoopSettings, faults: FaultInjection | None,
                          cycles: int, capture: Path | None) -> BusRun:
    channel = f"sdc-hil-{uuid.uuid4().hex}"
    rig = rig_of(s, seed)
    if clock is Clock.LOCKSTEP:
        # Lockstep is for deterministic runs (CI): the drive's 50 ms wall-clock watchdog would
        # trip on a scheduler stall of a loaded machine. The watchdog is tested with its
        # default in tests/test_bus_runner.py and tests/test_drive.py.
        rig = replace(rig, drive=replace(rig.drive, watchdog_s=LOCKSTEP_WATCHDOG_S))
    emulator = Emulator(rig, can.Bus(interface="virtual", channel=channel), clock=clock,
                        faults=faults)
    ctrl = controller_of(s, name)
    ctrl_bus = can.Bus(interface="virtual", channel=channel)
    stop = asyncio.Event()
    emu_task = asyncio.create_task(emulator.run(stop))
    await emulator.ready.wait()
    try:
        link = ControllerLink(ctrl_bus, rig.ids, asyncio.get_running_loop(), capture=capture)
    except BaseException:  # e.g. a capture path that cannot be written: end the emulator too
        ctrl_bus.shutdown()
        stop.set()
        await emu_task
        raise
    try:
        result = await run_in_foreground(
            ControlLoop(link, ctrl, lambda t: float(s.reference(t)), settings, cycles))
        await asyncio.sleep(0.02)  # let the emulator take the final DISABLE first
    finally:
        link.close()
        ctrl_bus.shutdown()
        stop.set()
        stats = await emu_task
    rig_trace = emulator.trace()
    c = ctrl.counters
    return BusRun(result, rig_trace, _trace(name, seed, result, rig_trace, c.solver_failures,
                                            c.slack_steps), str(stats))


class EmulatorThread:
    """The emulator on its own event loop in a thread: in one process, but its work does not
    delay the control loop's event loop (python-can's virtual bus is thread-safe)."""

    def __init__(self, emulator: Emulator) -> None:
        self.emulator = emulator
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.stats: object = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="firmware_sim", daemon=True)

    def _main(self) -> None:
        async def serve() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.stats = await self.emulator.run(self._stop, on_ready=self._ready.set)

        try:
            asyncio.run(serve())
        except BaseException as exc:  # noqa: BLE001 - reported to the caller by stop()
            self.error = exc
            self._ready.set()

    def start(self, timeout_s: float = 10.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout_s) or self.error is not None:
            raise BusError(f"the in-process drive emulator did not start: {self.error}")

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)


def run_paced_in_process(s: Scenario, name: str, seed: int, *, settings: LoopSettings,
                         cycles: int, clock: Clock = Clock.REALTIME,
                         faults: FaultInjection | None = None,
                         capture: Path | None = None) -> BusRun:
    """The loop paced in real time over the virtual bus, the emulator in its own thread
    (demo, bench --loop); its plant follows the wall clock or steps once per SYNC."""
    channel = f"sdc-hil-{uuid.uuid4().hex}"
    rig = rig_of(s, seed)
    emulator = Emulator(rig, can.Bus(interface="virtual", channel=channel), clock=clock,
                        faults=faults)
    thread = EmulatorThread(emulator)
    thread.start()
    ctrl = controller_of(s, name)

    async def control() -> LoopResult:
        ctrl_bus = can.Bus(interface="virtual", channel=channel)
        try:
            link = ControllerLink(ctrl_bus, rig.ids, asyncio.get_running_loop(),
                                  capture=capture)
        except BaseException:
            ctrl_bus.shutdown()
            raise
        try:
            result = await run_in_foreground(
                ControlLoop(link, ctrl, lambda t: float(s.reference(t)), settings, cycles))
            await asyncio.sleep(0.02)  # let the emulator take the final DISABLE first
            return result
        finally:
            link.close()
            ctrl_bus.shutdown()

    try:
        result = asyncio.run(control())
    finally:
        thread.stop()
    if thread.error is not None:
        raise BusError(f"the in-process drive emulator failed: {thread.error}")
    rig_trace = emulator.trace()
    c = ctrl.counters
    return BusRun(result, rig_trace, _trace(name, seed, result, rig_trace, c.solver_failures,
                                            c.slack_steps), str(thread.stats))


def run_on_bus(s: Scenario, name: str, seed: int, *, clock: Clock = Clock.LOCKSTEP,
               settings: LoopSettings | None = None, faults: FaultInjection | None = None,
               cycles: int | None = None, capture: Path | None = None) -> BusRun:
    """In process over the virtual bus; lockstep unpaced, realtime paced at Ts."""
    if settings is None:
        settings = LoopSettings(period_s=s.ts, lockstep=clock is not Clock.REALTIME)
    return asyncio.run(_run_in_process(s, name, seed, Clock(clock), settings, faults,
                                       cycles or s.steps, capture))


# --- the emulator as its own process over SocketCAN ------------------------------------------


class EmulatorProcess:
    """`python -m firmware_sim` on a SocketCAN channel; started and ended by PID."""

    def __init__(self, rig_file: Path, channel: str, clock: Clock, trace: Path,
                 extra: list[str] | None = None) -> None:
        cmd = [sys.executable, "-u", "-m", "firmware_sim", "--rig", str(rig_file),
               "--interface", "socketcan", "--channel", channel, "--clock", clock.value,
               "--trace", str(trace), *(extra or [])]
        self.trace_path = trace
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=None, text=True)

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the emulator prints READY: a frame sent before its bus is open is lost."""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if line.strip() == "READY":
                return
            if not line and self.proc.poll() is not None:
                raise BusError(f"the drive emulator exited with code {self.proc.returncode} "
                               "before it was ready")
        self.kill()
        raise BusError(f"the drive emulator was not ready within {timeout_s:.0f} s")

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


async def _run_against_process(s: Scenario, name: str, seed: int, channel: str, clock: Clock,
                               settings: LoopSettings, cycles: int, ready_timeout_s: float,
                               extra: list[str] | None, capture: Path | None) -> BusRun:
    with tempfile.TemporaryDirectory(prefix="sdc-hil-") as tmp:
        rig_file = write_rig(rig_of(s, seed), Path(tmp) / "rig.yaml")
        emu = EmulatorProcess(rig_file, channel, clock, Path(tmp) / "trace.npz", extra)
        ctrl_bus = None
        try:
            emu.wait_ready(ready_timeout_s)
            ctrl_bus = open_bus("socketcan", channel)
            ctrl = controller_of(s, name)  # before the link: nothing to close if this fails
            link = ControllerLink(ctrl_bus, rig_of(s, seed).ids, asyncio.get_running_loop(),
                                  capture=capture)
            try:
                result = await run_in_foreground(
                    ControlLoop(link, ctrl, lambda t: float(s.reference(t)), settings, cycles))
            finally:
                link.close()
        finally:
            if ctrl_bus is not None:
                ctrl_bus.shutdown()
            code = emu.stop()
        if not os.path.exists(emu.trace_path):
            raise BusError(f"the drive emulator left no trace (exit code {code})")
        rig_trace = RigTrace.from_file(emu.trace_path)
    c = ctrl.counters
    return BusRun(result, rig_trace, _trace(name, seed, result, rig_trace, c.solver_failures,
                                            c.slack_steps), f"emulator exit code {code}")


def run_against_process(s: Scenario, name: str, seed: int, *, channel: str = "vcan0",
                        clock: Clock = Clock.REALTIME, settings: LoopSettings | None = None,
                        cycles: int | None = None, ready_timeout_s: float = 60.0,
                        extra: list[str] | None = None, capture: Path | None = None) -> BusRun:
    if settings is None:
        settings = LoopSettings(period_s=s.ts, lockstep=clock is not Clock.REALTIME)
    return asyncio.run(_run_against_process(s, name, seed, channel, Clock(clock), settings,
                                            cycles or s.steps, ready_timeout_s, extra,
                                            capture))
