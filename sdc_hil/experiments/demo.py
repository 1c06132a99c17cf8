"""`sdc-hil demo`: the drive emulator and the controller loop, the Table 2 scenario at 1 kHz.

The emulator runs as its own process where the host allows (sdc_hil/bus/site.py: vcan0,
else a private network namespace as root), else in this process; the first line says which.

By default the drive is synchronous (CiA 402 cyclic synchronous torque: the command answering
SYNC k acts from SYNC k+1, one period of delay the controller predicts with) and the plant
follows the wall clock, as on a rig: a late cycle moves the plant on without a new command.
`--clock lockstep` steps the plant exactly one period per SYNC; `--drive on_receipt` applies a
torque when it arrives (with lockstep, `--latency-s` into the period).

With --capture every CAN frame the controller sees and sends goes to an ASC or BLF file
(python-can's writers), which `sdc-hil replay` re-runs the controller on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from firmware_sim.emulator import Clock
from sdc_hil.bus.frames import bus_load
from sdc_hil.bus.session import InProcess
from sdc_hil.bus.site import EmulatorSite
from sdc_hil.core.registry import SHORT
from sdc_hil.fileio import write_json_atomic
from sdc_hil.runtime.jitter import format_summary
from sdc_hil.runtime.loop import LoopSettings
from sdc_hil.schema.drive import Application
from sdc_hil.schema.load import LoadKind
from sdc_hil.schema.scenario import Scenario

from .bus_runner import BusRun, run_against_process, run_paced_in_process
from .experiment import ControllerResult, fmt
from .metrics import compute
from .plots import plot_scenario

# 50 ms without feedback before the safe stop: a Python emulator sharing this machine stalls for
# 10-20 ms now and then; a rig drive answering in microseconds can use a K of a few cycles.
DEMO_WATCHDOG_CYCLES = 50


MISS_TARGET = 1e-3  # of the periods elapsed
VIOLATION_TARGET = 1e-3  # rad
EXIT_SAFE_STOP = 3
EXIT_LIMIT_CROSSED = 4
TRACKING = (("rmse", 1e3, " mrad"), ("mae", 1e3, " mrad"), ("mad", 1e3, " mrad"),
            ("msf", 1.0, " rad/s"), ("settling_time", 1.0, " s"),
            ("max_violation", 1e3, " mrad"), ("steady_state_error", 1e3, " mrad"))


def run_demo(s: Scenario, controller: str, seconds: float, out: TextIO,
             plot: Path | None, json_path: Path | None, site: EmulatorSite,
             realtime: str = "none", clock: Clock = Clock.REALTIME, capture: Path | None = None,
             watchdog_cycles: int = DEMO_WATCHDOG_CYCLES, note: str | None = None) -> int:
    """`note`: a line for the operator after the first two (what the emulator and the host
    run on)."""
    # Feedback until 0.8 of the period: in one process the virtual bus round trip alone takes
    # about half of it (docs/realtime.md, "What limits it"); the step fits in the rest.
    settings = LoopSettings(period_s=s.ts, watchdog_cycles=watchdog_cycles,
                            feedback_budget=0.8, summary_every_s=0)
    cycles = int(round(seconds / s.ts))
    out.write(site.line + "\n")
    out.write(f"real time: {realtime}\n")
    if note is not None:
        out.write(note + "\n")
    out.flush()
    if not isinstance(site.transport, InProcess):
        run: BusRun = run_against_process(s, controller, s.seed, transport=site.transport,
                                          settings=settings, cycles=cycles, clock=clock,
                                          capture=capture)
    else:
        run = run_paced_in_process(s, controller, s.seed, settings=settings, cycles=cycles,
                                   clock=clock, capture=capture)
    m = compute(s, run.trace)
    out.write(f"{s.name}: {s.description}\n")
    out.write(f"{SHORT.get(controller, controller)} paced in real time at {1 / s.ts:.0f} Hz for "
              f"{run.loop.cycles} cycles ({run.loop.cycles * s.ts:.1f} s); plant clock: "
              f"{clock.value}; drive: {_drive_text(s)}\n")
    out.write("tracking (true plant): " + ", ".join(
        f"{k} {fmt(m[k], scale)}{unit}" if m[k] is not None
        else f"{k} {'never' if k == 'settling_time' else '-'}" for k, scale, unit in TRACKING)
        + "\n")
    out.write("loop timing (us):\n" + format_summary(run.loop.jitter) + "\n")
    out.write(f"rejected frames: {run.loop.rejects or 'none'}; bus load of this frame set at "
              f"{1 / s.ts:.0f} Hz on 1 Mbit/s: {100 * bus_load(1 / s.ts):.1f} %\n")
    out.write(f"emulator: {run.emulator_stats}\n")
    if run.loop.fault is not None:
        out.write(f"SAFE STOP at cycle {run.loop.fault_cycle}: {run.loop.fault}\n")
    if plot is not None:
        result = ControllerResult(controller, {}, [run.trace])
        n = len(run.trace.t)
        loop_t = run.loop.record.t[:n]
        skipped = run.trace.t[1:][np.diff(loop_t) > 1.5 * s.ts]  # a period the loop did not run
        out.write(f"wrote {plot_scenario(s, [result], plot, skipped=skipped)}\n")
    if json_path is not None:
        write_json_atomic(json_path, {"scenario": s.name, "controller": controller,
                                      "emulator": site.where.value,
                                      "realtime": realtime, "period_s": s.ts,
                                      "metrics": m, "jitter": run.loop.jitter,
                                      "rejects": run.loop.rejects, "fault": run.loop.fault})
        out.write(f"wrote {json_path}\n")
    if capture is not None:
        drive = (f" --drive {s.drive.application.value}"
                 + (f" --latency-s {s.drive.latency_s:g}" if s.drive.latency_s else ""))
        out.write(f"wrote {capture} (replay: sdc-hil replay {capture} --scenario {s.name} "
                  f"--controller {controller}{drive})\n")
    verdicts = judge(s, m, run.loop.jitter, run.loop.fault, float(run.trace.t[-1]))
    for v in verdicts:
        out.write(f"{'PASS' if v.passed else 'FAIL'}  {v.text}\n")
    if run.loop.fault is not None:
        return EXIT_SAFE_STOP
    if not verdicts[1].passed:
        return EXIT_LIMIT_CROSSED
    return 0


@dataclass(frozen=True)
class Verdict:
    passed: bool
    text: str


def judge(s: Scenario, m: dict[str, float | None], jitter: dict[str, object],
          fault: str | None, plant_end: float) -> list[Verdict]:
    """The run against the targets: deadline misses, the limit, settling, no safe stop."""
    ratio = float(jitter["deadline_miss_ratio"])  # type: ignore[arg-type]
    periods = int(jitter["cycles"]) + int(jitter["skipped_periods"])  # type: ignore[call-overload]
    violation = float(m["max_violation"] or 0.0)
    out = [Verdict(ratio <= MISS_TARGET,
                   f"deadline misses {100 * ratio:.3f} % of {periods} periods (target "
                   f"<= {100 * MISS_TARGET:g} %)"),
           Verdict(violation <= VIOLATION_TARGET,
                   f"max violation {violation * 1e3:.3f} mrad (target <= "
                   f"{VIOLATION_TARGET * 1e3:g} mrad)")]
    if s.disturbance.kind is not LoadKind.NONE and s.disturbance.time < plant_end:
        st = m["settling_time"]
        out.append(Verdict(st is not None, f"settled {st:.3f} s after the load step"
                           if st is not None else "never settled after the load step"))
    else:
        out.append(Verdict(True, "settled: no load step in this run"))
    out.append(Verdict(fault is None, "no safe stop" if fault is None
                       else f"safe stop: {fault}"))
    return out


def _drive_text(s: Scenario) -> str:
    d = s.drive
    if d.application is Application.SYNCHRONOUS:
        return "synchronous (a torque acts from the next SYNC)"
    return f"on receipt (lockstep: {d.latency_s * 1e3:g} ms into the period)"
