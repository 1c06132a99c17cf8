"""The loop's own view of each cycle, appended to a small binary file that survives a SIGKILL.

What a replay cannot get from the CAN capture: the reference the loop stepped with (an
operator's jog, sine or trajectory), the soft limits of that cycle and the supervisor's mode
(disabled, enabled, fading). With it `sdc-hil replay` re-runs a `start: disabled` daemon's
enabled stretches, and its measured angles and torques are the live run's metrics to compare
the replay with.

One fixed-size little-endian record per cycle (RECORD) after a 16-byte header; record i is the
loop's cycle i, which is the capture's i-th command. The loop only puts a tuple on a queue; a
writer thread packs and writes them, handing the file to the OS every FLUSH_INTERVAL_S (the
capture's interval), so a kill loses about what the capture loses. A partial last record (a
kill mid-write) is dropped on reading.
"""

from __future__ import annotations

import logging
import os
import queue
import stat
import threading
import time
from pathlib import Path

import numpy as np

from sdc_hil.bus.capture import FLUSH_INTERVAL_S
from sdc_hil.errors import SdcError
from sdc_hil.runtime.cycle_row import CycleRow
from sdc_hil.threads import below_the_loop

log = logging.getLogger(__name__)

MAGIC = b"sdc-hil cycles 1"  # 16 bytes: the format's name and version
RECORD = np.dtype([("t", "<f8"), ("reference", "<f8"), ("lower", "<f8"), ("upper", "<f8"),
                   ("u", "<f8"), ("x", "<f8", (4,)), ("valid", "u1"), ("mode", "u1")])
_BATCH = 64 * 1024  # bytes: write at least this often, whatever the interval


class CycleLogError(SdcError, ValueError):
    """A cycle log cannot be read (not one, another version)."""


class CycleLog:
    """A telemetry.CycleRecorder writing every cycle to `path` (created, 0600 by the umask)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.write(self._fd, MAGIC)
        self.cycles = 0  # written
        self.error: OSError | None = None
        self._queue: queue.SimpleQueue[tuple[object, ...] | None] = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._drain, name="cycle-log", daemon=True)
        self._thread.start()

    def append(self, row: CycleRow) -> None:
        """The loop's side: one tuple (x copied: the loop reuses its buffer)."""
        if not self._closed:
            x = row.x
            self._queue.put((row.t, row.reference, row.lower, row.upper, row.u,
                             (float(x[0]), float(x[1]), float(x[2]), float(x[3])),
                             row.valid, row.mode))

    def _drain(self) -> None:
        below_the_loop()
        rows: list[tuple[object, ...]] = []
        flushed = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_INTERVAL_S)
            except queue.Empty:
                item = ()
            if item:
                rows.append(item)
            if rows and (item is None or len(rows) * RECORD.itemsize >= _BATCH
                         or time.monotonic() - flushed >= FLUSH_INTERVAL_S):
                self._write(rows)
                rows, flushed = [], time.monotonic()
            if item is None:
                return

    def _write(self, rows: list[tuple[object, ...]]) -> None:
        if self.error is not None:
            return
        try:
            os.write(self._fd, np.array(rows, dtype=RECORD).tobytes())  # one write: the OS has it
            self.cycles += len(rows)
        except OSError as exc:  # a full disk: the file stays a complete prefix
            self.error = exc
            log.error("cycle log %s stopped after %d cycles: %s", self.path, self.cycles, exc)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        os.close(self._fd)


def read_cycle_log(path: str | Path) -> np.ndarray:
    """Every whole record of a cycle log (a structured array of RECORD)."""
    path = Path(path)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):  # a FIFO would block, a device never end
            raise CycleLogError(f"{path}: not a regular file")
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise CycleLogError(f"{path}: cannot read the cycle log: {exc.strerror}") from None
    if head != MAGIC:
        raise CycleLogError(f"{path}: not a cycle log of this sdc-hil (no {MAGIC!r} header)")
    n = (st.st_size - len(MAGIC)) // RECORD.itemsize  # a kill mid-write: the rest dropped
    if n == 0:
        return np.zeros(0, dtype=RECORD)
    # Mapped, not read: a day at 1 kHz is 6 GB, of which a replay touches what it uses.
    return np.memmap(path, dtype=RECORD, mode="r", offset=len(MAGIC), shape=(n,))


def tracking(y: np.ndarray, reference: np.ndarray, lower: np.ndarray | float,
             upper: np.ndarray | float) -> dict[str, float | None]:
    """The daemon's measured tracking of the cycles given: angles y against the reference held
    inside the soft limits; None for each figure without a cycle."""
    if y.size == 0:
        return {"rmse": None, "mae": None, "max_violation": None}
    e = y - np.clip(reference, lower, upper)
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mae": float(np.max(np.abs(e))),
        "max_violation": float(max(0.0, np.max(y - upper), np.max(lower - y))),
    }
