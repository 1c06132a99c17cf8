"""The controller's end of the bus, the timerfd and the loop, over python-can's virtual bus.

A minimal responder stands in for the drive here; the real emulator is tested in
test_emulator.py and end to end in test_bus_runner.py.
"""

from __future__ import annotations

import asyncio
import time

import can
import numpy as np
import pytest

from sdc_hil.bus.frames import (
    ControlWord,
    FaultCode,
    StatusBits,
    Sync,
    TorqueCommand,
    decode_message,
    encode_feedback_pos,
    encode_feedback_vel,
)
from sdc_hil.core.controller import Controller, StepInfo
from sdc_hil.runtime.jitter import JitterLog, format_summary
from sdc_hil.runtime.loop import ControlLoop, LoopSettings
from sdc_hil.runtime.timer import PeriodicTimer
from tests.harness import IDS, responding

pytestmark = pytest.mark.timeout(60)


class Responder:
    """Answers each SYNC with a feedback pair until `silent_after` SYNCs; records commands."""

    def __init__(self, bus: can.BusABC, silent_after: int | None = None,
                 status: StatusBits = StatusBits.ENABLED, bad_every: int = 0) -> None:
        self.bus, self.silent_after = bus, silent_after
        self.status, self.bad_every = status, bad_every
        self.syncs = 0
        self.commands: list[TorqueCommand] = []

    def on_message(self, msg: can.Message) -> None:
        frame = decode_message(msg, IDS)
        if isinstance(frame, TorqueCommand):
            self.commands.append(frame)
            return
        if not isinstance(frame, Sync):
            return
        self.syncs += 1
        if self.silent_after is not None and self.syncs > self.silent_after:
            return
        if self.bad_every and self.syncs % self.bad_every == 0:
            self.bus.send(can.Message(arbitration_id=IDS.feedback_pos, data=b"\x00" * 5,
                                      is_extended_id=False))  # wrong DLC
            self.bus.send(can.Message(arbitration_id=0x5AB, data=b"\x01", is_extended_id=False))
        fault = FaultCode.WATCHDOG_TIMEOUT if self.status & StatusBits.FAULT else FaultCode.NONE
        self.bus.send(can.Message(arbitration_id=IDS.feedback_pos,
                                  data=encode_feedback_pos(0.1, 0.05), is_extended_id=False))
        self.bus.send(can.Message(arbitration_id=IDS.feedback_vel,
                                  data=encode_feedback_vel(0.0, 0.0, self.status, fault,
                                                           frame.counter),
                                  is_extended_id=False))


class Constant(Controller):
    """A controller that returns a fixed torque (the loop, not control, is under test)."""

    def __init__(self, torque: float = 0.5) -> None:
        super().__init__("constant")
        self.torque = torque
        self.seen: list[np.ndarray] = []

    def _compute(self, x: np.ndarray, reference: float, info: StepInfo) -> float:
        self.seen.append(x.copy())
        return self.torque


class Exploding(Controller):
    def __init__(self) -> None:
        super().__init__("exploding")

    def step(self, measurement: np.ndarray, reference: float) -> float:
        raise RuntimeError("boom")


async def run_loop(controller: Controller, responder_kwargs: dict, cycles: int,
                   settings: LoopSettings) -> tuple[object, Responder]:
    async with responding(lambda bus: Responder(bus, **responder_kwargs)) as (link, responder):
        result = await ControlLoop(link, controller, lambda t: 0.0, settings, cycles).run()
    return result, responder


def test_timer_counts_expirations_after_an_overrun() -> None:
    async def main() -> tuple[int, int, int]:
        with PeriodicTimer(1_000_000) as timer:
            start = timer.start()
            first = await timer.wait()
            time.sleep(0.0105)  # block the event loop for ten periods
            after = await timer.wait()
            passed = (time.monotonic_ns() - start) // timer.period_ns + 1  # deadlines so far
            return first, after, passed

    first, after, passed = asyncio.run(main())
    assert after >= 10  # every period slept through is counted, none is queued
    assert passed - 1 <= first + after <= passed  # the count is the clock's, not a guess


def test_lockstep_loop_runs_every_cycle_and_disables_at_the_end() -> None:
    ctrl = Constant(0.5)
    result, resp = asyncio.run(run_loop(ctrl, {}, 50, LoopSettings(period_s=1e-3, lockstep=True)))
    assert result.cycles == 50 and result.fault is None
    assert len(ctrl.seen) == 50
    np.testing.assert_allclose(ctrl.seen[0], [0.1, 0.0, 0.05, 0.0], atol=5e-5)  # one count
    enables = [c for c in resp.commands if c.control_word is ControlWord.ENABLE]
    assert len(enables) == 50 and all(abs(c.torque - 0.5) < 1e-3 for c in enables)
    assert resp.commands[-1].control_word is ControlWord.DISABLE
    assert resp.commands[-1].torque == 0.0


@pytest.mark.parametrize("k", [3, 10])
def test_silent_drive_gives_safe_stop_within_k_plus_one_cycles(k: int) -> None:
    settings = LoopSettings(period_s=2e-3, watchdog_cycles=k)
    result, resp = asyncio.run(run_loop(Constant(), {"silent_after": 20}, 20 + k + 10, settings))
    assert result.fault is not None and "no valid feedback" in result.fault
    assert result.fault_cycle is not None and result.fault_cycle - 20 <= k + 1
    after = [c for c in resp.commands if c.counter > 20 + k + 1 and c.counter < 200]
    assert after and all(c.control_word is ControlWord.DISABLE and c.torque == 0 for c in after)


def test_drive_fault_status_stops_the_loop() -> None:
    result, resp = asyncio.run(run_loop(
        Constant(), {"status": StatusBits.FAULT | StatusBits.WATCHDOG_TRIPPED}, 10,
        LoopSettings(period_s=1e-3, lockstep=True)))
    # One fault, one name: the cause says what status says (FaultCode's name).
    assert result.fault == "drive fault WATCHDOG_TIMEOUT"
    assert all(c.control_word is ControlWord.DISABLE for c in resp.commands)


def test_malformed_and_unknown_frames_are_counted_and_ignored() -> None:
    ctrl = Constant()
    result, _ = asyncio.run(run_loop(ctrl, {"bad_every": 5}, 40,
                                     LoopSettings(period_s=1e-3, lockstep=True)))
    assert result.fault is None and len(ctrl.seen) == 40
    assert sum(result.rejects.values()) >= 16  # 8 bad cycles x (wrong DLC + unknown id)


def test_a_step_that_raises_gives_safe_stop_not_a_dead_loop() -> None:
    result, resp = asyncio.run(run_loop(Exploding(), {}, 10,
                                        LoopSettings(period_s=1e-3, lockstep=True)))
    assert result.cycles == 10
    assert result.fault is not None and "controller error" in result.fault
    assert all(c.control_word is ControlWord.DISABLE for c in resp.commands)


def test_jitter_summary_counts_deadline_misses_and_histogram() -> None:
    j = JitterLog(capacity=100, period_us=1000.0, histogram_us=1000)
    for i in range(100):
        j.record(10.0, 200.0, 50.0, 1500.0 if i % 10 == 0 else 300.0)
    j.skipped_periods = 2
    s = j.summary()
    assert s["deadline_misses"] == 12
    total = s["cycle_total"]
    assert isinstance(total, dict)
    assert total["overflow"] == 10 and total["histogram_us"]["300"] == 90
    assert total["max"] == 1500.0 and total["p50"] == 300.0
    assert "deadline misses 12" in format_summary(s)
