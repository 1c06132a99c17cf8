"""`sdc-hil bench --loop`: the 1 kHz loop in real time against the emulator, timing only.

Both ends in this process over python-can's virtual bus, the emulator in its own thread (the
host kernel here has no vcan). Reports wake-up lateness, feedback latency, compute and cycle
time, deadline misses, and the bus load this frame set puts on a 1 Mbit/s bus.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path
from typing import TextIO

from sdc_hil.bus.frames import bus_load, cycle_bits
from sdc_hil.fileio import write_json_atomic
from sdc_hil.runtime.jitter import format_summary
from sdc_hil.runtime.loop import LoopSettings

from .bus_runner import run_paced_in_process
from .reproduce import load_named

TARGET_MISS_RATIO = 1e-3  # deadline misses <= 0.1 % (issue 3)


def run_loop_bench(seconds: float = 10.0, json_path: Path | None = None,
                   out: TextIO | None = None) -> dict[str, object]:
    out = out or sys.stdout
    s = load_named("table2_group1", trials=None)
    rate = 1.0 / s.ts
    settings = LoopSettings(period_s=s.ts, watchdog_cycles=10**9,
                            summary_every_s=0)  # timing run: never stop on misses
    load = os.getloadavg()[0]
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    run = run_paced_in_process(s, "sdc_mpc", s.seed, settings=settings,
                                  cycles=int(round(seconds * rate)))
    wall = time.monotonic() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime + cpu1.ru_stime - cpu0.ru_stime) / wall
    j = run.loop.jitter
    ratio = float(j["deadline_miss_ratio"])  # type: ignore[arg-type]
    report: dict[str, object] = {
        "rate_hz": rate, "seconds": seconds, "wall_s": wall, "load_average_before": load,
        "cpu_cores_used": cpu,
        "jitter": j, "rejects": run.loop.rejects,
        "bus_load_1mbit": bus_load(rate), "bits_per_cycle": cycle_bits(),
        "target_miss_ratio": TARGET_MISS_RATIO, "target_met": ratio <= TARGET_MISS_RATIO,
    }
    out.write(f"sdc-hil bench --loop: sdc_mpc at {rate:.0f} Hz for {seconds:g} s, emulator in "
              f"real time in this process (virtual bus, own thread); 1-min load {load:.2f}\n")
    out.write(format_summary(j) + "\n")
    out.write(f"bus load: {cycle_bits()} bits per cycle (SYNC, 2 feedback, torque, load "
              f"command; worst-case stuffing) = {100 * bus_load(rate):.1f} % of 1 Mbit/s\n")
    verdict = "PASS" if ratio <= TARGET_MISS_RATIO else "MISS"
    out.write(f"{verdict}  deadline misses <= {100 * TARGET_MISS_RATIO:g} % "
              f"(measured {100 * ratio:.3f} %)\n")
    out.write(f"this process used {cpu:.2f} cores of CPU on average\n")
    out.write("What limits it here: both ends, and python-can's receive thread for each virtual "
              "bus, share one interpreter lock, so the whole loop gets at most one core; the "
              "feedback round trip through the virtual bus alone takes ~0.4 ms of the 1 ms "
              "period (feedback_latency row). With the emulator in its own process on vcan0 "
              "the controller has its core to itself.\n")
    if json_path is not None:
        write_json_atomic(json_path, report)
    return report
