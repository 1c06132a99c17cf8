"""What the emulated rig really did, one row per SYNC, and its atomic .npz file.

Row k is aligned with :class:`sdc_hil.experiments.runner.Trace`: ``x[k]`` is the true state the
encoders sampled at SYNC k, ``u[k]`` and ``load[k]`` what acted on the plant over the period
that follows it. The drive learns that torque only after the feedback for SYNC k, so a row is
*opened* at its SYNC and *closed* at the next one; the row still open when :meth:`snapshot` is
called carries the torque held and the load due at that moment.

When the drive applies commands on receipt, the torque changes inside a period (at the arrival
instant in realtime mode, ``drive.latency_s`` into it in lockstep); the row then carries the
value held when the next SYNC arrived, i.e. the command that answered SYNC k. A synchronous
drive changes torque only at SYNCs: the row carries the torque applied at SYNC k, which is the
command that answered SYNC k-1 (0 for the first row).
"""

from __future__ import annotations

import io
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from sdc_hil.fileio import check_output_path, read_bytes_bounded

MAX_TRACE_BYTES = 1 << 30  # an hour at 1 kHz is about 320 MB


@dataclass(frozen=True)
class RigTrace:
    t: np.ndarray  # plant time at the SYNC, s
    wall: np.ndarray  # wall-clock time of the SYNC since the emulator started, s
    sync_counter: np.ndarray  # the SYNC counter, 1..240
    x: np.ndarray  # (n, 4) true state [theta, theta_dot, q, q_dot] sampled at the SYNC
    u: np.ndarray  # motor torque applied over the following period, N m
    load: np.ndarray  # load torque over the following period, N m (on the load channel)
    status: np.ndarray  # status bits sent in FEEDBACK_VEL
    fault_code: np.ndarray  # fault code sent in FEEDBACK_VEL

    def __len__(self) -> int:
        return len(self.t)

    def save(self, path: str | Path) -> None:
        """Write exactly ``path`` (no suffix added), atomically: temp file, fsync, os.replace.

        A reader never sees half a file, and a crash leaves the previous trace in place.
        """
        target = check_output_path(path)  # a FIFO or a device there is refused, not replaced
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **{k.name: getattr(self, k.name) for k in fields(self)})
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def from_file(cls, path: str | Path) -> RigTrace:
        with np.load(io.BytesIO(read_bytes_bounded(path, MAX_TRACE_BYTES))) as data:
            return cls(**{name: data[name] for name in data.files})


class TraceRecorder:
    """Collects rows as the SYNCs come; cheap appends, arrays built on demand."""

    def __init__(self) -> None:
        self._rows: list[tuple[float, float, int, np.ndarray, int, int]] = []
        self._u: list[float] = []
        self._load: list[float] = []

    def __len__(self) -> int:
        return len(self._rows)

    def open(
        self, t: float, wall: float, counter: int, x: np.ndarray, status: int, fault: int
    ) -> None:
        """Start row k at SYNC k; the previous row must have been closed."""
        assert len(self._u) == len(self._rows), "close the previous row first"
        self._rows.append((t, wall, counter, x, status, fault))

    def close(self, u: float, load: float) -> None:
        """Finish the open row (if any) with what acted on the plant after its SYNC."""
        if len(self._u) < len(self._rows):
            self._u.append(u)
            self._load.append(load)

    def snapshot(self, u: float, load: float) -> RigTrace:
        """The rows so far; an open row gets ``u`` and ``load`` (the values held right now)."""
        n = len(self._rows)
        us, loads = list(self._u), list(self._load)
        if len(us) < n:
            us.append(u)
            loads.append(load)
        t, wall, counter, x, status, fault = zip(*self._rows, strict=True) if n else ([],) * 6
        return RigTrace(
            t=np.array(t, dtype=float),
            wall=np.array(wall, dtype=float),
            sync_counter=np.array(counter, dtype=np.uint8),
            x=np.array(x, dtype=float).reshape(n, 4),
            u=np.array(us, dtype=float),
            load=np.array(loads, dtype=float),
            status=np.array(status, dtype=np.uint8),
            fault_code=np.array(fault, dtype=np.uint8),
        )
