"""Rerun recordings of the control loop (a .rrd file and/or a live viewer), off the control path.

`Recorder.append` runs on the loop's hot path: it copies one cycle's CycleRow into a row of a
preallocated block (allocating only the tuple it assigns) and never blocks or raises. Full
blocks go through a queue to a writer thread, which sends each series with one
`rr.send_columns` on the timelines "cycle" and "time" (the loop's t, seconds) and then
flushes, so an interrupted run leaves a readable file of every block written so far. When the
writer falls behind and no free block is left, rows are counted as dropped: the loop never
waits for the recording and the memory stays bounded. The writer still shares the interpreter
lock and the cores with the loop: each block costs it ~2-5 ms of CPU, in slices of one series.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
import rerun as rr

from sdc_hil.errors import ConfigError, SdcError
from sdc_hil.runtime.cycle_row import CycleRow
from sdc_hil.threads import background_thread

log = logging.getLogger(__name__)

# Entity path and legend of each series, in the order `append` writes them after the cycle
# number and t (block columns 2, 3, ...).
SERIES: tuple[tuple[str, str], ...] = (
    ("joint/angle/motor", "motor angle theta, before the gear (rad)"),
    ("joint/velocity/motor", "motor velocity (rad/s)"),
    ("joint/angle/link", "link angle q (rad)"),
    ("joint/velocity/link", "link velocity (rad/s)"),
    ("joint/reference", "reference of the tracked angle (rad)"),
    ("joint/limit/lower", "lower limit of the bounded angle, limits.output (rad)"),
    ("joint/limit/upper", "upper limit of the bounded angle, limits.output (rad)"),
    ("torque/command", "torque command (N m)"),
    ("disturbance/motor", "disturbance estimate, motor"),
    ("disturbance/link", "disturbance estimate, link"),
    ("cbf/h_upper", "CBF h upper"),
    ("cbf/h_lower", "CBF h lower"),
    ("cbf/slack", "CBF slack"),
    ("cbf/margin", "CBF margin (rad)"),
    ("loop/wake_lateness_us", "wake-up lateness (us)"),
    ("loop/feedback_latency_us", "feedback latency (us)"),
    ("loop/compute_us", "compute (us)"),
    ("loop/cycle_total_us", "cycle total (us)"),
    ("loop/feedback_valid", "feedback valid"),
    ("loop/mode", "mode (0 disabled, 1 enabled, 2 fault, 3 stopping)"),
)
COLUMNS = 2 + len(SERIES)
SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
SPAWN_PORT = 9876  # rr.spawn's default: a viewer already listening there is reused
MAX_ERRORS = 10  # distinct error texts kept for the report; all are counted


class RecordingError(SdcError, OSError):
    """The recording's file or viewer connection could not be opened."""


@dataclass(frozen=True)
class RecordingTarget:
    """Where the data goes: a .rrd file, a live viewer, or both."""

    path: Path | None = None
    live: str | None = None  # a viewer's "rerun+http://HOST:PORT/proxy", or "spawn" one locally
    block: int = 500  # rows per batch handed to the writer thread
    blocks: int = 4  # preallocated blocks: how far the writer may lag before rows are dropped

    def __post_init__(self) -> None:
        where = "recording"
        if self.path is None and self.live is None:
            raise ConfigError(where, "", "give a .rrd path, a viewer URL or 'spawn'")
        if self.path is not None and Path(self.path).suffix != ".rrd":
            raise ConfigError(where, "path", f"{str(self.path)!r} does not end in .rrd")
        if self.live is not None and self.live != "spawn" and not self.live.startswith(SCHEMES):
            raise ConfigError(where, "live", f"{self.live!r} is neither 'spawn' nor a URL "
                              f"starting with {', '.join(SCHEMES)}")
        if self.block < 1:
            raise ConfigError(where, "block", f"must be at least 1 row, got {self.block}")
        if self.blocks < 2:
            raise ConfigError(where, "blocks", f"must be at least 2, got {self.blocks}")


@dataclass(frozen=True)
class RecorderStats:
    rows: int  # rows written (sent and flushed)
    blocks: int  # blocks written
    dropped: int  # rows never written: no free block (the writer behind), a bad input, closed
    failed: int  # rows of blocks the writer could not send
    errors: tuple[str, ...]  # the first MAX_ERRORS distinct errors, as text
    error_count: int


class Recorder:
    def __init__(self, target: RecordingTarget, application_id: str = "sdc-hil",
                 recording_name: str | None = None, period_s: float = 1e-3) -> None:
        if not period_s > 0:
            raise ConfigError("recording", "period_s", f"must be positive, got {period_s}")
        self.target = target
        # A stream of its own, not the global one: several recordings may share a process.
        self._rec = rr.RecordingStream(application_id)
        try:
            self._rec.set_sinks(*_sinks(target))
        except (RuntimeError, OSError) as exc:  # what rerun raises for a file or a URL
            raise RecordingError(f"cannot record to {target.path or target.live}: {exc}") from exc
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._rec.send_property("loop", rr.AnyValues(period_s=period_s))
        for path, name in SERIES:
            self._rec.log(path, rr.SeriesLines(names=name), static=True)

        self._free: queue.SimpleQueue[np.ndarray] = queue.SimpleQueue()
        for _ in range(target.blocks - 1):
            self._free.put(np.empty((target.block, COLUMNS)))
        self._full: queue.SimpleQueue[tuple[np.ndarray, int] | None] = queue.SimpleQueue()
        self._data: np.ndarray | None = np.empty((target.block, COLUMNS))  # being filled
        self._n = 0  # rows in it
        self._cycle = 0  # rows appended so far, written or not
        self._closed = False
        self._stats: RecorderStats | None = None
        # Each counter has one writing thread; _errors is shared, under the lock.
        self._dropped = 0
        self._rows = self._blocks = self._failed = 0
        self._errors: list[str] = []
        self._error_count = 0
        self._lock = threading.Lock()
        self._writer = threading.Thread(target=self._write_blocks, name="rerun-writer",
                                        daemon=True)
        self._writer.start()

    def append(self, row: CycleRow) -> None:
        """One cycle; NaN is recorded as NaN."""
        cycle = self._cycle
        self._cycle = cycle + 1
        data = self._data
        if data is None:
            if self._closed:
                self._dropped += 1
                return
            try:
                data = self._data = self._free.get_nowait()
            except queue.Empty:
                self._dropped += 1
                return
        n = self._n
        try:
            x, d = row.x, row.d_hat
            data[n] = (cycle, row.t, x[0], x[1], x[2], x[3], row.reference, row.lower,
                       row.upper, row.u, d[0], d[1], row.h_upper, row.h_lower, row.slack,
                       row.margin, row.wake_us, row.feedback_us, row.compute_us, row.total_us,
                       row.valid, row.mode)
        except Exception as exc:  # a malformed input loses its row, never the loop
            self._dropped += 1
            self._error(f"append: {exc!r}")
            return
        n += 1
        if n == len(data):
            self._full.put((data, n))
            self._data, n = None, 0
        self._n = n

    def stats(self) -> RecorderStats:
        """The counts so far (the final ones once closed)."""
        with self._lock:
            errors, count = tuple(self._errors), self._error_count
        return RecorderStats(self._rows, self._blocks, self._dropped, self._failed, errors, count)

    def close(self, timeout_s: float = 10.0) -> RecorderStats:
        """Write the partial block, wait for the writer (at most timeout_s), flush and
        disconnect the stream. Idempotent; never raises: errors are in the stats."""
        if self._stats is not None:
            return self._stats
        self._closed = True
        if self._data is not None and self._n:
            self._full.put((self._data, self._n))
        self._data = None
        self._full.put(None)
        self._writer.join(timeout_s)
        if self._writer.is_alive():
            self._error(f"close: the writer did not finish within {timeout_s} s")
        try:
            self._rec.flush(timeout_sec=timeout_s)
            self._rec.disconnect()  # ends the file (its footer) or the connection
        except Exception as exc:
            self._error(f"close: {exc}")
        self._stats = self.stats()
        return self._stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _write_blocks(self) -> None:
        background_thread()
        while (item := self._full.get()) is not None:
            data, n = item
            # Copied out before the block is reused: Rerun may keep views of its inputs.
            cols = data[:n].T.copy()
            self._free.put(data)
            try:
                self._send(cols)
            except Exception as exc:  # disk full, viewer gone: counted, the loop goes on
                self._failed += n
                self._error(f"writer: {exc}")
            else:
                self._rows += n
                self._blocks += 1

    def _send(self, cols: np.ndarray) -> None:
        # Rerun keeps integer nanoseconds: rounded here, where it would truncate 2.094 s to
        # 2.093999999.
        ns = np.rint(cols[1] * 1e9).astype(np.int64).view("timedelta64[ns]")
        indexes = [rr.TimeColumn("cycle", sequence=cols[0].astype(np.int64)),
                   rr.TimeColumn("time", duration=ns)]
        for k, (path, _) in enumerate(SERIES, start=2):
            rr.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=cols[k]),
                            recording=self._rec)
            # Hand the GIL to a waiting loop thread between series: a block's 20 calls would
            # otherwise hold it for milliseconds at a stretch.
            time.sleep(0)
        self._rec.flush(timeout_sec=5.0)  # on disk now: an interrupted run keeps this block

    def _error(self, text: str) -> None:
        with self._lock:
            self._error_count += 1
            if self._error_count == 1:
                log.error("telemetry recording: %s (further errors are only counted)", text)
            if len(self._errors) < MAX_ERRORS and text not in self._errors:
                self._errors.append(text)


def _sinks(target: RecordingTarget) -> list[rr.FileSink | rr.GrpcSink]:
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if target.path is not None:
        path = Path(target.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(path))
    if target.live == "spawn":
        exe = Path(sys.executable).parent / "rerun"  # the venv's, also when it is not on PATH
        rr.spawn(port=SPAWN_PORT, connect=False,
                 executable_path=str(exe) if exe.exists() else None)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"))
    elif target.live is not None:
        sinks.append(rr.GrpcSink(target.live))
    return sinks


def recorder_from_options(path: str | Path | None, live: str | None, *, block: int = 500,
                          application_id: str = "sdc-hil", recording_name: str | None = None,
                          period_s: float = 1e-3) -> Recorder | None:
    """A Recorder for command-line options (--record PATH, --live URL|spawn), None without."""
    if path is None and live is None:
        return None
    target = RecordingTarget(Path(path) if path is not None else None, live, block)
    return Recorder(target, application_id, recording_name, period_s)
