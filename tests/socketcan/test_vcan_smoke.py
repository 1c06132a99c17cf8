"""Smoke test of the kernel SocketCAN path: two processes exchange real frames over vcan0.

A child process (``python -u``) opens ``can.Bus(interface="socketcan", channel="vcan0")`` and
echoes every request frame back, bit-inverted, under another identifier. This process sends 200
requests one at a time and checks every echo. The frames go through the kernel (CAN_RAW
sockets in two processes), not through python-can's in-process ``virtual`` bus.

Runs wherever vcan0 exists; here that is inside ``tools/vcan-vm`` (software emulation, so
Python is 100-400x slower than on the host: the timeouts below are generous on purpose).
"""

from __future__ import annotations

import os
import queue
import statistics
import subprocess
import sys
import threading
import time

import can
import pytest

VCAN_CHANNEL = "vcan0"  # the conftest skips this module's tests when it is missing
# 29-bit identifiers, so nothing else on a shared vcan0 (the project's 11-bit CANopen-style
# traffic) is taken for ours, and ours for theirs.
REQUEST_ID = 0x1ABC0001
ECHO_ID = 0x1ABC0002
QUIT_ID = 0x1ABC00FF
N_FRAMES = 200

READY_TIMEOUT_S = 240.0  # child start + `import can` took 3-20 s in the VM
ECHO_TIMEOUT_S = 30.0  # one round trip took ~2 ms median, ~10 ms worst in the VM
EXIT_TIMEOUT_S = 120.0

ECHO_CHILD = r"""
import sys

import can

channel = sys.argv[1]
request_id, echo_id, quit_id = (int(a, 0) for a in sys.argv[2:5])
filters = [
    {"can_id": i, "can_mask": 0x1FFFFFFF, "extended": True} for i in (request_id, quit_id)
]
bus = can.Bus(interface="socketcan", channel=channel, can_filters=filters)
echoed = 0
try:
    print("READY", flush=True)  # only now is a frame sent to us not lost
    while True:
        msg = bus.recv(timeout=300.0)
        if msg is None:
            print("IDLE-TIMEOUT", flush=True)
            sys.exit(3)
        if msg.arbitration_id == quit_id:
            break
        reply = bytes(b ^ 0xFF for b in msg.data)
        bus.send(can.Message(arbitration_id=echo_id, is_extended_id=True, data=reply))
        echoed += 1
finally:
    bus.shutdown()
print(f"DONE {echoed}", flush=True)
"""


def _ext_filter(can_id: int) -> can.typechecking.CanFilters:
    return [{"can_id": can_id, "can_mask": 0x1FFFFFFF, "extended": True}]


class _Lines:
    """Collects a child's output lines on a thread, so waits can time out."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self._queue: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _pump(self, stream) -> None:  # type: ignore[no-untyped-def]
        for line in stream:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, wanted: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._queue.get(timeout=left)
            except queue.Empty:
                return False
            if line is None:  # EOF: the child died
                return False
            self.seen.append(line)
            if line == wanted:
                return True
        return False

    def drain(self, timeout: float = 5.0) -> list[str]:
        self._thread.join(timeout)
        while True:
            try:
                line = self._queue.get_nowait()
            except queue.Empty:
                return self.seen
            if line is not None:
                self.seen.append(line)

    def text(self) -> str:
        return "\n".join(self.seen) or "(no output)"


@pytest.mark.socketcan
@pytest.mark.timeout(900)
def test_echo_200_frames_between_two_processes_over_vcan0() -> None:
    # Our bus is open (and filtering for echoes) before the child can send anything.
    with can.Bus(
        interface="socketcan", channel=VCAN_CHANNEL, can_filters=_ext_filter(ECHO_ID)
    ) as bus:
        child = subprocess.Popen(
            [
                sys.executable,
                "-u",
                "-c",
                ECHO_CHILD,
                VCAN_CHANNEL,
                hex(REQUEST_ID),
                hex(ECHO_ID),
                hex(QUIT_ID),
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        lines = _Lines(child)
        try:
            t_start = time.monotonic()
            assert lines.wait_for("READY", READY_TIMEOUT_S), (
                f"echo child not ready within {READY_TIMEOUT_S:.0f} s "
                f"(exit code {child.poll()}); its output:\n{lines.text()}"
            )
            t_ready = time.monotonic() - t_start

            rtts: list[float] = []
            for i in range(N_FRAMES):
                payload = i.to_bytes(2, "big") + os.urandom(6)
                t0 = time.perf_counter()
                bus.send(can.Message(arbitration_id=REQUEST_ID, is_extended_id=True, data=payload))
                echo = bus.recv(timeout=ECHO_TIMEOUT_S)
                rtts.append(time.perf_counter() - t0)
                assert echo is not None, (
                    f"no echo of frame {i} within {ECHO_TIMEOUT_S:.0f} s "
                    f"(child exit code {child.poll()}); child output:\n{lines.text()}"
                )
                assert echo.arbitration_id == ECHO_ID and echo.is_extended_id, echo
                assert not echo.is_error_frame and not echo.is_remote_frame, echo
                assert bytes(echo.data) == bytes(b ^ 0xFF for b in payload), (i, echo)

            bus.send(can.Message(arbitration_id=QUIT_ID, is_extended_id=True, data=b""))
            rc = child.wait(timeout=EXIT_TIMEOUT_S)
            out = lines.drain()
            assert rc == 0, f"echo child exited {rc}; output:\n{lines.text()}"
            assert f"DONE {N_FRAMES}" in out, lines.text()
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(timeout=30)
            if child.stdout is not None:
                child.stdout.close()

    ms = sorted(r * 1e3 for r in rtts)
    print(
        f"vcan0 echo: child ready after {t_ready:.1f} s; {N_FRAMES} round trips, "
        f"median {statistics.median(ms):.2f} ms, p95 {ms[int(0.95 * len(ms)) - 1]:.2f} ms, "
        f"max {ms[-1]:.2f} ms"
    )
