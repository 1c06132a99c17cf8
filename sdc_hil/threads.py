"""Threads that work off the control path: recordings, captures, file loads, the loop's summary.

On Linux a thread inherits its creator's scheduling policy, so a writer started by the loop's
SCHED_FIFO thread would compete with the loop at its real-time priority. A thread the loop
waits on through the interpreter lock must not be preemptible by the host's ordinary work
either: `below_the_loop`.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)
BACKGROUND_NICE = 10


def background_thread() -> None:
    """Make the calling thread ordinary, low-priority work: SCHED_OTHER at nice 10, even when
    the process runs SCHED_FIFO. Silent when refused: it then runs as it was started."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        # Linux: a thread's nice value is per thread, addressed by its thread id.
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)
    except OSError:
        log.debug("could not lower this thread's priority", exc_info=True)


BELOW_THE_LOOP_PRIORITY = 1  # SCHED_FIFO's lowest: the loop and the emulator preempt it


def below_the_loop() -> None:
    """For short Python work that a SCHED_FIFO loop must not wait for (its periodic timing
    summary, runtime/loop.py; the capture's and the cycle log's writers): SCHED_FIFO at the
    lowest priority when started from a SCHED_FIFO thread, else `background_thread`.
    Ordinary, a loaded host preempts it while it holds the interpreter lock, and the loop
    waits for the lock as long (up to ~1 s measured at a load of 9 on 2 cores); at FIFO 1 it
    hands the lock over within the switch interval."""
    if os.sched_getscheduler(0) != os.SCHED_FIFO:
        background_thread()
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(BELOW_THE_LOOP_PRIORITY))
    except OSError:
        log.debug("could not set this thread's priority", exc_info=True)
