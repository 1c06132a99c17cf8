"""The one adapter to firmware_sim: a scenario's emulated rig (its true plant, encoders and load
profile as a RigConfig), and the drive emulator running in this process (DriveSession's
emulated drive).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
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
