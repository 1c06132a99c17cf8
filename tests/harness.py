"""The tests' drive on a bus: a DriveSession against a test's responder, or against the
emulator, both on an in-process channel of their own."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Protocol, TypeVar

import can

from firmware_sim.emulator import Clock
from firmware_sim.rig import RigConfig
from sdc_hil.bus.emulated import EmulatedDrive, Placement
from sdc_hil.bus.frames import FrameIds
from sdc_hil.bus.link import ControllerLink
from sdc_hil.bus.session import DriveSession, InProcess

IDS = FrameIds(1)


class Drive(Protocol):
    def on_message(self, msg: can.Message) -> None: ...


D = TypeVar("D", bound=Drive)


@contextlib.asynccontextmanager
async def responding(drive_of: Callable[[can.BusABC], D],
                     ) -> AsyncIterator[tuple[ControllerLink, D]]:
    """The controller's link, and `drive_of(bus)` answering on the drive's end of the bus;
    after the block the last commands get 50 ms to arrive."""
    async with DriveSession(InProcess(), IDS) as session:
        bus = session.transport.open()
        drive = drive_of(bus)
        notifier = can.Notifier(bus, [drive.on_message], loop=asyncio.get_running_loop())
        try:
            yield session.link, drive
            await asyncio.sleep(0.05)
        finally:
            notifier.stop()
            bus.shutdown()


def emulated(rig: RigConfig, capture: Path | None = None,
             clock: Clock = Clock.LOCKSTEP) -> DriveSession:
    """The emulator as the drive, a task on the test's event loop (deterministic in lockstep)."""
    return DriveSession(InProcess(), rig.ids, capture=capture,
                        emulate=EmulatedDrive(rig, clock, placement=Placement.TASK))
