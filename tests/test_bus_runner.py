"""Acceptance of the CAN link, in process over python-can's virtual bus.

The code on the bus is the code that was measured: lockstep bus runs reproduce the no-bus
runner's metrics; faults (silent emulator, dead controller, dropped and malformed frames) end
in the documented safe states. The same closed loop across processes over a kernel vcan0 is in
tests/socketcan/.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal

import numpy as np
import pytest

from firmware_sim.emulator import Emulator
from firmware_sim.faults import FaultInjection
from sdc_hil.bus.emulated import rig_of
from sdc_hil.bus.frames import ControlWord, FaultCode, decode_message
from sdc_hil.core.registry import scenario_controller
from sdc_hil.experiments import bus_runner
from sdc_hil.experiments.bus_runner import run_on_bus
from sdc_hil.experiments.metrics import compute
from sdc_hil.experiments.replay import read_messages
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.experiments.runner import run
from sdc_hil.runtime.foreground import Interrupted
from sdc_hil.runtime.loop import ControlLoop, LoopSettings
from tests.harness import emulated

pytestmark = pytest.mark.timeout(240)

# Lockstep over the bus differs from the no-bus run only by the frames' quantization (torque
# 1 mN m, velocity 0.01 rad/s, position one count): tracking metrics agree to 2 %, peak speeds
# (a single sample) to 10 %, times to one sample. Observed margins: docs/testing.md.
REL_TRACKING = 0.02
REL_PEAK_SPEED = 0.10


@pytest.mark.slow
@pytest.mark.parametrize("name", ["table1_limit_0.50", "table2_group1"])
def test_lockstep_bus_run_reproduces_the_no_bus_metrics(name: str) -> None:
    s = dataclasses.replace(load_named(name, trials=None), trials=1)
    bus = compute(s, run_on_bus(s, "sdc_mpc", s.seed).trace)
    ref = compute(s, run(s, "sdc_mpc", s.seed))
    for key in ("rmse", "mae", "iae", "mad"):
        if ref[key] is not None:
            assert bus[key] == pytest.approx(ref[key], rel=REL_TRACKING), key
    for key in ("mvf", "msf"):
        if ref[key] is not None:
            assert bus[key] == pytest.approx(ref[key], rel=REL_PEAK_SPEED), key
    if ref["settling_time"] is not None:
        assert bus["settling_time"] == pytest.approx(ref["settling_time"], abs=2 * s.ts)
    assert bus["max_violation"] <= 1e-3 and bus["solver_failures"] == 0
    assert bus["steady_state_error"] == pytest.approx(ref["steady_state_error"], abs=1e-4)


def test_silent_emulator_gives_safe_stop_within_k_plus_one_cycles() -> None:
    # Lockstep, each feedback awaited up to 0.1 s, above a loaded host's stalls: the watchdog
    # logic is under test, counted in SYNCs, not the rate the host holds (`bench --loop`).
    s = load_named("table2_group1", trials=None)
    k = 10
    settings = LoopSettings(period_s=s.ts, lockstep=True, lockstep_timeout_s=0.1,
                            watchdog_cycles=k)
    b = run_on_bus(s, "sdc_mpc", s.seed, settings=settings,
                   faults=FaultInjection(silent_after_syncs=300), cycles=1500)
    loop = b.loop
    assert loop.fault is not None and "no valid feedback" in loop.fault
    last_valid = int(np.nonzero(loop.record.valid)[0][-1])
    assert loop.fault_cycle is not None
    assert loop.fault_cycle - last_valid <= k + 1
    assert last_valid == 299  # it ran normally until the emulator fell silent: 300 SYNCs answered
    assert loop.cycles == 1500  # the loop ran on in safe stop, it did not die
    assert np.all(loop.record.u[loop.fault_cycle:] == 0.0)


def test_dead_controller_trips_the_drive_watchdog_and_latches() -> None:
    """The controller's task dies mid-motion; the drive zeroes the torque within its watchdog."""
    s = load_named("table2_group1", trials=None)
    rig = rig_of(s, s.seed)

    async def main() -> tuple[Emulator, float, float]:
        async with emulated(rig) as session:  # lockstep
            assert session.emulated is not None
            emulator, link = session.emulated.emulator, session.link
            loop = ControlLoop(link, scenario_controller(s, "sdc_mpc"),
                               lambda t: float(s.reference(t)),
                               LoopSettings(period_s=s.ts, lockstep=True), cycles=100_000)
            task = asyncio.create_task(loop.run())
            while emulator.plant.time < 0.5:  # the reference is moving the joint by then
                await asyncio.sleep(0.01)
            assert loop.fault is None and emulator.drive.applied_torque != 0.0
            task.cancel()  # like SIGKILL for the drive: no more commands, not even a DISABLE
            link.notifier.stop()
            link.bus.shutdown()
            died = asyncio.get_running_loop().time()
            while emulator.drive.fault_code is FaultCode.NONE:
                await asyncio.sleep(0.001)
            tripped = asyncio.get_running_loop().time()
            await asyncio.sleep(0.2)
        return emulator, died, tripped

    emulator, died, tripped = asyncio.run(main())
    watchdog = rig.drive.watchdog_s
    assert emulator.drive.fault_code is FaultCode.WATCHDOG_TIMEOUT  # still latched 0.2 s later
    assert emulator.drive.applied_torque == 0.0
    assert tripped - died <= watchdog + 0.02  # one emulator tick of margin


@pytest.mark.slow
def test_dropped_feedback_is_counted_and_sdc_mpc_still_holds_the_limit() -> None:
    s = dataclasses.replace(load_named("table1_limit_0.50", trials=None), trials=1)
    # A lost frame is known lost only when the wait for it ends: 0.1 s, above the scheduler
    # stalls of a loaded host (up to ~70 ms seen), so only the drops count as misses, not the
    # host's speed (with 5 ms, a loaded host added misses and crossed the limit). About half
    # of the misses wait it out (a lost FEEDBACK_VEL; a lost FEEDBACK_POS is known at once).
    # K = 50: the host watchdog is tested above.
    settings = LoopSettings(period_s=s.ts, lockstep=True, lockstep_timeout_s=0.1,
                            watchdog_cycles=50)
    b = run_on_bus(s, "sdc_mpc", s.seed, settings=settings, faults=FaultInjection(drop=0.05))
    loop = b.loop
    assert loop.fault is None and loop.cycles == s.steps
    misses = loop.jitter["feedback_misses"]
    assert isinstance(misses, int)
    # Each of the two frames is lost with p = 0.05: a cycle misses with p ~ 0.0975.
    assert 0.07 * s.steps < misses < 0.13 * s.steps
    m = compute(s, b.trace)
    assert m["max_violation"] <= 1e-3
    assert m["rmse"] < 0.02  # still tracking (MPC without CBF: 0.021 with no drops at all)


def test_malformed_and_unknown_frames_are_counted_and_ignored() -> None:
    s = load_named("table2_group1", trials=None)
    settings = LoopSettings(period_s=s.ts, lockstep=True)
    b = run_on_bus(s, "sdc_mpc", s.seed, settings=settings,
                   faults=FaultInjection(malformed=0.2), cycles=500)
    loop = b.loop
    assert loop.fault is None and loop.cycles == 500
    assert sum(loop.rejects.values()) >= 2 * 0.1 * 500  # two junk frames per junk cycle
    assert not np.isnan(loop.record.x[: loop.cycles]).any()  # none reached the controller
    assert loop.jitter["feedback_misses"] == 0


def test_ctrl_c_stops_the_loop_with_the_fade_and_is_never_lost(
        tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGINT is a stop event read every cycle, not a cancellation of the loop's task (which
    Python 3.11's asyncio.timeout swallowed in about one demo in five). Sent from inside the
    controller's step, as a real Ctrl-C mostly lands: while the loop's code runs."""
    s = load_named("table2_group1", trials=None)
    ctrl = scenario_controller(s, "sdc_mpc")
    step, steps = ctrl.step, []

    def step_then_interrupt(x, reference):
        steps.append(reference)
        if len(steps) == 2000:  # holding the 6.66 N m load of t = 1.6 s
            os.kill(os.getpid(), signal.SIGINT)
        return step(x, reference)

    monkeypatch.setattr(ctrl, "step", step_then_interrupt)
    monkeypatch.setattr(bus_runner, "scenario_controller", lambda *_: ctrl)
    capture = tmp_path / "stopped.blf"
    settings = LoopSettings(period_s=s.ts, lockstep=True, stop_ramp_s=0.05)
    with pytest.raises(Interrupted, match="torque faded to zero"):
        run_on_bus(s, "sdc_mpc", s.seed, settings=settings, capture=capture)
    assert 2000 + 45 <= len(steps) <= 2000 + 55  # the 50 ms fade, then the end (not 4000)
    ids = rig_of(s, s.seed).ids
    sent = [decode_message(m, ids) for m in read_messages(capture)
            if m.arbitration_id == ids.torque_cmd]
    assert sent[-1].control_word is ControlWord.DISABLE and sent[-1].torque == 0.0
    enabled = [f.torque for f in sent if f.control_word is ControlWord.ENABLE]
    assert abs(enabled[-50]) > 5.0 and abs(enabled[-1]) < 0.2  # the fade to zero
