"""`sdc-hil` whose daemon's controller step hangs after a while, as a hung solver would: the
loop, and with it the watchdog pings, hang in that step (test_service.py).

    python tests/stalling_daemon.py AFTER_S ARGS...   (ARGS as for `sdc-hil`)
"""

from __future__ import annotations

import logging
import runpy
import sys
import time
from pathlib import Path

sys.path[0] = str(Path(__file__).resolve().parents[1])  # this checkout's sdc_hil, as -m would

import numpy as np  # noqa: E402

from sdc_hil.core.controller import Controller  # noqa: E402
from sdc_hil.schema.scenario import Scenario  # noqa: E402
from sdc_hil.service import daemon  # noqa: E402

AFTER_S = float(sys.argv.pop(1))
log = logging.getLogger("stalling_daemon")


class Stalling(Controller):
    """After `after_s` s of steps the step never returns."""

    def __init__(self, inner: Controller, after_s: float) -> None:
        super().__init__(inner.name)
        self.inner, self.after_s = inner, after_s
        self.info, self.counters = inner.info, inner.counters
        self.model = getattr(inner, "model", None)  # the loop predicts with it on a miss
        self._t0: float | None = None

    def applied(self, u: float) -> None:
        self.inner.applied(u)

    def reset(self) -> None:
        self.inner.reset()
        self.info, self.counters = self.inner.info, self.inner.counters

    def set_angle_limits(self, lower: float, upper: float) -> None:
        self.inner.set_angle_limits(lower, upper)

    def step(self, measurement: np.ndarray, reference: float) -> float:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        elif now - self._t0 >= self.after_s:
            log.warning("the controller step hangs now")
            while True:
                time.sleep(3600)
        return self.inner.step(measurement, reference)


_controller = daemon.scenario_controller


def _stalling(s: Scenario, name: str) -> Controller:
    return Stalling(_controller(s, name), AFTER_S)


daemon.scenario_controller = _stalling  # the daemon's controller, as it builds it

sys.argv[0] = "sdc-hil"
runpy.run_module("sdc_hil.cli", run_name="__main__")
