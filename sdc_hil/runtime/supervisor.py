"""What the operator asked of the joint: enabled or not, the reference, the soft limits.

The loop reads this every cycle and carries out the transitions (runtime/loop.py); the command
socket's Operator (service/command/operator.py) and the daemon write it. All on the one asyncio
thread, so a request takes effect at the next cycle boundary and no lock is needed.

    DISABLED --enable--> ENABLED --disable--> DISABLING (torque ramps to 0) --> DISABLED
    any --quick stop / safe stop--> FAULT --reset--> DISABLED
    ENABLED, DISABLING --SIGTERM--> STOPPING (torque fades to 0) --> the loop ends

Enabling starts the controller afresh (observer and margin reset) holding the angle the joint
is at, so nothing moves until a jog or a reference asks for it.
"""

from __future__ import annotations

import enum

from sdc_hil.schema.limits import AngleLimits

from .references import Hold, Reference


class Mode(enum.IntEnum):
    """Values as recorded (telemetry's loop/mode)."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2
    DISABLING = 3
    STOPPING = 4  # the daemon is stopping (SIGTERM): the torque fades, then the loop ends


class Supervisor:
    def __init__(self, limits: AngleLimits, reference: Reference | None = None) -> None:
        """Enabled from the start following `reference` when one is given, else disabled."""
        self.limits = limits
        self.mode = Mode.ENABLED if reference is not None else Mode.DISABLED
        self.reference: Reference = reference if reference is not None else Hold(0.0)
        # Requests the loop takes at its next cycle (then clears).
        self.enable_requested = False
        self.disable_requested = False
        self.quick_stop_requested = False
        self.reset_requested = False
        self.limits_changed = False

    # -- written by the operator -----------------------------------------------------------
    def request_enable(self) -> None:
        self.enable_requested = True

    def request_disable(self) -> None:
        self.disable_requested = True

    def request_quick_stop(self) -> None:
        self.quick_stop_requested = True

    def request_reset(self) -> None:
        self.reset_requested = True

    def set_reference(self, reference: Reference) -> None:
        self.reference = reference

    def set_limits(self, limits: AngleLimits) -> None:
        self.limits = limits
        self.limits_changed = True

    # -- read by the loop -------------------------------------------------------------------
    def take(self, name: str) -> bool:
        """A request flag, cleared as it is taken."""
        flag = getattr(self, name)
        if flag:
            setattr(self, name, False)
        return bool(flag)
