"""The control loop's idle time (sdc_hil/idle.py) and the work that waits for it."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from sdc_hil.bus.frames import ControlWord
from sdc_hil.bus.link import ControllerLink
from sdc_hil.runtime.idle import IdleTime
from sdc_hil.runtime.loop import WARM_UP_STEPS, ControlLoop, LoopSettings
from sdc_hil.service.command.client import request
from sdc_hil.service.command.server import CommandServer
from tests.harness import responding
from tests.test_command_socket import FakeHandler
from tests.test_loop_link import Constant, Responder

pytestmark = pytest.mark.timeout(60)
MS = 1_000_000


def test_without_a_loop_work_goes_at_once() -> None:
    idle = IdleTime(reserve_ns=MS)
    asyncio.run(asyncio.wait_for(idle.wait(need_ns=10 * MS), 0.01))
    assert idle.is_open() and idle.starved == 0


def test_work_waits_for_the_end_of_a_cycle_and_for_enough_time_left() -> None:
    async def main() -> tuple[float, bool, bool]:
        idle = IdleTime(reserve_ns=MS, max_wait_s=30.0)  # no give-up in this test
        idle.close()  # a cycle running
        waiter = asyncio.create_task(idle.wait(need_ns=2 * MS))
        await asyncio.sleep(0.01)
        assert not waiter.done()
        idle.open_until(time.monotonic_ns() + 2 * MS)  # 1 ms left after the reserve: too little
        await asyncio.sleep(0.01)
        assert not waiter.done()
        opened = time.monotonic()
        idle.open_until(time.monotonic_ns() + 50 * MS)
        assert await waiter is True  # found, not given up on
        after = time.monotonic() - opened
        return after, idle.is_open(need_ns=2 * MS), idle.is_open(need_ns=60 * MS)

    after, fits, too_long = asyncio.run(main())
    assert after < 0.005 and fits and not too_long


def test_work_that_finds_no_idle_time_is_counted_and_goes_right_after_a_cycle() -> None:
    async def main() -> tuple[bool, str, float, int]:
        idle = IdleTime(reserve_ns=MS, max_wait_s=0.05)
        idle.close()
        phase = ["cycle"]

        async def work() -> tuple[bool, str]:
            found = await idle.wait(need_ns=10 * MS)  # more than any cycle leaves
            return found, phase[0]

        t0 = time.monotonic()
        waiter = asyncio.create_task(work())
        while not waiter.done():  # cycles that end with 0.5 ms to go, less than 10 ms needed
            idle.close()
            phase[0] = "cycle"
            await asyncio.sleep(0.002)
            idle.open_until(time.monotonic_ns() + MS // 2 + MS)
            phase[0] = "idle"
            await asyncio.sleep(0)  # the waiter's turn comes first
        found, seen = await waiter
        return found, seen, time.monotonic() - t0, idle.starved

    found, seen, waited, starved = asyncio.run(main())
    assert not found and starved == 1
    assert seen == "idle"  # it went right after a cycle, not at its give-up time
    assert 0.05 <= waited < 0.5


def test_with_no_cycle_at_all_starved_work_goes_after_twice_max_wait() -> None:
    async def main() -> tuple[bool, float]:
        idle = IdleTime(max_wait_s=0.05)
        idle.close()  # a cycle that never ends
        t0 = time.monotonic()
        found = await idle.wait()
        return found, time.monotonic() - t0

    found, waited = asyncio.run(main())
    assert not found and 0.1 <= waited < 0.5


def test_a_request_is_answered_only_in_idle_time(tmp_path: Path) -> None:
    async def main() -> tuple[float, int]:
        idle = IdleTime(max_wait_s=30.0)  # it waits for the idle time, not the give-up
        idle.close()
        async with CommandServer(tmp_path / "s.sock", FakeHandler(), loop_idle=idle) as server:
            asked = asyncio.create_task(asyncio.to_thread(request, server.path, "status"))
            await asyncio.sleep(0.02)  # still closed: not answered
            assert not asked.done()
            opened = time.monotonic()
            idle.open_until(time.monotonic_ns() + 1_000 * MS)
            assert (await asked)["ok"]
            return time.monotonic() - opened, server._cost_ns

    after, cost_ns = asyncio.run(main())
    assert after < 1.0 and cost_ns > 0  # its cost learnt from the request's thread time


class _Watched:
    """Says whether a cycle is under way on `link`: from its SYNC to its torque write."""

    def __init__(self, link: ControllerLink) -> None:
        self.busy = False
        send_sync, send_torque = link.send_sync, link.send_torque

        def sync(counter: int) -> bool:
            self.busy = True
            return send_sync(counter)

        def torque(torque: float, word: ControlWord, counter: int) -> bool:
            sent = send_torque(torque, word, counter)
            self.busy = False
            return sent

        link.send_sync, link.send_torque = sync, torque  # type: ignore[method-assign]


class _Probe(Constant):
    """Records whether the loop's idle time is open while its controller steps."""

    def __init__(self) -> None:
        super().__init__(0.1)
        self.loop: ControlLoop | None = None
        self.open_in_step: list[bool] = []

    def _compute(self, x: np.ndarray, reference: float, info: object) -> float:
        assert self.loop is not None
        self.open_in_step.append(self.loop.idle.is_open())
        return super()._compute(x, reference, info)  # type: ignore[arg-type]


def test_the_paced_loop_opens_its_idle_time_between_cycles_only() -> None:
    async def main() -> tuple[list[bool], list[bool], int, bool, str | None]:
        async with responding(Responder) as (link, _):
            watched = _Watched(link)
            probe = _Probe()
            # Feedback a loaded host delivers late is a miss, and K misses in a row a safe stop,
            # which steps no controller: the watchdog is not under test, so it never trips here.
            settings = LoopSettings(period_s=0.002, watchdog_cycles=1_000)
            control = ControlLoop(link, probe, lambda t: 0.0, settings, 300)
            probe.loop = control
            turns: list[bool] = []  # per turn of the worker: was a cycle under way?
            done = asyncio.Event()

            async def worker() -> None:
                while control.cycle < 1:  # the startup probe's SYNCs are not cycles
                    await asyncio.sleep(0.001)
                while not done.is_set():
                    await control.idle.wait()
                    turns.append(watched.busy)
                    await asyncio.sleep(0)

            work = asyncio.create_task(worker())
            try:
                await control.run()
            finally:
                done.set()
                await work
        return (probe.open_in_step, turns, control.idle.starved, control.idle.is_open(),
                control.fault)

    open_in_step, turns, starved, open_after, fault = asyncio.run(main())
    # every cycle stepped, after the warm-up steps taken before the first (loop._warm_up)
    assert fault is None and len(open_in_step) == 300 + WARM_UP_STEPS and not any(open_in_step)
    # The worker had its turns, and none of them while a cycle was under way (the starved
    # ones excepted: none on an idle machine, but a loaded host takes whole milliseconds).
    assert len(turns) > 100 and sum(turns) <= starved, (sum(turns), starved)
    assert open_after  # released at the end
