"""`sdc-hil run`: the controller daemon against whatever drive answers on the bus.

It opens the bus from configuration, waits for the drive to answer, runs the fixed-rate loop
with the scenario's controller and reference, and on SIGTERM / SIGINT stops the loop (which
leaves the drive disabled with zero torque). Exit code 0 after a clean run, 3 when the run
ended in a safe stop (the cause is printed), 1 when the bus failed, 2 for operator mistakes.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from .experiments.scenario import Scenario, scenario_controller
from .fileio import write_json_atomic
from .jitter import format_summary
from .link import ControllerLink, open_bus
from .loop import ControlLoop, LoopResult, LoopSettings
from .protocol import FrameIds

log = logging.getLogger(__name__)
EXIT_SAFE_STOP = 3


@dataclass(frozen=True)
class BusSpec:
    interface: str = "socketcan"
    channel: str = "vcan0"
    node_id: int = 1


def at_period(s: Scenario, period_s: float) -> Scenario:
    """The scenario at another sample time; the plant keeps its 0.1 ms integration step."""
    substeps = max(s.plant.substeps, int(np.ceil(period_s / 1e-4 - 1e-9)))
    return replace(s, ts=period_s, plant=replace(s.plant, substeps=substeps))


def measured_tracking(s: Scenario, result: LoopResult) -> dict[str, float | None]:
    """Tracking as the daemon sees it (measured angles, not the true plant)."""
    rec = result.record
    n = result.cycles
    valid = rec.valid[:n]
    if not valid.any():
        return {"rmse": None, "mae": None, "max_violation": None}
    y = rec.x[:n, 0][valid] / s.nominal.N_m
    r = np.clip(rec.reference[:n][valid], s.limits.lower, s.limits.upper)
    e = y - r
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mae": float(np.max(np.abs(e))),
        "max_violation": float(max(0.0, np.max(y - s.limits.upper), np.max(s.limits.lower - y))),
    }


async def _serve(s: Scenario, controller: str, bus: BusSpec, settings: LoopSettings,
                 cycles: int) -> LoopResult:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    can_bus = open_bus(bus.interface, bus.channel)
    link = ControllerLink(can_bus, FrameIds(bus.node_id), loop)
    try:
        ctrl = scenario_controller(s, controller)
        return await ControlLoop(link, ctrl, lambda t: float(s.reference(t)), settings,
                                 cycles).run(stop)
    finally:
        link.close()
        can_bus.shutdown()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)


def run_daemon(s: Scenario, controller: str, bus: BusSpec, settings: LoopSettings,
               seconds: float, out: TextIO, json_path: Path | None = None) -> int:
    cycles = max(1, int(round(seconds / settings.period_s)))
    result = asyncio.run(_serve(s, controller, bus, settings, cycles))
    tracking = measured_tracking(s, result)
    out.write(f"{result.cycles} cycles of {controller} on {bus.interface}:{bus.channel}"
              f" ({'paced' if settings.paced else 'lockstep'}, period "
              f"{settings.period_s * 1e3:g} ms)\n")
    out.write(format_summary(result.jitter) + "\n")
    out.write(f"rejected frames: {result.rejects or 'none'}; drive emergencies: "
              f"{result.emergencies}\n")
    out.write("measured tracking: " + ", ".join(
        f"{k} {v:.4g}" if v is not None else f"{k} -" for k, v in tracking.items()) + "\n")
    if result.fault is not None:
        out.write(f"SAFE STOP at cycle {result.fault_cycle}: {result.fault}\n")
    if json_path is not None:
        write_json_atomic(json_path, {
            "controller": controller, "scenario": s.name, "cycles": result.cycles,
            "fault": result.fault, "fault_cycle": result.fault_cycle, "jitter": result.jitter,
            "rejects": result.rejects, "emergencies": result.emergencies,
            "measured_tracking": tracking,
        })
    return EXIT_SAFE_STOP if result.fault is not None else 0
