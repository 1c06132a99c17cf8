"""Trajectory files for `sdc-hil reference file PATH`: a CSV of `t,angle` lines.

    # a comment; blank lines are skipped; an optional first line `t,angle` is a header
    0.0, 0.0
    0.5, 0.2
    2.0, 0.2

Errors name the line but never echo it: the daemon reads a path a client names, and a reply
must not show what some other file holds.

t in s from the moment the reference is taken (first t >= 0, strictly increasing), angle in
rad (link angle). Between points the reference is interpolated linearly; before the first
point it is the first angle, after the last it holds the last one.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..references import Trajectory

MAX_POINTS = 1_000_000  # far more than any test profile; bounds the daemon's memory and time
MAX_BYTES = 32 * 1024 * 1024  # read at most this much: a path like /dev/zero never ends


def _row(source: str, number: int, line: str) -> tuple[float, float]:
    fields = [f.strip() for f in line.split(",")]
    if len(fields) != 2:
        raise ConfigError(source, f"line {number}", f"expected 't,angle', got {len(fields)} "
                          "fields")
    try:
        t, angle = float(fields[0]), float(fields[1])
    except ValueError:
        raise ConfigError(source, f"line {number}", "expected two numbers") from None
    if not (math.isfinite(t) and math.isfinite(angle)):
        raise ConfigError(source, f"line {number}", "values must be finite")
    return t, angle


def parse_trajectory(text: str, source: str = "<trajectory>") -> Trajectory:
    rows: list[tuple[float, float]] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line or (not rows and line.replace(" ", "").lower() == "t,angle"):
            continue
        t, angle = _row(source, number, line)
        if not rows and t < 0:
            raise ConfigError(source, f"line {number}", f"the first t must be >= 0, got {t:g}")
        if rows and not t > rows[-1][0]:
            raise ConfigError(source, f"line {number}",
                              f"t must increase strictly, got {t:g} after {rows[-1][0]:g}")
        rows.append((t, angle))
        if len(rows) > MAX_POINTS:
            raise ConfigError(source, f"line {number}", f"more than {MAX_POINTS} points")
    if not rows:
        raise ConfigError(source, "", "no points: expected lines of 't,angle'")
    data = np.array(rows)
    return Trajectory(data[:, 0].copy(), data[:, 1].copy(), source=source)


def load_trajectory(path: str | Path) -> Trajectory:
    """Reads and parses up to a second's worth for a large file: in the daemon, call it off
    the event loop (asyncio.to_thread), not from the loop's thread."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_BYTES + 1)
        if len(data) > MAX_BYTES:
            raise ConfigError(str(path), "", f"larger than {MAX_BYTES} bytes")
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), "", f"cannot read: {exc}") from exc
    return parse_trajectory(text, str(path))
