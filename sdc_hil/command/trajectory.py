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

import asyncio
import contextlib
import io
import math
import os
import sys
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
    """Reads and parses up to a few seconds' worth for a large file: the daemon has it done
    in a process of its own (load_elsewhere)."""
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


def steepest(traj: Trajectory) -> float:
    """The fastest the reference moves between two points, rad/s."""
    if len(traj.t) < 2:
        return 0.0
    return float(np.max(np.abs(np.diff(traj.angle)) / np.diff(traj.t)))


_PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # where this sdc_hil is imported from


async def load_elsewhere(path: str | Path) -> tuple[Trajectory, float]:
    """load_trajectory and steepest in a child process (`python -m sdc_hil.command.trajectory`):
    in a thread of the daemon the Python parse would hold the GIL from the control loop for
    up to sys.getswitchinterval() (5 ms) at a time. The child leaves the daemon's real-time
    scheduling first. Raises ConfigError as load_trajectory does."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(_PACKAGE_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # no threads made at import
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sdc_hil.command.trajectory", str(path), env=env,
        stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE)
    out, err = await child.communicate()
    if child.returncode != 0:
        reason = err.decode("utf-8", "replace").strip().splitlines()
        raise ConfigError(str(path), "", reason[-1] if reason and child.returncode == 2
                          else f"the trajectory loader failed (exit {child.returncode})")
    with np.load(io.BytesIO(out)) as data:
        traj = Trajectory(data["t"], data["angle"], source=str(path))
        return traj, float(data["steepest"])


def _child(argv: list[str]) -> int:
    """The loader process: the trajectory as .npz on stdout, or exit 2 with the reason."""
    from ..realtime import background_thread

    background_thread()  # SCHED_OTHER at nice 10: the daemon may run SCHED_FIFO
    with contextlib.suppress(OSError):  # off the loop's CPU, if the daemon is pinned to it
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    try:
        traj = load_trajectory(argv[0])
    except ConfigError as exc:
        print(f"{exc.key}: {exc.reason}" if exc.key else exc.reason, file=sys.stderr)
        return 2
    buf = io.BytesIO()
    np.savez(buf, t=traj.t, angle=traj.angle, steepest=steepest(traj))
    sys.stdout.buffer.write(buf.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
