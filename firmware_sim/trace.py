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
    """Collects rows as the SYNCs come into fixed-size NumPy blocks; arrays built on demand.

    Blocks, not a list of Python rows: every full collection walked such a list (1 million
    rows of tuples: 84 ms with the drive's enum members in them, 12.6 ms with plain numbers), a
    stall that grew with the run and held SYNC answers. Nor one growing array, which would copy
    the whole run each time it grows.
    """

    BLOCK = 4096  # rows: 4 s at 1 kHz
    _COLS = 11  # t, wall, counter, x0..x3, status, fault, u, load

    def __init__(self) -> None:
        self._blocks: list[np.ndarray] = []  # each (BLOCK, _COLS)
        self._n = 0  # rows opened
        self._closed = 0  # rows whose u and load are in

    def __len__(self) -> int:
        return self._n

    def open(
        self, t: float, wall: float, counter: int, x: np.ndarray, status: int, fault: int
    ) -> None:
        """Start row k at SYNC k; the previous row must have been closed."""
        assert self._closed == self._n, "close the previous row first"
        i = self._n % self.BLOCK
        if i == 0:
            self._blocks.append(np.empty((self.BLOCK, self._COLS)))
        row = self._blocks[-1][i]
        row[0], row[1], row[2] = t, wall, counter
        row[3:7] = x
        row[7], row[8] = status, fault
        self._n += 1

    def close(self, u: float, load: float) -> None:
        """Finish the open row (if any) with what acted on the plant after its SYNC."""
        if self._closed < self._n:
            row = self._blocks[-1][(self._n - 1) % self.BLOCK]
            row[9], row[10] = u, load
            self._closed = self._n

    def snapshot(self, u: float, load: float) -> RigTrace:
        """The rows so far; an open row gets ``u`` and ``load`` (the values held right now)."""
        n = self._n
        rows = (np.concatenate(self._blocks)[:n] if self._blocks
                else np.empty((0, self._COLS)))
        if self._closed < n:
            rows[n - 1, 9], rows[n - 1, 10] = u, load
        return RigTrace(
            t=rows[:, 0].copy(),
            wall=rows[:, 1].copy(),
            sync_counter=rows[:, 2].astype(np.uint8),
            x=rows[:, 3:7].copy(),
            u=rows[:, 9].copy(),
            load=rows[:, 10].copy(),
            status=rows[:, 7].astype(np.uint8),
            fault_code=rows[:, 8].astype(np.uint8),
        )
