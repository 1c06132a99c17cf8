"""When a drive applies the torque it is sent: the `drive:` section of scenarios and rig files.

A torque computed from the sample at SYNC k cannot act at SYNC k itself. A CiA 402 drive in
cyclic synchronous torque mode latches it and applies it at SYNC k+1 (exactly one period late,
whatever the bus timing); moteus- and ODrive-style drives apply it on receipt, so it acts from
wherever in the period it arrived. The controller's prediction model carries that delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum


class Application(str, Enum):
    ON_RECEIPT = "on_receipt"  # applied when it arrives (moteus, ODrive)
    SYNCHRONOUS = "synchronous"  # latched, applied at the next SYNC: one period of delay


@dataclass(frozen=True)
class DriveTiming:
    application: Application = Application.ON_RECEIPT
    # on_receipt under the lockstep clock: where in the period the command lands, 0..ts: the
    # previous torque acts for latency_s, the new one for the rest. The realtime clock measures
    # the arrival instead; synchronous needs none (it must stay 0 there).
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        try:  # a plain string from code is accepted; the loader already converts files
            object.__setattr__(self, "application", Application(self.application))
        except ValueError:
            allowed = ", ".join(a.value for a in Application)
            raise ValueError(
                f"application must be one of: {allowed}, got {self.application!r}") from None
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0.0):
            raise ValueError(f"latency_s must be finite and >= 0, got {self.latency_s!r}")
        if self.application is Application.SYNCHRONOUS and self.latency_s != 0.0:
            raise ValueError(
                "latency_s must be 0 with application synchronous (the setpoint acts at the "
                f"next SYNC, wherever it arrived), got {self.latency_s!r}")

    def input_delay(self, ts: float) -> float:
        """How long after its sample a torque starts to act, s: what the controller models."""
        return ts if self.application is Application.SYNCHRONOUS else self.latency_s
