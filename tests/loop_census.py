"""`sdc-hil` with a record of when its control cycles and its command work ran: a test's look
inside the daemon's event loop (test_service_commands.py).

    python tests/loop_census.py OUT.npz ARGS...   (ARGS as for `sdc-hil`)

Saved in OUT.npz at exit:
- cycles:   (deadline, end) of every control cycle in time.monotonic_ns(): its timer's
            expiration, and the cycle's end (after its torque write);
- requests: (start, cpu) of every command-server request, from its parsing to its reply
            queued, and of every hang-up on a client: the start in time.monotonic_ns(), and
            the thread CPU time it took (not wall time: a preemption by this VM's host is not
            work the daemon did).

Rows go into arrays allocated up front: a growing list of tuples would itself make the
collector pause the loop.
"""

from __future__ import annotations

import atexit
import runpy
import sys
import time
from pathlib import Path

sys.path[0] = str(Path(__file__).resolve().parents[1])  # this checkout's sdc_hil, as -m would

import numpy as np  # noqa: E402

from sdc_hil.command.server import CommandServer  # noqa: E402
from sdc_hil.loop import ControlLoop  # noqa: E402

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


cycles, requests = _Rows(2), _Rows(2)


_answer, _send, _hang_up = CommandServer._answer, CommandServer._send, CommandServer._hang_up
_begun: dict[int, tuple[int, int]] = {}  # id(client) -> when its request's answer began


async def _answered(self, line, client):  # noqa: ANN001, ANN202
    _begun[id(client)] = time.monotonic_ns(), time.thread_time_ns()
    return await _answer(self, line, client)


def _sent(self, writer, data, client):  # noqa: ANN001, ANN202
    """The end of a request: its reply queued (or its client dropped)."""
    queued = _send(self, writer, data, client)
    w0, c0 = _begun.pop(id(client))
    requests.add(w0, time.thread_time_ns() - c0)
    return queued


def _hung_up(self, writer, reason):  # noqa: ANN001, ANN202
    w0, c0 = time.monotonic_ns(), time.thread_time_ns()
    _hang_up(self, writer, reason)
    requests.add(w0, time.thread_time_ns() - c0)


CommandServer._answer = _answered  # type: ignore[method-assign]
CommandServer._send = _sent  # type: ignore[method-assign]
CommandServer._hang_up = _hung_up  # type: ignore[method-assign]
_cycle = ControlLoop._cycle


async def _counted_cycle(self, i, t, counter, deadline, wake, feedback_deadline):  # noqa: ANN001, ANN202, PLR0913
    await _cycle(self, i, t, counter, deadline, wake, feedback_deadline)
    cycles.add(deadline, time.monotonic_ns())


ControlLoop._cycle = _counted_cycle  # type: ignore[method-assign]


@atexit.register
def _save() -> None:
    np.savez(OUT, cycles=cycles.rows(), requests=requests.rows())


sys.argv[0] = "sdc-hil"
runpy.run_module("sdc_hil.cli", run_name="__main__")
