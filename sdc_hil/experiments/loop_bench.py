"""`sdc-hil bench --loop`: the loop in real time against the emulator, timing only (cyclictest's
figures: wake-up lateness, feedback latency, compute, cycle total, deadline misses).

The emulator runs where site.py puts it (its own process on vcan0 or in a private network
namespace, else in this process, which the first line says), the plant on the wall clock and a
synchronous drive, as in the demo; 1 kHz and 2 kHz by default. Beside each rate, the same
controller's step off the loop: as `sdc-hil bench` times it (hot, back to back) and paced at
the rate with the thread asleep in between, which is what a sleeping loop's compute can reach
on the host. The JSON has each rate's figures with the host's load average and the real-time
settings that took effect.
"""

from __future__ import annotations

import math
import os
import resource
import time
from dataclasses import replace
from pathlib import Path
from typing import TextIO

import numpy as np

from firmware_sim.emulator import Clock
from sdc_hil.bus.frames import bus_load, cycle_bits
from sdc_hil.bus.session import InProcess
from sdc_hil.bus.site import EmulatorSite
from sdc_hil.fileio import write_json_atomic
from sdc_hil.runtime.jitter import format_summary
from sdc_hil.runtime.loop import LoopSettings
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.scenario import Scenario

from .bench import PASSES, pinned, record_loop, record_passes
from .bus_runner import BusRun, run_against_process, run_paced_in_process
from .reproduce import load_named

TARGET_MISS_RATIO = 1e-3  # deadline misses <= 0.1 %
TARGET_COMPUTE_RATIO = 1.5  # the loop's compute p50 over `sdc-hil bench`'s step p50
RATES_HZ = (1000.0, 2000.0)
BENCH_WARMUP, BENCH_STEPS = 200, 2000  # as `sdc-hil bench`


def _scenario(rate: float) -> Scenario:
    base = load_named("table2_group1", trials=None)
    return replace(base, ts=1.0 / rate, drive=DriveTiming(Application.SYNCHRONOUS))


def _step_off_the_loop(s: Scenario, steps: int) -> tuple[float, float]:
    """The same controller's step p50 (us) without bus or emulator: as `sdc-hil bench` times
    it (per-step best of its passes, back to back), and paced at the loop's rate."""
    with pinned(True):
        _, best, _ = record_passes(s, BENCH_WARMUP, steps, PASSES)
        paced = record_loop(s, BENCH_WARMUP, steps, pace_s=s.ts).step_ns
    return float(np.percentile(best, 50)) / 1e3, float(np.percentile(paced, 50)) / 1e3


def _one_rate(s: Scenario, seconds: float, site: EmulatorSite) -> tuple[BusRun, float, float]:
    settings = LoopSettings(period_s=s.ts, watchdog_cycles=10**9, feedback_budget=0.8,
                            summary_every_s=0)  # timing run: never stop on misses
    cycles = int(round(seconds / s.ts))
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
                   json_path: Path | None = None,
                   bench_steps: int = BENCH_STEPS) -> dict[str, object]:
    """Each rate for `seconds`, and `bench_steps` steps off the loop; the report (also
    written to `json_path`)."""
    out.write(site.line + "\n")
    out.write(f"real time: {realtime}\n")
    runs: list[dict[str, object]] = []
    for rate in rates:
        load = os.getloadavg()
        s = _scenario(rate)
        run, wall, cpu = _one_rate(s, seconds, site)
        j = run.loop.jitter
        ratio = float(j["deadline_miss_ratio"])  # type: ignore[arg-type]
        hot, paced = _step_off_the_loop(s, bench_steps)
        compute = j["compute"]["p50"] if j["compute"] else math.nan  # type: ignore[index]
        runs.append({"rate_hz": rate, "seconds": seconds, "wall_s": wall,
                     "load_average_before": list(load), "controller_cpu_cores": cpu,
                     "jitter": j, "rejects": run.loop.rejects,
                     "bus_load_1mbit": bus_load(rate), "target_met": ratio <= TARGET_MISS_RATIO,
                     "bench_step_p50_us": hot, "paced_step_p50_us": paced,
                     "compute_over_bench": compute / hot,
                     "compute_target_met": compute / hot <= TARGET_COMPUTE_RATIO})
        out.write(f"\nsdc_mpc at {rate:.0f} Hz for {seconds:g} s, synchronous drive, plant on the "
                  f"wall clock; load average before {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}\n")
        out.write(format_summary(j) + "\n")
        out.write(f"bus load: {cycle_bits()} bits per cycle (SYNC, 2 feedback, torque, load "
                  f"command; worst-case stuffing) = {100 * bus_load(rate):.1f} % of 1 Mbit/s\n")
        out.write(f"{'PASS' if ratio <= TARGET_MISS_RATIO else 'MISS'}  deadline misses <= "
                  f"{100 * TARGET_MISS_RATIO:g} % (measured {100 * ratio:.3f} %); the "
                  f"controller's process used {cpu:.2f} cores\n")
        out.write(f"the same step off the loop: {hot:.1f} us as `sdc-hil bench` times it (best "
                  f"of {PASSES} passes back to back), {paced:.1f} us paced at {rate:.0f} Hz with "
                  f"the thread asleep between steps (no bus, no emulator)\n")
        out.write(f"{'PASS' if compute / hot <= TARGET_COMPUTE_RATIO else 'MISS'}  compute p50 "
                  f"<= {TARGET_COMPUTE_RATIO:g}x the bench's step p50 (measured {compute:.1f} us "
                  f"= {compute / hot:.2f}x)\n")
    report: dict[str, object] = {"emulator": site.where.value, "realtime": realtime,
                                 "target_miss_ratio": TARGET_MISS_RATIO, "runs": runs}
    if json_path is not None:
        write_json_atomic(json_path, report)
        out.write(f"wrote {json_path}\n")
    return report
