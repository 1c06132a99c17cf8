"""A scenario's closed loop over a CAN bus: the control loop against the drive emulator.

In process, over python-can's `virtual` interface (both ends in one event loop), or with the
emulator as its own process over SocketCAN (vcan0) or udp_multicast in a private network
namespace (sdc_hil/bus/site.py chooses). The true plant states come from the
emulator's trace, one per SYNC, so the metrics are those of the no-bus runner: in lockstep the
two agree up to the frames' quantization (tests/test_bus_runner.py states the tolerance).

Each run function takes ``capture``: an .asc or .blf path for every frame the controller's
link saw and sent (sdc_hil/capture.py), closed however the run ends.
"""

from __future__ import annotations

import asyncio
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from firmware_sim.emulator import Clock
from firmware_sim.faults import FaultInjection
from firmware_sim.trace import RigTrace
from sdc_hil.bus.emulated import (
    LOCKSTEP_WATCHDOG_S,
    EmulatedDrive,
    Placement,
    ProcessTransport,
    emulator_process,
    rig_of,
)
from sdc_hil.bus.session import DriveSession, InProcess
from sdc_hil.core.controller import Controller
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import BusError
from sdc_hil.runtime.foreground import run_in_foreground
from sdc_hil.runtime.loop import ControlLoop, LoopResult, LoopSettings
from sdc_hil.schema.scenario import Scenario

from .runner import Trace


@dataclass(frozen=True)
class BusRun:
    loop: LoopResult
    rig: RigTrace
    trace: Trace  # in the no-bus runner's form, for metrics and plots
    emulator_stats: str


def _trace(name: str, seed: int, loop: LoopResult, rig: RigTrace, failures: int,
           slack_steps: int) -> Trace:
    n = min(loop.cycles, len(rig))
    rec = loop.record
    # On the plant's clock: the rig's state at each SYNC, where the load profile's times are.
    return Trace(
        controller=name, seed=seed, t=rig.t[:n], reference=rec.reference[:n], x=rig.x[:n],
        u=rig.u[:n], d_hat=np.zeros((n, 2)), slack=np.zeros(n), margin=np.zeros(n),
        step_time=np.nan_to_num(rec.compute_us[:n]) * 1e-6, solver_failures=failures,
        slack_steps=slack_steps,
    )


def _bus_run(name: str, seed: int, loop: LoopResult, rig: RigTrace, ctrl: Controller,
             emulator_stats: str) -> BusRun:
    c = ctrl.counters
    return BusRun(loop, rig, _trace(name, seed, loop, rig, c.solver_failures, c.slack_steps),
                  emulator_stats)


async def _in_process(s: Scenario, name: str, seed: int, drive: EmulatedDrive,
                      settings: LoopSettings, cycles: int, capture: Path | None) -> BusRun:
    # The controller first: an emulator's fault times (silent_after) count from its start.
    ctrl = scenario_controller(s, name)
    session = DriveSession(InProcess(), drive.rig.ids, emulate=drive, capture=capture)
    async with session:
        result = await run_in_foreground(
            ControlLoop(session.link, ctrl, lambda t: float(s.reference(t)), settings, cycles,
                        plant_waits=drive.clock is Clock.LOCKSTEP))
    assert session.emulated is not None
    if session.emulated.error is not None:
        raise BusError(f"the in-process drive emulator failed: {session.emulated.error}")
    emulator = session.emulated.emulator
    return _bus_run(name, seed, result, emulator.trace(), ctrl, str(emulator.stats))


def run_paced_in_process(s: Scenario, name: str, seed: int, *, settings: LoopSettings,
                         cycles: int, clock: Clock = Clock.REALTIME,
                         faults: FaultInjection | None = None,
                         capture: Path | None = None) -> BusRun:
    """The loop paced in real time over the virtual bus, the emulator in its own thread
    (demo, bench --loop); its plant follows the wall clock or steps once per SYNC."""
    drive = EmulatedDrive(rig_of(s, seed), Clock(clock), faults, Placement.THREAD)
    return asyncio.run(_in_process(s, name, seed, drive, settings, cycles, capture))


def run_on_bus(s: Scenario, name: str, seed: int, *, clock: Clock = Clock.LOCKSTEP,
               settings: LoopSettings | None = None, faults: FaultInjection | None = None,
               cycles: int | None = None, capture: Path | None = None) -> BusRun:
    """In process over the virtual bus, the emulator a task on the loop's event loop;
    lockstep unpaced, realtime paced at Ts."""
    if settings is None:
        settings = LoopSettings(period_s=s.ts, lockstep=clock is not Clock.REALTIME)
    rig = rig_of(s, seed)
    if clock is Clock.LOCKSTEP:
        rig = replace(rig, drive=replace(rig.drive, watchdog_s=LOCKSTEP_WATCHDOG_S))
    drive = EmulatedDrive(rig, Clock(clock), faults, Placement.TASK)
    return asyncio.run(_in_process(s, name, seed, drive, settings, cycles or s.steps, capture))


# --- the emulator as its own process ----------------------------------------------------------


async def _run_against_process(s: Scenario, name: str, seed: int, transport: ProcessTransport,
                               clock: Clock, settings: LoopSettings, cycles: int,
                               ready_timeout_s: float, extra: list[str] | None,
                               capture: Path | None) -> BusRun:
    rig = rig_of(s, seed)
    with tempfile.TemporaryDirectory(prefix="sdc-hil-") as tmp:
        trace = Path(tmp) / "trace.npz"
        async with emulator_process(EmulatedDrive(rig, clock), transport, trace,
                                    ready_timeout_s, extra) as emu:
            ctrl = scenario_controller(s, name)
            async with DriveSession(transport, rig.ids, capture=capture) as session:
                result = await run_in_foreground(ControlLoop(
                    session.link, ctrl, lambda t: float(s.reference(t)), settings, cycles,
                    plant_waits=clock is Clock.LOCKSTEP))
        code = emu.proc.returncode
        if not trace.exists():
            raise BusError(f"the drive emulator left no trace (exit code {code})")
        rig_trace = RigTrace.from_file(trace)
    return _bus_run(name, seed, result, rig_trace, ctrl, f"emulator exit code {code}")


def run_against_process(s: Scenario, name: str, seed: int, *,
                        transport: ProcessTransport,
                        clock: Clock = Clock.REALTIME, settings: LoopSettings | None = None,
                        cycles: int | None = None, ready_timeout_s: float = 60.0,
                        extra: list[str] | None = None, capture: Path | None = None) -> BusRun:
    """The emulator as `python -m firmware_sim` on `transport` (vcan0, or a Multicast inside
    the private network namespace site.py entered)."""
    if settings is None:
        settings = LoopSettings(period_s=s.ts, lockstep=clock is not Clock.REALTIME)
    return asyncio.run(_run_against_process(s, name, seed, transport, Clock(clock), settings,
                                            cycles or s.steps, ready_timeout_s, extra,
                                            capture))
