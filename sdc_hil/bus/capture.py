"""Every CAN frame of the controller's bus, received and sent, in a file any CAN tool opens.

The file is written by python-can's own log writers, picked by `can.Logger` from the suffix:
Vector ASC (``.asc``, text) or BLF (``.blf``, binary, compressed). `can.LogReader` reads it back
(sdc_hil/experiments/replay.py does), and so do CANalyzer, BUSMASTER, asammdf and the rest.

Off the control path: the event loop only puts each message on a queue; one writer thread hands
them to the python-can writer, whose file I/O (and BLF's zlib compression of every 128 KiB
container) would otherwise stall a cycle now and then. python-can has writers but no queued
writer, so this thread is the one piece written here (the pattern of logging's QueueListener).
Received and sent frames enter the same queue from the event loop, so the file holds them in
the order the loop saw and did them, which is the order a replay needs.

:meth:`CaptureWriter.stop` drains the queue and lets the writer finish its file (BLF writes its
last container and the header with the frame count only then), so every exit path of the link
must reach it: ControllerLink.close() does, and the daemon's SIGTERM path ends in close().

A process killed before that (SIGKILL, a crash, power) leaves what reached the OS: the writer
thread hands the file to the OS every FLUSH_INTERVAL_S (BLF: it ends the open container, which
python-can otherwise keeps in memory up to 128 KiB, some 500 cycles), so a kill loses at most
that interval of frames plus the queue (measured in docs/operations.md#recordings).
`sdc-hil replay` reads such a file up to its last complete cycle.
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

import can

from sdc_hil.errors import FileError, SdcError
from sdc_hil.fileio import check_output_path
from sdc_hil.threads import below_the_loop

log = logging.getLogger(__name__)

#: Suffixes of the python-can writers we accept: both record each frame's direction.
CAPTURE_SUFFIXES = (".asc", ".blf")
#: How often the writer thread hands the file to the OS (what a SIGKILL can lose at most).
FLUSH_INTERVAL_S = 0.1
_IDLE = object()  # the queue stayed empty for a flush interval


class CaptureError(SdcError, ValueError):
    """A capture file cannot be written or read (wrong suffix, truncated, not a capture)."""


def check_capture_path(path: str | Path) -> Path:
    """The path, if python-can writes ASC or BLF for its suffix and nothing but a regular file
    is there (python-can opens it in place: a FIFO would hang the start); CaptureError if not."""
    path = Path(path)
    if path.suffix.lower() not in CAPTURE_SUFFIXES:
        raise CaptureError(f"{path}: a capture must be .asc or .blf (python-can picks the "
                           f"format from the suffix), got {path.suffix or 'no suffix'!r}")
    try:
        return check_output_path(path)
    except FileError as exc:
        raise CaptureError(str(exc)) from None


class CaptureWriter(can.Listener):
    """A can.Listener (for the Notifier: received frames) that also takes our sent frames."""

    def __init__(self, path: str | Path) -> None:
        self.path = check_capture_path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(self.path)
        except (OSError, ValueError) as exc:
            raise CaptureError(f"cannot write the capture {self.path}: {exc}") from exc
        self.frames = 0  # written to the file
        self.error: BaseException | None = None
        self._queue: queue.SimpleQueue[can.Message | None] = queue.SimpleQueue()
        self._stopped = False
        self._thread = threading.Thread(target=self._drain, name="can-capture", daemon=True)
        self._thread.start()

    # -- the event loop's side: a put, nothing else --------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        if not self._stopped:
            self._queue.put(msg)

    def on_message_sent(self, msg: can.Message) -> None:
        """A frame we sent (msg.is_rx False, its timestamp the send time)."""
        if not self._stopped:
            self._queue.put(msg)

    # -- the writer thread ---------------------------------------------------------------------
    def _drain(self) -> None:
        below_the_loop()
        flushed = time.monotonic()
        while True:
            msg: object
            try:
                msg = self._queue.get(timeout=FLUSH_INTERVAL_S)
            except queue.Empty:
                msg = _IDLE
            if msg is None:
                break
            if time.monotonic() - flushed >= FLUSH_INTERVAL_S:
                self._to_the_os()
                flushed = time.monotonic()
            if msg is _IDLE or self.error is not None:
                continue  # keep draining so the loop's puts never pile up
            assert isinstance(msg, can.Message)
            try:
                # One bus, one channel (the writer's 1). The bus's channel is a name, and the
                # writers take its trailing digits for a number: "sdc-hil-<uuid hex>" can end
                # in more digits than BLF's 16-bit channel holds. A copy: the loop shares msg.
                msg = copy.copy(msg)
                msg.channel = None
                self._writer.on_message_received(msg)
                self.frames += 1
            except Exception as exc:  # noqa: BLE001 - a full disk must not reach the loop
                # Stop writing: the file stays a complete prefix of the run, not one with holes.
                self.error = exc
                log.error("CAN capture %s stopped after %d frames: %s", self.path,
                          self.frames, exc)

    def _to_the_os(self) -> None:
        """What is written so far into the file, past python-can's and io's buffers."""
        if self.error is not None:
            return
        writer: Any = self._writer  # ASC's and BLF's writers both keep their file in .file
        try:
            if isinstance(writer, can.BLFWriter):
                # No public call ends a container early; _flush is what stop() uses.
                writer._flush()
            writer.file.flush()
        except Exception as exc:  # noqa: BLE001 - as a failed write: stop writing
            self.error = exc
            log.error("CAN capture %s stopped after %d frames: %s", self.path, self.frames, exc)

    def stop(self) -> None:
        """Write what is queued and close the file; idempotent (the Notifier calls it too)."""
        if self._stopped:
            return
        self._stopped = True
        self._queue.put(None)
        self._thread.join()
        try:
            self._writer.stop()
        except Exception as exc:  # noqa: BLE001 - reported, the caller is closing down
            self.error = self.error or exc
            log.error("CAN capture %s not closed cleanly: %s", self.path, exc)
        else:
            log.info("CAN capture: %d frames in %s", self.frames, self.path)
