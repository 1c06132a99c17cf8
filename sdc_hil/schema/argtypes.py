"""argparse `type=` converters shared by the command lines (sdc-hil and python -m firmware_sim):
each rejects what it cannot take with one line naming the value."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from . import values


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
    return value


def fraction(text: str) -> float:
    value = non_negative_float(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def float_in(lo: float, hi: float, unit: str = "") -> Callable[[str], float]:
    """A finite number in [lo, hi] (a duration, a delay: where a huge value is a typo, and
    would size arrays or timers by it)."""

    def convert(text: str) -> float:
        return _checked(values.in_range, finite_float(text), lo, hi, unit)

    return convert


def _checked(check: Callable[..., None], value: float, *args: object) -> float:
    try:
        check("value", value, *args)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("value ")) from None
    return value


def duration(hi: float) -> Callable[[str], float]:
    """Seconds, positive and at most `hi`: a run that records every cycle sizes its arrays by
    this, so 1e308 must not reach it."""

    def convert(text: str) -> float:
        value = positive_float(text)
        if value > hi:
            raise argparse.ArgumentTypeError(f"must be at most {hi:g} s, got {text}")
        return value

    return convert


def angle(text: str) -> float:
    """A link angle or a move, rad: within one revolution (values.angle)."""
    return _checked(values.angle, finite_float(text))


def non_negative_angle(text: str) -> float:
    value = angle(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative angle, got {text}")
    return value


def jog_speed(text: str) -> float:
    """rad/s, from one encoder count a second to the velocity frame's range."""
    return _checked(values.jog_speed, finite_float(text))


period = float_in(*values.PERIOD_RANGE_S, "s")  # the control loop's
stop_ramp = float_in(0.0, values.MAX_STOP_RAMP_S, "s")


def int_in(lo: int, hi: int | None = None, what: str = "value") -> Callable[[str], int]:
    """A whole number in lo..hi (hi None: no upper bound)."""

    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            bound = f"lie in {lo}..{hi}" if hi is not None else f"be at least {lo}"
            raise argparse.ArgumentTypeError(f"{what} must {bound}, got {value}")
        return value

    return convert


def node_id(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    try:
        values.node_id("node id", value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


positive_int = int_in(1)


def output_path(text: str) -> str:
    """A file to write: nothing there yet, or a regular file (fileio.check_output_path); a
    FIFO or a device is refused here rather than when the run ends. "" (none) passes."""
    from sdc_hil.errors import FileError
    from sdc_hil.fileio import check_output_path

    if text == "":  # `demo --plot ""`: no plot
        return text
    try:
        check_output_path(text)
    except FileError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text
