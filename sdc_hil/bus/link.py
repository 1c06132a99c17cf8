"""The controller's end of the bus: send SYNC and torque commands, collect one cycle's feedback.

Receiving goes through python-can's own machinery, `can.Notifier(bus, [reader], loop=...)`
with an `AsyncBufferedReader` (add_reader() on socketcan, a thread on `virtual`). Every frame
is validated by the codec; a rejected frame is counted by reason and never reaches the
controller.

With a capture path every frame on the bus, received and sent, goes to an ASC or BLF file
through python-can's log writers (sdc_hil/bus/capture.py); `sdc-hil replay` re-runs the controller
on it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from sdc_hil.errors import BusError, FrameError

from .capture import CaptureWriter
from .frames import (
    ControlWord,
    Emergency,
    FeedbackPos,
    FeedbackVel,
    Frame,
    FrameIds,
    Heartbeat,
    Reject,
    RejectCounters,
    RejectedFrameError,
    StatusBits,
    decode_message,
    encode_sync,
    encode_torque_command,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Feedback:
    """One cycle's measurement: [theta, theta_dot, q, q_dot] and the drive's status."""

    x: np.ndarray
    status: StatusBits
    fault_code: int
    received_ns: int


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """can.Bus from configuration; a bus that will not open is a clear error, not a traceback."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


class ControllerLink:
    def __init__(self, bus: can.BusABC, ids: FrameIds, loop: asyncio.AbstractEventLoop,
                 capture: Path | None = None) -> None:
        self.bus = bus
        self.ids = ids
        self.reader = can.AsyncBufferedReader()
        # Opened before the Notifier: a capture path that cannot be written fails here, before
        # a receive thread exists that would have to be stopped.
        self.capture = CaptureWriter(capture) if capture is not None else None
        listeners: list[can.Listener] = [self.reader]
        if self.capture is not None:
            listeners.append(self.capture)  # after the reader: the same message, the same call
        # A short receive timeout: stop() joins the receive thread of thread-based buses
        # (virtual) and blocks the event loop for up to that long.
        self.notifier = can.Notifier(bus, listeners, timeout=0.05, loop=loop)
        self.rejects = RejectCounters()
        self.emergencies: list[Emergency] = []
        self.last_heartbeat: Heartbeat | None = None
        self.send_errors = 0
        self._pos: FeedbackPos | None = None  # of the wait in progress

    def _send(self, arbitration_id: int, data: bytes) -> bool:
        msg = can.Message(timestamp=time.time(), arbitration_id=arbitration_id, data=data,
                          is_extended_id=False, is_rx=False)
        try:
            self.bus.send(msg, timeout=0)
        except can.CanError as exc:  # a full tx queue or a bus-off: count it, the loop goes on
            self.send_errors += 1
            log.debug("send %#x failed: %s", arbitration_id, exc)
            return False
        if self.capture is not None:
            # Our own frames are logged here rather than by opening the bus with
            # receive_own_messages=True: an echo would put two frames per cycle more through
            # the reader and the codec on the control path, only to be ignored there, and
            # would reach the file in bus order instead of the order the loop acted in.
            # Only frames the bus took are logged: the capture shows what was on the bus.
            self.capture.on_message_sent(msg)
        return True

    def send_sync(self, counter: int) -> bool:
        return self._send(self.ids.sync, encode_sync(counter))

    def send_torque(self, torque: float, control: ControlWord, counter: int) -> bool:
        return self._send(self.ids.torque_cmd,
                          encode_torque_command(torque, control, counter, clip=True))

    async def feedback(self, counter: int, timeout_s: float) -> Feedback | None:
        """The FEEDBACK_POS + FEEDBACK_VEL pair answering SYNC `counter`; None at the deadline.

        At the deadline the frames already received are still read (without waiting): a
        sample in hand is used. This also makes the wait's view exact in a capture: the frames
        logged between this cycle's SYNC and its command are the frames this wait read.
        """
        self._pos = None
        try:
            # One deadline for the whole wait: a wait_for per frame would cost a task each.
            async with asyncio.timeout(timeout_s):
                while True:
                    done, fb = self._take(await self.reader.get_message(), counter)
                    if done:
                        return fb
        except TimeoutError:
            pass
        buffer = self.reader.buffer
        while not buffer.empty():
            done, fb = self._take(buffer.get_nowait(), counter)
            if done:
                return fb
        return None

    def _take(self, msg: can.Message, counter: int) -> tuple[bool, Feedback | None]:
        """One received frame of the wait for SYNC `counter`: (wait over?, its sample)."""
        frame = self._decode(msg)
        if isinstance(frame, FeedbackPos):
            self._pos = frame
        elif isinstance(frame, FeedbackVel):
            if frame.sync_counter != counter:
                self.rejects.record(RejectedFrameError(
                    Reject.SEQUENCE, f"feedback for SYNC {frame.sync_counter}, want {counter}"))
                return False, None
            pos = self._pos
            if pos is None:  # its position frame was lost: an incomplete sample
                self.rejects.record(RejectedFrameError(
                    Reject.SEQUENCE, f"velocity without position for SYNC {counter}"))
                return True, None
            x = np.array([pos.motor_position, frame.motor_velocity,
                          pos.link_position, frame.link_velocity])
            return True, Feedback(x, frame.status, int(frame.fault_code), time.monotonic_ns())
        return False, None

    def _decode(self, msg: can.Message) -> Frame | None:
        """The frame, or None for a rejected one; emergencies and heartbeats are kept here."""
        try:
            frame = decode_message(msg, self.ids)
        except FrameError as exc:
            self.rejects.record(exc)
            return None
        if isinstance(frame, Emergency):
            self.emergencies.append(frame)
            log.warning("drive emergency: %s (code %#06x)", frame.fault_code.name,
                        frame.error_code)
        elif isinstance(frame, Heartbeat):
            self.last_heartbeat = frame
        # SYNC, commands and load frames of other senders are not for us: ignored by the caller.
        return frame

    def close(self) -> None:
        """Stop receiving; write and close the capture whatever happened before."""
        try:
            self.notifier.stop()  # also stops its listeners, the capture among them
        finally:
            if self.capture is not None:
                self.capture.stop()  # idempotent: a no-op if the Notifier got to it
