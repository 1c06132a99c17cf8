"""Rerun recordings of the control loop (a .rrd file and/or a live viewer), off the control path.

`Recorder.append` runs on the loop's hot path: it copies one cycle's CycleRow into a row of a
preallocated block (allocating only the tuple it assigns) and never blocks or raises. Full
blocks go through a queue to a writer thread, which hands each one as raw bytes to a Rerun
writer process (rerun_writer.py) and waits for its answer: the process sends each series with
one `rr.send_columns` on the timelines "cycle" and "time" (the loop's t, seconds) and flushes,
so an interrupted run leaves a readable file of every block written so far. The Rerun SDK
holds the interpreter lock while it sends, 1-8 ms a series: in this process that was the
loop's lock. When the writer falls behind and no free block is left, rows are counted as
dropped: the loop never waits for the recording and the memory stays bounded.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import struct
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO

import numpy as np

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
        self._proc = _start_writer(target, application_id, recording_name, period_s)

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
        proc = self._proc
        with contextlib.suppress(OSError):
            proc.stdin.close()  # type: ignore[union-attr]  # the end: flush, footer, disconnect
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            self._error(f"close: the Rerun writer did not close within {timeout_s} s")
        else:
            last = _lines(proc.stdout)[-1:]
            if last != ["CLOSED"]:
                self._error(f"close: {last[0] if last else f'exit {proc.returncode}'}")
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
            raw = COUNT.pack(n) + data[:n].tobytes()  # copied out: the block goes back now
            self._free.put(data)
            try:
                answer = self._send(raw)
            except OSError as exc:  # the writer process is gone
                answer = f"FAIL {n} the Rerun writer ended ({exc.strerror or exc})"
            except ValueError:  # close() gave up waiting and closed the pipe
                answer = f"FAIL {n} the Rerun writer was closed"
            answer = answer or f"FAIL {n} the Rerun writer ended"
            if answer == f"OK {n}":
                self._rows += n
                self._blocks += 1
            else:  # disk full, viewer gone: counted, the loop goes on
                self._failed += n
                self._error("writer: " + answer.removeprefix(f"FAIL {n} "))

    def _send(self, raw: bytes) -> str:
        """One block to the writer process; its answer line ("OK n" once written, "" if it
        ended)."""
        stdin, stdout = self._proc.stdin, self._proc.stdout
        assert stdin is not None and stdout is not None
        stdin.write(raw)
        stdin.flush()
        return stdout.readline().decode(errors="replace").strip()

    def _error(self, text: str) -> None:
        with self._lock:
            self._error_count += 1
            if self._error_count == 1:
                log.error("telemetry recording: %s (further errors are only counted)", text)
            if len(self._errors) < MAX_ERRORS and text not in self._errors:
                self._errors.append(text)


COUNT = struct.Struct("<I")  # a block's row count, then its rows (rerun_writer.py)


def _start_writer(target: RecordingTarget, application_id: str, recording_name: str | None,
                  period_s: float) -> subprocess.Popen[bytes]:
    """The Rerun writer process, its recording open; RecordingError if it cannot open it.

    It dies with the thread that starts it (PR_SET_PDEATHSIG follows the creating thread):
    start it from one that outlives the recording, as the daemon's main thread does."""
    header = {"path": str(target.path) if target.path is not None else None,
              "live": target.live, "application_id": application_id,
              "recording_name": recording_name, "period_s": period_s}
    proc = subprocess.Popen([sys.executable, "-m", "sdc_hil.telemetry.rerun_writer",
                             str(os.getpid())],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
    assert proc.stdin is not None and proc.stdout is not None
    with contextlib.suppress(OSError):  # it died at start: its answer (none) says so below
        proc.stdin.write(json.dumps(header).encode() + b"\n")
        proc.stdin.flush()
    answer = proc.stdout.readline().decode(errors="replace").strip()
    if answer != "READY":
        try:
            proc.wait(5.0)  # it ends after its answer (or has ended: no answer)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        why = answer.removeprefix("ERROR ") or f"the Rerun writer exited ({proc.returncode})"
        raise RecordingError(f"cannot record to {target.path or target.live}: {why}")
    return proc


def _lines(stream: IO[bytes] | None) -> list[str]:
    """What is left to read of the writer's answers, as lines."""
    if stream is None:
        return []
    return [line.strip() for line in stream.read().decode(errors="replace").splitlines()]


def recorder_from_options(path: str | Path | None, live: str | None, *, block: int = 500,
                          application_id: str = "sdc-hil", recording_name: str | None = None,
                          period_s: float = 1e-3) -> Recorder | None:
    """A Recorder for command-line options (--record PATH, --live URL|spawn), None without."""
    if path is None and live is None:
        return None
    target = RecordingTarget(Path(path) if path is not None else None, live, block)
    return Recorder(target, application_id, recording_name, period_s)
