"""The trajectory CSV of `sdc-hil reference file PATH`: `t,angle` lines, read and checked.

    # a comment; blank lines are skipped; an optional first line `t,angle` is a header
    0.0, 0.0
    0.5, 0.2
    2.0, 0.2

t in s from the moment the reference is taken (first t >= 0, strictly increasing), angle in
rad (link angle). A leading UTF-8 byte-order mark (spreadsheets write one) is dropped.

Errors name the line but never echo it: the daemon reads a path a client names, and a reply
must not show what some other file holds. Plain Python, no numpy: the CLI checks a file with
this before it asks the daemon, and must start fast (trajectory.py builds the arrays).
"""

from __future__ import annotations

import math
from pathlib import Path

from sdc_hil.errors import ConfigError
from sdc_hil.fileio import read_text_bounded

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


def parse_rows(text: str, source: str = "<trajectory>") -> list[tuple[float, float]]:
    """The (t, angle) points of a trajectory CSV's text; ConfigError naming the line."""
    rows: list[tuple[float, float]] = []
    for number, raw in enumerate(text.removeprefix("\ufeff").splitlines(), start=1):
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
    return rows


def read_rows(path: str | Path) -> list[tuple[float, float]]:
    """The points of the trajectory file `path`, read bounded (fileio.read_text_bounded)."""
    return parse_rows(read_text_bounded(path, MAX_BYTES), str(path))
