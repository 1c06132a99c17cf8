"""`sdc-hil demo`: the drive emulator and the controller loop, the Table 2 scenario at 1 kHz.

With a kernel vcan0 the emulator runs as its own process (`python -m firmware_sim`) and the two
talk SocketCAN; without one (this project's development VMs) the emulator runs in this process
on python-can's virtual bus, in its own thread, and the demo says so.

The loop is paced in real time by the timerfd either way. By default the emulator's plant steps
exactly one period per SYNC and its drive applies a torque on receipt, so the command of cycle
k acts over period k as in the paper. `--drive synchronous` latches it to the next SYNC (CiA 402
cyclic synchronous torque: one period of delay, which the controller then predicts with);
`--clock realtime` lets the plant follow the wall clock, so a late cycle moves the plant on
without a new command.

With --capture every CAN frame the controller sees and sends goes to an ASC or BLF file
(python-can's writers), which `sdc-hil replay` re-runs the controller on.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TextIO

from firmware_sim.emulator import Clock
from sdc_hil.bus.frames import bus_load
from sdc_hil.core.registry import SHORT
from sdc_hil.fileio import write_json_atomic
from sdc_hil.runtime.jitter import format_summary
from sdc_hil.runtime.loop import LoopSettings
from sdc_hil.schema.drive import Application
from sdc_hil.schema.scenario import Scenario

from .bus_runner import BusRun, run_against_process, run_paced_in_process
from .experiment import ControllerResult, fmt
from .metrics import compute
from .plots import plot_scenario

# 50 ms without feedback before the safe stop: a Python emulator sharing this machine stalls for
# 10-20 ms now and then; a rig drive answering in microseconds can use a K of a few cycles.
DEMO_WATCHDOG_CYCLES = 50


def vcan_available(channel: str = "vcan0") -> bool:
    return os.path.exists(f"/sys/class/net/{channel}")


def run_demo(s: Scenario, controller: str, seconds: float, out: TextIO,
             plot: Path | None, json_path: Path | None, force_virtual: bool = False,
             clock: Clock = Clock.LOCKSTEP, capture: Path | None = None) -> int:
    # Feedback until 0.8 of the period: in one process the virtual bus round trip alone takes
    # about half of it (docs/realtime.md, "What limits it"); the step fits in the rest.
    settings = LoopSettings(period_s=s.ts, watchdog_cycles=DEMO_WATCHDOG_CYCLES,
                            feedback_budget=0.8, summary_every_s=0)
    cycles = int(round(seconds / s.ts))
    if vcan_available() and not force_virtual:
        out.write("drive emulator: its own process on SocketCAN vcan0\n")
        run: BusRun = run_against_process(s, controller, s.seed, settings=settings,
                                          cycles=cycles, clock=clock, capture=capture)
    else:
        out.write("drive emulator: no vcan0 on this machine, so the emulator runs in this "
                  "process on python-can's virtual bus (its own thread)\n")
        run = run_paced_in_process(s, controller, s.seed, settings=settings, cycles=cycles,
                                   clock=clock, capture=capture)
    m = compute(s, run.trace)
    out.write(f"{s.name}: {s.description}\n")
    out.write(f"{SHORT.get(controller, controller)} paced in real time at {1 / s.ts:.0f} Hz for "
              f"{run.loop.cycles} cycles ({run.loop.cycles * s.ts:.1f} s); plant clock: "
              f"{clock.value}; drive: {_drive_text(s)}\n")
    keys = ("rmse", "mae", "mad", "msf", "settling_time", "max_violation", "steady_state_error")
    out.write("tracking (true plant): " + ", ".join(
        f"{k} {fmt(m[k], never='never')}" for k in keys) + "\n")
    out.write("loop timing (us):\n" + format_summary(run.loop.jitter) + "\n")
    out.write(f"rejected frames: {run.loop.rejects or 'none'}; bus load of this frame set at "
              f"{1 / s.ts:.0f} Hz on 1 Mbit/s: {100 * bus_load(1 / s.ts):.1f} %\n")
    out.write(f"emulator: {run.emulator_stats}\n")
    if run.loop.fault is not None:
        out.write(f"SAFE STOP at cycle {run.loop.fault_cycle}: {run.loop.fault}\n")
    if plot is not None:
        result = ControllerResult(controller, {}, [run.trace])
        out.write(f"wrote {plot_scenario(s, [result], plot)}\n")
    if json_path is not None:
        write_json_atomic(json_path, {"scenario": s.name, "controller": controller,
                                      "metrics": m, "jitter": run.loop.jitter,
                                      "rejects": run.loop.rejects, "fault": run.loop.fault})
        out.write(f"wrote {json_path}\n")
    if capture is not None:
        out.write(f"wrote {capture} (replay: sdc-hil replay {capture} --scenario {s.name} "
                  f"--controller {controller})\n")
    return 3 if run.loop.fault is not None else 0


def _drive_text(s: Scenario) -> str:
    d = s.drive
    if d.application is Application.SYNCHRONOUS:
        return "synchronous (a torque acts from the next SYNC)"
    return f"on receipt (lockstep: {d.latency_s * 1e3:g} ms into the period)"
