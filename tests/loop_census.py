"""`sdc-hil` with a record of when its control cycles and its command work ran: a test's look
inside the daemon's event loop (test_service_commands.py).

    python tests/loop_census.py OUT.npz ARGS...   (ARGS as for `sdc-hil`)

Saved in OUT.npz at exit:
- cycles:   (deadline, end) of every control cycle in time.monotonic_ns(): its timer's
            expiration, and the cycle's end (after its torque write);
- pieces:   (start, cpu, starved, need) of every piece of the command server's work that
            waits for idle time (a request answered, a client hung up on): its start once the
            wait is over, in time.monotonic_ns(); the thread CPU time it took (not wall time: a
            preemption by the host is not work the daemon did); 1 if it had found no
            idle time in max_wait_s; the idle time it waited for (its expected cost), ns;
- full:     True if a table filled up (rows past it were not kept).

Rows go into arrays allocated up front: a growing list of tuples would itself make the
collector pause the loop.
"""

from __future__ import annotations

import asyncio
import atexit
import runpy
import sys
import time
from pathlib import Path

sys.path[0] = str(Path(__file__).resolve().parents[1])  # this checkout's sdc_hil, as -m would

import numpy as np  # noqa: E402

from sdc_hil.runtime.idle import IdleTime  # noqa: E402
from sdc_hil.runtime.loop import ControlLoop  # noqa: E402
from sdc_hil.service.command.server import CommandServer  # noqa: E402

OUT = sys.argv.pop(1)


class _Rows:
    def __init__(self, columns: int, capacity: int = 400_000) -> None:
        self.a = np.zeros((capacity, columns), np.int64)
        self.n = 0

    def add(self, *row: int) -> None:
        if self.n < len(self.a):
            self.a[self.n] = row
            self.n += 1

    def rows(self) -> np.ndarray:
        return self.a[:self.n]


cycles, pieces = _Rows(2), _Rows(4)


_wait, _turn, _took = IdleTime.wait, CommandServer._turn, CommandServer._took
_found: dict[int, tuple[bool, int]] = {}  # id(task) -> its last wait: found idle time?, need
_begun: dict[int, tuple[int, int, int, int]] = {}  # id(task) -> (start, CPU, starved, need)


async def _waited(self, need_ns=0):  # noqa: ANN001, ANN202
    found = await _wait(self, need_ns)
    _found[id(asyncio.current_task())] = found, need_ns
    return found


async def _turned(self):  # noqa: ANN001, ANN202
    began = await _turn(self)
    task = id(asyncio.current_task())
    found, need = _found.pop(task, (True, 0))
    _begun[task] = time.monotonic_ns(), time.thread_time_ns(), int(not found), need
    return began


def _counted(self, began):  # noqa: ANN001, ANN202
    """The end of a piece of work (a request answered, a client hung up on)."""
    _took(self, began)
    w0, c0, starved, need = _begun.pop(id(asyncio.current_task()))
    pieces.add(w0, time.thread_time_ns() - c0, starved, need)


IdleTime.wait = _waited  # type: ignore[method-assign]
CommandServer._turn = _turned  # type: ignore[method-assign]
CommandServer._took = _counted  # type: ignore[method-assign]
_cycle = ControlLoop._cycle


async def _counted_cycle(self, i, t, counter, deadline, wake, feedback_deadline):  # noqa: ANN001, ANN202, PLR0913
    await _cycle(self, i, t, counter, deadline, wake, feedback_deadline)
    cycles.add(deadline, time.monotonic_ns())


ControlLoop._cycle = _counted_cycle  # type: ignore[method-assign]


@atexit.register
def _save() -> None:
    full = cycles.n == len(cycles.a) or pieces.n == len(pieces.a)
    np.savez(OUT, cycles=cycles.rows(), pieces=pieces.rows(), full=full)


sys.argv[0] = "sdc-hil"
runpy.run_module("sdc_hil.cli", run_name="__main__")
