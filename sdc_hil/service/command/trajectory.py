"""Trajectory files for `sdc-hil reference file PATH` as the daemon follows them: the points
of trajectory_csv.py (the format, read bounded and checked) as arrays, loaded in a process of
its own.

The daemon reads only files inside its trajectory directories (`socket.trajectory_dirs`),
checked on the path with every symlink resolved, before it is opened and again on what was
opened: errors never echo a file's contents, and a client must not make the daemon read some
other file. Between points the reference is interpolated linearly; before the first point it is
the first angle, after the last it holds the last one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sdc_hil.errors import ConfigError
from sdc_hil.fileio import read_text_bounded
from sdc_hil.runtime.references import Trajectory
from sdc_hil.threads import background_thread

from .trajectory_csv import MAX_BYTES, MAX_POINTS, parse_rows

__all__ = ["MAX_BYTES", "MAX_POINTS", "load_elsewhere", "load_trajectory", "parse_trajectory",
           "steepest"]
log = logging.getLogger(__name__)


def _arrays(rows: list[tuple[float, float]], source: str) -> Trajectory:
    data = np.array(rows)
    return Trajectory(data[:, 0].copy(), data[:, 1].copy(), source=source)


def parse_trajectory(text: str, source: str = "<trajectory>") -> Trajectory:
    return _arrays(parse_rows(text, source), source)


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

    def opened(fd: int) -> None:  # what was opened, if a symlink was swapped in meanwhile
        with contextlib.suppress(OSError):
            _confine(name, os.readlink(f"/proc/self/fd/{fd}"), dirs)

    return _arrays(parse_rows(read_text_bounded(path, MAX_BYTES, opened), name), name)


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
