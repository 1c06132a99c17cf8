"""The one adapter to firmware_sim: a scenario's emulated rig (its true plant, encoders and load
profile as a RigConfig), the drive emulator running in this process (DriveSession's emulated
drive), or as its own process (`python -m firmware_sim`, EmulatorProcess).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

import can
import yaml

from firmware_sim.drive import DriveConfig
from firmware_sim.emulator import Clock, Emulator
from firmware_sim.faults import FaultInjection
from firmware_sim.rig import RigConfig
from sdc_hil.errors import BusError
from sdc_hil.fileio import write_text_atomic
from sdc_hil.schema.load import LoadProfile
from sdc_hil.schema.scenario import Scenario

from .multicast import Multicast
from .session import BusChannel

# Lockstep cycles are unpaced, for deterministic runs (CI): the drive's 50 ms wall-clock
# watchdog would trip on a scheduler stall of a loaded machine. The default is tested in
# tests/test_bus_runner.py and tests/test_drive.py.
LOCKSTEP_WATCHDOG_S = 1.0
SETTLE_S = 0.02  # before the emulator stops: time to take the controller's final DISABLE


def rig_of(s: Scenario, seed: int, **overrides: Any) -> RigConfig:
    """The scenario's rig; its drive applies torque as the scenario's drive timing says."""
    drive = replace(overrides.pop("drive", DriveConfig()), application=s.drive.application,
                    latency_s=s.drive.latency_s)
    return RigConfig(plant=s.plant, encoders=s.encoders, load=s.disturbance, drive=drive,
                     ts=s.ts, seed=seed, **overrides)


def load_rig(path: str | Path) -> RigConfig:
    """A rig file (`python -m firmware_sim --rig`'s); ConfigError names the file, key and reason."""
    return RigConfig.from_file(path)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Enum):
        return value.value
    return value


def write_rig(rig: RigConfig, path: str | Path) -> Path:
    """A rig file the emulator process loads with RigConfig.from_file."""
    return write_text_atomic(path, yaml.safe_dump(_plain(asdict(rig)), sort_keys=False))


def unloaded(rig: RigConfig) -> RigConfig:
    """The rig without its load profile."""
    return replace(rig, load=LoadProfile())


class Placement(Enum):
    """Where the emulator runs in this process."""

    THREAD = "thread"  # its own event loop on a thread: its work does not delay the loop's
    TASK = "task"  # a task on the controller's event loop: the two ends take turns


@dataclass(frozen=True)
class EmulatedDrive:
    """firmware_sim's drive emulator standing in for the drive: the rig, how its plant keeps
    time (one step per SYNC, or the wall clock), the faults to inject, where it runs."""

    rig: RigConfig
    clock: Clock = Clock.LOCKSTEP
    faults: FaultInjection | None = None
    placement: Placement = Placement.THREAD


# The emulator stands in for a drive's firmware, which answers SYNC in microseconds whatever
# else the host runs: SCHED_FIFO where permitted (ordinary scheduling otherwise), in its own
# process or on its thread.
EMULATOR_FIFO_PRIORITY = 50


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
        # Ordinary, a CPU-bound job on the host starves this thread: the loop's feedback comes
        # late, and a SCHED_FIFO loop waits on the interpreter lock while this thread holds it
        # unscheduled. Its bus's receive thread, started from here, inherits the policy.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(EMULATOR_FIFO_PRIORITY))

        async def serve() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.stats = await self.emulator.run(self._stop, on_ready=self._ready.set)

        try:
            asyncio.run(serve())
        except BaseException as exc:  # noqa: BLE001 - kept for the caller: start() raises it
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


class EmulatorTask:
    """The emulator as a task on the running event loop; an error of its run is raised by
    stop()."""

    def __init__(self, emulator: Emulator) -> None:
        self.emulator = emulator
        self.error: BaseException | None = None  # (none kept: stop() raises it)
        self._stop = asyncio.Event()
        self._task: asyncio.Task[object] | None = None

    async def start(self) -> None:
        self._task = asyncio.create_task(self.emulator.run(self._stop))
        await self.emulator.ready.wait()  # a frame sent before its notifier runs is lost

    async def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            await self._task


RunningEmulator = EmulatorThread | EmulatorTask


@contextlib.asynccontextmanager
async def emulating(drive: EmulatedDrive, bus: can.BusABC) -> AsyncIterator[RunningEmulator]:
    """The emulator serving `bus` (its run shuts the bus down) until the block ends; then it
    has SETTLE_S to take the final DISABLE, and stops."""
    try:
        emulator = Emulator(drive.rig, bus, clock=drive.clock, faults=drive.faults)
    except BaseException:
        bus.shutdown()
        raise
    if drive.placement is Placement.THREAD:
        thread = EmulatorThread(emulator)
        thread.start()
        try:
            yield thread
        finally:
            await asyncio.sleep(SETTLE_S)
            thread.stop()
    else:
        task = EmulatorTask(emulator)
        await task.start()
        try:
            yield task
        finally:
            await asyncio.sleep(SETTLE_S)
            await task.stop()


# Where the emulator's process and the controller meet: SocketCAN, or udp_multicast inside the
# private network namespace both are in (site.py).
ProcessTransport = BusChannel | Multicast
STOPPED = "STOPPED "  # the emulator's last stdout line: its drive's state, as JSON


class EmulatorProcess:
    """`python -m firmware_sim` on the transport's bus; started and ended by PID."""

    def __init__(self, rig_file: Path, transport: ProcessTransport, clock: Clock, trace: Path,
                 extra: list[str] | None = None) -> None:
        cmd = [sys.executable, "-u", "-m", "firmware_sim", "--rig", str(rig_file),
               "--interface", transport.interface, "--channel", transport.channel,
               "--clock", clock.value, "--trace", str(trace),
               "--parent-pid", str(os.getpid()), *(extra or [])]
        self.trace_path = trace
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=None, text=True)
        self.pid = self.proc.pid
        self._tail: list[str] = []
        with contextlib.suppress(OSError):  # not permitted: it runs, with more latency
            os.sched_setscheduler(self.pid, os.SCHED_FIFO,
                                  os.sched_param(EMULATOR_FIFO_PRIORITY))

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the emulator prints READY: a frame sent before its bus is open is lost."""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if not select.select([self.proc.stdout], [], [], left)[0]:
                break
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
        if self.proc.stdout is not None:
            self._tail = self.proc.stdout.read().splitlines()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def final_state(self) -> dict[str, object] | None:
        """The drive's state the emulator reported as it stopped (after stop()), or None."""
        for line in reversed(self._tail):
            if line.startswith(STOPPED):
                state: dict[str, object] = json.loads(line[len(STOPPED):])
                return state
        return None


@contextlib.asynccontextmanager
async def emulator_process(drive: EmulatedDrive, transport: ProcessTransport,
                           trace: Path | None = None, ready_timeout_s: float = 60.0,
                           extra: list[str] | None = None) -> AsyncIterator[EmulatorProcess]:
    """The drive's rig served by `python -m firmware_sim` on `transport` until the block ends;
    then it has SETTLE_S to take the final DISABLE, and is stopped by SIGTERM (its trace
    written to `trace`, if given). `extra`: more of its flags (fault injection)."""
    if drive.faults is not None:
        raise BusError("fault injection is for an emulator in this process")
    with tempfile.TemporaryDirectory(prefix="sdc-hil-emulator-") as tmp:
        rig_file = write_rig(drive.rig, Path(tmp) / "rig.yaml")
        proc = EmulatorProcess(rig_file, transport, drive.clock, trace or Path(tmp) / "trace.npz",
                               extra)
        try:
            await asyncio.to_thread(proc.wait_ready, ready_timeout_s)
            yield proc
        finally:
            await asyncio.sleep(SETTLE_S)
            await asyncio.to_thread(proc.stop)
