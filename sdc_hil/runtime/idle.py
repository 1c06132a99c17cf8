"""The control loop's idle time: the part of each period in which its event loop is free.

A paced cycle is busy from its timer's wake to its torque write: work that runs on the event
loop then (a command socket request: parse, answer, encode, a few tenths of a millisecond of
Python; docs/operations.md) delays this cycle's SYNC, feedback or step, and can make it miss
its deadline. Work that starts after the torque write and is done before the next wake delays
nothing. So the loop opens its idle time at the end of every cycle, until `reserve_ns` before
its next wake, and such work waits for it one piece at a time (`await idle.wait(need_ns)`),
starting only if its expected cost fits in what is left.

A piece that finds no idle time for `max_wait_s` is counted and runs at the next end of a cycle
anyway: with every cycle overrunning, the loop misses its deadlines already, and an operator's
stop must still get through. Before a paced loop starts and after it ends (and in lockstep,
where no cycle has a deadline), the event loop is free.
"""

from __future__ import annotations

import asyncio
import contextlib
import time


class IdleTime:
    def __init__(self, reserve_ns: int = 0, max_wait_s: float = 0.05) -> None:
        if reserve_ns < 0 or not max_wait_s > 0:
            raise ValueError(f"reserve_ns must be >= 0 and max_wait_s > 0, got {reserve_ns} "
                             f"and {max_wait_s}")
        self.reserve_ns = reserve_ns
        self.max_wait_s = max_wait_s
        self.starved = 0  # pieces of work that found no idle time in max_wait_s
        self.opened = 0  # idle times opened: work that saw it change spanned a cycle
        self._until: int | None = None  # None: no paced loop running, always free
        self._opened = asyncio.Event()

    def close(self) -> None:
        """A cycle began: busy until the next open_until()."""
        self._until = 0

    def open_until(self, wake_ns: int) -> None:
        """The cycle is done; the next one wakes at wake_ns (time.monotonic_ns())."""
        self._until = wake_ns - self.reserve_ns
        self.opened += 1
        self._opened.set()

    def release(self) -> None:
        """The paced loop ended (or never started): free from now on."""
        self._until = None
        self._opened.set()

    def is_open(self, need_ns: int = 0) -> bool:
        """Is there idle time, need_ns of it at least?"""
        return self._until is None or time.monotonic_ns() + need_ns < self._until

    async def wait(self, need_ns: int = 0) -> bool:
        """Return when work that takes need_ns may start without delaying a cycle: True.

        After max_wait_s without, the work is counted as starved and takes the next idle time
        that opens, however short: right after a cycle, where it delays the next one least (or,
        with no cycle in another max_wait_s either, it goes then): False."""
        if self.is_open(need_ns):
            return True
        try:
            async with asyncio.timeout(self.max_wait_s):
                while not self.is_open(need_ns):
                    self._opened.clear()
                    await self._opened.wait()
            return True
        except TimeoutError:
            self.starved += 1
        if not self.is_open():
            self._opened.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.max_wait_s):
                    await self._opened.wait()
        return False
