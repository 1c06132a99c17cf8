"""`sdc-hil bench --loop`: the loop in real time against the emulator, timing only (cyclictest's
figures: wake-up lateness, feedback latency, compute, cycle total, deadline misses).

The emulator runs where site.py puts it (its own process on vcan0 or in a private network
namespace, else in this process, which the first line says), the plant on the wall clock and a
synchronous drive, as in the demo; 1 kHz and 2 kHz by default. The JSON has each rate's
figures with the host's load average and the real-time settings that took effect.
"""

from __future__ import annotations

import os
import resource
import time
from dataclasses import replace
from pathlib import Path
from typing import TextIO

from firmware_sim.emulator import Clock
from sdc_hil.bus.frames import bus_load, cycle_bits
from sdc_hil.bus.session import InProcess
from sdc_hil.bus.site import EmulatorSite
from sdc_hil.fileio import write_json_atomic
from sdc_hil.runtime.jitter import format_summary
from sdc_hil.runtime.loop import LoopSettings
from sdc_hil.schema.drive import Application, DriveTiming

from .bus_runner import BusRun, run_against_process, run_paced_in_process
from .reproduce import load_named

TARGET_MISS_RATIO = 1e-3  # deadline misses <= 0.1 %
RATES_HZ = (1000.0, 2000.0)


def _one_rate(rate: float, seconds: float, site: EmulatorSite) -> tuple[BusRun, float, float]:
    base = load_named("table2_group1", trials=None)
    s = replace(base, ts=1.0 / rate, drive=DriveTiming(Application.SYNCHRONOUS))
    settings = LoopSettings(period_s=s.ts, watchdog_cycles=10**9, feedback_budget=0.8,
                            summary_every_s=0)  # timing run: never stop on misses
    cycles = int(round(seconds * rate))
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    if isinstance(site.transport, InProcess):
        run = run_paced_in_process(s, "sdc_mpc", s.seed, settings=settings, cycles=cycles,
                                   clock=Clock.REALTIME)
    else:
        run = run_against_process(s, "sdc_mpc", s.seed, transport=site.transport,
                                  settings=settings, cycles=cycles, clock=Clock.REALTIME)
    wall = time.monotonic() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime + cpu1.ru_stime - cpu0.ru_stime) / wall
    return run, wall, cpu


def run_loop_bench(out: TextIO, site: EmulatorSite, realtime: str, seconds: float = 10.0,
                   rates: tuple[float, ...] = RATES_HZ,
                   json_path: Path | None = None) -> dict[str, object]:
    """Each rate for `seconds`; the report (also written to `json_path`)."""
    out.write(site.line + "\n")
    out.write(f"real time: {realtime}\n")
    runs: list[dict[str, object]] = []
    for rate in rates:
        load = os.getloadavg()
        run, wall, cpu = _one_rate(rate, seconds, site)
        j = run.loop.jitter
        ratio = float(j["deadline_miss_ratio"])  # type: ignore[arg-type]
        runs.append({"rate_hz": rate, "seconds": seconds, "wall_s": wall,
                     "load_average_before": list(load), "controller_cpu_cores": cpu,
                     "jitter": j, "rejects": run.loop.rejects,
                     "bus_load_1mbit": bus_load(rate), "target_met": ratio <= TARGET_MISS_RATIO})
        out.write(f"\nsdc_mpc at {rate:.0f} Hz for {seconds:g} s, synchronous drive, plant on the "
                  f"wall clock; load average before {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}\n")
        out.write(format_summary(j) + "\n")
        out.write(f"bus load: {cycle_bits()} bits per cycle (SYNC, 2 feedback, torque, load "
                  f"command; worst-case stuffing) = {100 * bus_load(rate):.1f} % of 1 Mbit/s\n")
        out.write(f"{'PASS' if ratio <= TARGET_MISS_RATIO else 'MISS'}  deadline misses <= "
                  f"{100 * TARGET_MISS_RATIO:g} % (measured {100 * ratio:.3f} %); the "
                  f"controller's process used {cpu:.2f} cores\n")
    report: dict[str, object] = {"emulator": site.where.value, "realtime": realtime,
                                 "target_miss_ratio": TARGET_MISS_RATIO, "runs": runs}
    if json_path is not None:
        write_json_atomic(json_path, report)
        out.write(f"wrote {json_path}\n")
    return report
