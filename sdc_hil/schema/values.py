"""Checks of single values shared by the schema's dataclasses and the argparse converters, so a
value is held to the same rule (and message) whether it comes from a file or a flag."""

from __future__ import annotations

import math

NODE_IDS = range(1, 128)  # CANopen node ids; node 0 would put EMCY on the SYNC identifier
DEFAULT_SOCKET = "/run/sdc-hil/sdc-hil.sock"  # the daemon's command socket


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
