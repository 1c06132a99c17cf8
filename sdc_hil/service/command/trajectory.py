"""Trajectory files for `sdc-hil reference file PATH`: a CSV of `t,angle` lines.

    # a comment; blank lines are skipped; an optional first line `t,angle` is a header
    0.0, 0.0
    0.5, 0.2
    2.0, 0.2

Errors name the line but never echo it (nor a byte of it): the daemon reads a path a client
names, and a reply must not show what some other file holds. For the same reason the daemon
reads only files inside its trajectory directories (`socket.trajectory_dirs`), checked on the
path with every symlink resolved, before it is opened and again on what was opened. A UTF-8
byte-order mark at the start is skipped.

t in s from the moment the reference is taken (first t >= 0, strictly increasing), angle in
rad (link angle). Between points the reference is interpolated linearly; before the first
point it is the first angle, after the last it holds the last one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import stat
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sdc_hil.errors import ConfigError
from sdc_hil.runtime.references import Trajectory
from sdc_hil.threads import background_thread

log = logging.getLogger(__name__)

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


def _inside(real: str, dirs: Sequence[str | Path]) -> bool:
    return any(Path(real).is_relative_to(os.path.realpath(d)) for d in dirs)


def confine(path: str, dirs: Sequence[str | Path]) -> None:
    """Refuse a path outside `dirs` (every symlink resolved) before anything opens it."""
    _confine(path, os.path.realpath(path), dirs)


def _confine(path: str, real: str, dirs: Sequence[str | Path] | None) -> None:
    if dirs is not None and not _inside(real, dirs):
        where = ", ".join(map(str, dirs)) or "none configured"
        raise ConfigError(path, "", f"not inside the trajectory directories ({where}: "
                          "socket.trajectory_dirs)")


def load_trajectory(path: str | Path, dirs: Sequence[str | Path] | None = None) -> Trajectory:
    """Reads and parses up to a few seconds' worth for a large file: the daemon has it done
    in a process of its own (load_elsewhere). `dirs`: only a file inside one of them."""
    name = str(path)
    _confine(name, os.path.realpath(path), dirs)
    try:
        # O_NONBLOCK: a FIFO at the path must not hang the open (it is refused just below).
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(name, "", "file not found") from None
    except OSError as exc:  # its strerror only: str(exc) may name a descriptor
        raise ConfigError(name, "", f"cannot open: {exc.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(name, "", "not a regular file")
        with contextlib.suppress(OSError):  # what was opened, if a symlink was swapped in
            _confine(name, os.readlink(f"/proc/self/fd/{fd}"), dirs)
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_BYTES:
        raise ConfigError(name, "", f"larger than {MAX_BYTES} bytes")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:  # its message shows the byte: not the file's business
        raise ConfigError(name, "", f"not UTF-8 text (at byte {exc.start})") from None
    return parse_trajectory(text, name)


def steepest(traj: Trajectory) -> float:
    """The fastest the reference moves between two points, rad/s."""
    if len(traj.t) < 2:
        return 0.0
    return float(np.max(np.abs(np.diff(traj.angle)) / np.diff(traj.t)))


LOAD_TIMEOUT_S = 20.0  # 10x what a 1e6-point file (20 MB) takes to load (docs/operations.md)
_PACKAGE_ROOT = Path(__file__).resolve().parents[3]  # where this sdc_hil is imported from
_LOADER = ("import sys; sys.path.append(sys.argv.pop(1)); "
           "from sdc_hil.service.command.trajectory import _child; sys.exit(_child(sys.argv[1:]))")


async def load_elsewhere(path: str | Path, dirs: Sequence[str | Path] = ()
                         ) -> tuple[Trajectory, float]:
    """load_trajectory (confined to `dirs`) and steepest in a child process: in a thread of
    the daemon the Python parse would hold the GIL from the control loop for up to
    sys.getswitchinterval() (5 ms) at a time. Raises ConfigError as load_trajectory does."""
    return await asyncio.to_thread(_load_in_child, str(path), [str(d) for d in dirs])


def _load_in_child(path: str, dirs: Sequence[str] = ()) -> tuple[Trajectory, float]:
    """Run in a worker thread made ordinary first (SCHED_OTHER, nice 10, every CPU; the
    daemon's workers are so already, but not every caller's): the child it forks inherits
    that, not the loop thread's SCHED_FIFO and CPU. Its output goes to a file that numpy reads
    back without holding the GIL."""
    background_thread()
    with contextlib.suppress(OSError):
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "PYTHONPATH")}
    env |= {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # no threads made at import
    with tempfile.TemporaryFile() as out:
        try:
            child = subprocess.run(
                [sys.executable, "-P", "-c", _LOADER, str(_PACKAGE_ROOT), path, *dirs], env=env,
                stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.PIPE,
                timeout=LOAD_TIMEOUT_S, check=False)
        except subprocess.TimeoutExpired:
            raise ConfigError(path, "", f"not loaded within {LOAD_TIMEOUT_S:g} s") from None
        if child.returncode != 0:
            said = child.stderr.decode("utf-8", "replace").strip().splitlines()
            if child.returncode == 2 and said:
                raise ConfigError(path, "", said[-1])
            log.error("the trajectory loader for %s failed (exit %d):\n%s", path,
                      child.returncode, "\n".join(said))
            raise ConfigError(path, "", f"the trajectory loader failed (exit "
                              f"{child.returncode}; the daemon's log has its output)")
        out.seek(0)
        data = np.fromfile(out, dtype="<f8")
    n = int(data[1]) if len(data) >= 2 else -1
    if n < 1 or len(data) != 2 + 2 * n:
        raise ConfigError(path, "", "the trajectory loader's output is cut short")
    return Trajectory(data[2:2 + n], data[2 + n:], source=path), float(data[0])


def _child(argv: list[str]) -> int:
    """The loader process, for argv [path, dir...]: [steepest, n, t..., angle...] as float64
    on stdout, or exit 2 with the reason on stderr."""
    try:
        traj = load_trajectory(argv[0], argv[1:])
    except ConfigError as exc:
        print(f"{exc.key}: {exc.reason}" if exc.key else exc.reason, file=sys.stderr)
        return 2
    head = np.array([steepest(traj), len(traj.t)], dtype="<f8")
    sys.stdout.buffer.write(np.concatenate([head, traj.t, traj.angle]).astype("<f8").tobytes())
    return 0
