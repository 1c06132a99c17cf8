"""Checks of single values shared by the schema's dataclasses and the argparse converters, so a
value is held to the same rule (and message) whether it comes from a file or a flag."""

from __future__ import annotations

import math

NODE_IDS = range(1, 128)  # CANopen node ids; node 0 would put EMCY on the SYNC identifier
DEFAULT_SOCKET = "/run/sdc-hil/sdc-hil.sock"  # the daemon's command socket

# Physical ranges of what an operator types or a file gives (rad, rad/s, s).
# One count of the rig's 2^17 counts/rev encoders, as the position frames carry it: no angle
# finer than this can be measured, so no band of angles may be narrower.
ENCODER_COUNT_RAD = 2 * math.pi / 2**17  # 47.9 urad
# A joint's angle, a move or a limit: within one revolution of the link. 90 typed for
# degrees is refused here (1.57 rad is meant) before the limits are even asked.
MAX_ANGLE_RAD = 2 * math.pi
# A jog: at least one encoder count a second (slower, 0.1 rad takes over half an hour and the
# reference moves by less than the encoder can show), at most the velocity frame's range.
MIN_SPEED_RAD_S = ENCODER_COUNT_RAD
MAX_SPEED_RAD_S = 327.67
# The control loop's period: 10 kHz (four CAN frames a cycle already fill a 1 Mbit/s bus at
# about 2 kHz) to 1 Hz.
PERIOD_RANGE_S = (1e-4, 1.0)
MAX_STOP_RAMP_S = 60.0  # a fade to zero torque that long is a stop that never comes


def require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def finite_positive(name: str, value: float) -> None:
    require(math.isfinite(value) and value > 0.0,
            f"{name} must be finite and > 0 (positive), got {value!r}")


def finite_non_negative(name: str, value: float) -> None:
    require(math.isfinite(value) and value >= 0.0,
            f"{name} must be >= 0 and finite, got {value!r}")


def whole_at_least(name: str, value: int, lo: int) -> None:
    require(isinstance(value, int) and not isinstance(value, bool) and value >= lo,
            f"{name} must be an int >= {lo}, got {value!r}")


def node_id(name: str, value: int) -> None:
    require(isinstance(value, int) and not isinstance(value, bool) and value in NODE_IDS,
            f"{name} must be in {NODE_IDS.start}..{NODE_IDS.stop - 1}, got {value!r}")


def in_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> None:
    """lo <= value <= hi, finite; the message names both bounds (and the unit)."""
    u = f" {unit}" if unit else ""
    require(math.isfinite(value) and lo <= value <= hi,
            f"{name} must lie in [{lo:g}, {hi:g}]{u}, got {value!r}")


def angle(name: str, value: float) -> None:
    require(math.isfinite(value) and abs(value) <= MAX_ANGLE_RAD,
            f"{name} must be a finite angle within one revolution (|a| <= {MAX_ANGLE_RAD:.4f} "
            f"rad; angles are in rad, not degrees), got {value!r}")


def jog_speed(name: str, value: float) -> None:
    in_range(name, value, MIN_SPEED_RAD_S, MAX_SPEED_RAD_S, "rad/s (one encoder count a "
             "second to the velocity frame's range)")


def band(lower: float, upper: float) -> None:
    """An angle band [lower, upper] at least one encoder count wide (infinite bounds allowed:
    a loop whose controller knows no limits)."""
    require(lower < upper, f"lower limit {lower} must be below upper limit {upper}")
    require(upper - lower >= ENCODER_COUNT_RAD,
            f"the band [{lower:g}, {upper:g}] is {upper - lower:.3g} rad wide, narrower than "
            f"one encoder count ({ENCODER_COUNT_RAD:.3g} rad)")
