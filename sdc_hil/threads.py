"""Threads that work off the control path: recordings, captures, file loads.

On Linux a thread inherits its creator's scheduling policy, so a writer started by the loop's
SCHED_FIFO thread would compete with the loop at its real-time priority.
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
