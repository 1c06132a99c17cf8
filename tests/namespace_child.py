"""Run by tests/test_namespace.py in a child process (so pytest's own threads stay in the host's
namespace): enter a private network namespace, run the lockstep closed loop against
`python -m firmware_sim` over udp_multicast in it, and print what the test checks as JSON.
"""

from __future__ import annotations

import dataclasses
import json
import sys

from firmware_sim.emulator import Clock
from sdc_hil.bus.multicast import Multicast, interfaces
from sdc_hil.bus.netns import enter_private_network
from sdc_hil.experiments.bus_runner import run_against_process
from sdc_hil.experiments.metrics import compute
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.experiments.runner import run
from sdc_hil.runtime.loop import LoopSettings


def main(cycles: int) -> None:
    enter_private_network()
    base = load_named("table2_group1", trials=None)
    s = dataclasses.replace(base, trials=1, duration=cycles * base.ts)
    # Lockstep: the loop waits for each answer, so the result does not depend on the host's speed.
    settings = LoopSettings(period_s=s.ts, lockstep=True, lockstep_timeout_s=10.0,
                            startup_timeout_s=60.0, summary_every_s=0.0)
    bus = run_against_process(s, "sdc_mpc", s.seed, transport=Multicast(), clock=Clock.LOCKSTEP,
                              settings=settings, cycles=cycles)
    ref = compute(s, run(s, "sdc_mpc", s.seed))
    json.dump({"interfaces": interfaces(), "cycles": bus.loop.cycles, "fault": bus.loop.fault,
               "feedback_misses": bus.loop.jitter["feedback_misses"],
               "rejects": bus.loop.rejects, "emulator": bus.emulator_stats,
               "rig_rows": len(bus.rig), "bus": compute(s, bus.trace), "ref": ref,
               "torque_error": float(abs(bus.rig.u[: cycles - 1]
                                         - bus.loop.record.u[: cycles - 1]).max())},
              sys.stdout)


if __name__ == "__main__":
    main(int(sys.argv[1]))
