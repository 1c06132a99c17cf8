"""One owner of a drive on a bus: the bus, the controller's link and, when asked, the emulator.

    async with DriveSession(InProcess(), FrameIds(1), emulate=EmulatedDrive(rig)) as drive:
        result = await ControlLoop(drive.link, ...).run()

The transport says where the two ends meet: a bus python-can opens from configuration
(`BusChannel`: socketcan, a USB adapter), or python-can's virtual interface on a channel named
for the session alone (`InProcess`). Every `open()` is one more end of the same bus, so the
emulator and the controller each get their own. Everything is closed in reverse order of
opening, however the block ends: the link (its receive thread, the capture), the bus, then
the emulator, which first gets a moment to take the loop's final DISABLE.

firmware_sim is imported only for an emulated drive, through its adapter (emulated.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, ClassVar

import can

from sdc_hil.errors import BusError

from .frames import FrameIds
from .link import ControllerLink, open_bus
from .multicast import Multicast

if TYPE_CHECKING:
    from .emulated import EmulatedDrive, RunningEmulator


@dataclass(frozen=True)
class BusChannel:
    """A bus python-can opens from configuration: a drive on socketcan (vcan0), an adapter."""

    interface: str
    channel: str

    def open(self) -> can.BusABC:
        return open_bus(self.interface, self.channel)

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


def _fresh_channel() -> str:
    return f"sdc-hil-{uuid.uuid4().hex}"


@dataclass(frozen=True)
class InProcess:
    """python-can's virtual interface on a channel of its own: both ends in this process (a
    virtual bus does not cross processes), and no other run's frames on it."""

    channel: str = field(default_factory=_fresh_channel)
    interface: ClassVar[str] = "virtual"

    @classmethod
    def named(cls, prefix: str) -> InProcess:
        """A fresh channel whose name says whose it is (in logs and the daemon's status)."""
        return cls(f"{prefix}-{uuid.uuid4().hex}")

    def open(self) -> can.BusABC:
        return open_bus(self.interface, self.channel)

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


# Where a session's bus is: a value with `interface`, `channel` and `open()`; callers only pass
# it on. Multicast is udp_multicast inside a private network namespace (site.py).
Transport = BusChannel | InProcess | Multicast


class DriveSession:
    """The bus to one drive and the controller's ControllerLink on it; with `emulate`,
    firmware_sim's emulator is that drive, started first and stopped last.

    `async with` does both steps; the daemon takes them one by one (start_drive, then its
    real-time knobs, then connect) and closes the session with its other resources.
    """

    def __init__(self, transport: Transport, ids: FrameIds, *,
                 emulate: EmulatedDrive | None = None, capture: Path | None = None) -> None:
        self.transport, self.ids = transport, ids
        self.emulate, self.capture = emulate, capture
        self.emulated: RunningEmulator | None = None  # kept after the close: its trace, state
        self._link: ControllerLink | None = None
        self._stack = contextlib.AsyncExitStack()

    @property
    def link(self) -> ControllerLink:
        if self._link is None:
            raise BusError(f"no link to the drive on {self.transport}: not connected")
        return self._link

    async def start_drive(self) -> None:
        """Start the emulated drive, if asked for, and wait until it listens."""
        if self.emulate is None or self.emulated is not None:
            return
        from .emulated import emulating

        self.emulated = await self._stack.enter_async_context(
            emulating(self.emulate, self.transport.open()))

    def connect(self) -> ControllerLink:
        """Open the controller's end of the bus and the link on it (capture included)."""
        bus = self.transport.open()
        self._stack.callback(bus.shutdown)
        self._link = ControllerLink(bus, self.ids, asyncio.get_running_loop(),
                                    capture=self.capture)
        self._stack.callback(self._link.close)
        return self._link

    async def __aenter__(self) -> DriveSession:
        try:
            await self.start_drive()
            self.connect()
        except BaseException:
            await self._stack.aclose()
            raise
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> bool | None:
        return await self._stack.__aexit__(exc_type, exc, tb)
