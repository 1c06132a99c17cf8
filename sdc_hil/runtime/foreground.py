"""How the foreground commands (demo, bench --loop, calibrate) run a control loop: with
Ctrl-C as a stop, and setup's objects frozen out of the garbage collector's way, as the daemon
runs its loop (service/daemon.py: SIGTERM, realtime.gc_frozen).

Why not asyncio.run's own SIGINT handling: it cancels the main task, and in Python 3.11 a
cancel requested while the loop's code runs between awaits (the common case: the loop spends
most of a cycle in the controller) is taken by the next asyncio.timeout() that expires as its
own (link.feedback's deadline) and swallowed, and the demo ran to its end (docs/realtime.md).
An event the loop reads every cycle cannot be lost, and the joint is
stopped as the daemon stops it: the torque fades to zero, then the drive is disabled. A second
Ctrl-C disables at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import threading
from collections.abc import Iterator

from sdc_hil.errors import Interrupted

from .loop import ControlLoop, LoopResult
from .realtime import gc_frozen

__all__ = ["Interrupted", "ctrl_c_sets", "run_in_foreground"]


@contextlib.contextmanager
def ctrl_c_sets(first: asyncio.Event, second: asyncio.Event | None = None) -> Iterator[None]:
    """SIGINT sets `first`, a second one `second`, for the duration (in the main thread, where
    signals go; elsewhere nothing changes). asyncio.run's handler is put back after."""
    loop = asyncio.get_running_loop()

    def on_sigint() -> None:
        (second if second is not None and first.is_set() else first).set()

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.getsignal(signal.SIGINT)
    loop.add_signal_handler(signal.SIGINT, on_sigint)
    try:
        yield
    finally:
        loop.remove_signal_handler(signal.SIGINT)
        signal.signal(signal.SIGINT, before)  # asyncio.run's, for the teardown after this


async def run_in_foreground(control: ControlLoop) -> LoopResult:
    """control.run() with SIGINT as its stop (then abort); Interrupted if that ended it.

    A run that ended in a safe stop is returned as such, Ctrl-C or not: its cause matters more.
    """
    stop, abort = asyncio.Event(), asyncio.Event()
    with ctrl_c_sets(stop, abort), gc_frozen():
        # (gc_frozen not nested in another: its exit would unfreeze the outer)
        result = await control.run(stop, abort)
    if result.fault is None and result.stopped is not None:
        how = ("the torque faded to zero and the drive was disabled" if result.stopped == "ramp"
               else "the drive was disabled at once")
        raise Interrupted(f"interrupted at cycle {result.cycles}: {how}")
    return result
