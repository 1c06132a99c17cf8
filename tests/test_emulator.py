"""The emulated rig over python-can's in-process virtual bus, against a tiny controller harness.

The harness is the controller side cut to the bone: send SYNC, await the two feedback frames,
send a TORQUE_CMD. Lockstep runs are compared with a direct Plant/Encoders run of the same
seed, with the frame quantization applied by the codec itself; everything else (watchdog,
fault injection, control words) is checked on the frames that really crossed the bus.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import itertools
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
import typing
from collections.abc import Awaitable, Callable
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, TypeVar

import can
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from firmware_sim.drive import DriveConfig, DriveState
from firmware_sim.emulator import Clock, Emulator, EmulatorStats
from firmware_sim.faults import UNKNOWN_ID, FaultInjection, FaultInjector
from firmware_sim.plant import Encoders
from firmware_sim.rig import RigConfig
from firmware_sim.trace import RigTrace, TraceRecorder
from sdc_hil.bus.frames import (
    ControlWord,
    EmcyCode,
    Emergency,
    FaultCode,
    FeedbackPos,
    FeedbackVel,
    Frame,
    FrameIds,
    Heartbeat,
    LoadCommand,
    NmtState,
    Reject,
    RejectedFrameError,
    StatusBits,
    Sync,
    TorqueCommand,
    decode,
    decode_message,
    encode,
    next_counter,
)
from sdc_hil.errors import ConfigError
from sdc_hil.schema.encoders import EncoderParams
from sdc_hil.schema.load import LoadChannel, LoadKind, LoadProfile
from sdc_hil.schema.plant import PlantParams

REPO = Path(__file__).resolve().parents[1]
RIG_FILE = REPO / "config" / "rig.yaml"
TICK = 0.002  # the emulator's default tick
_channels = itertools.count()
T = TypeVar("T")


def rig_with(**changes: Any) -> RigConfig:
    """The default rig plus changes; ``drive_*`` go to the drive.

    The watchdog is relaxed to 1 s unless a test sets it: it runs on the wall clock, and a
    test process stalled for 50 ms on a loaded machine must not fault a lockstep comparison.
    The heartbeat is slowed down so it does not crowd the frames under test.
    """
    drive = {k.removeprefix("drive_"): changes.pop(k) for k in list(changes) if "drive_" in k}
    drive.setdefault("heartbeat_s", 1.0)
    drive.setdefault("watchdog_s", 1.0)
    return replace(RigConfig(), drive=DriveConfig(**drive), **changes)


class Harness:
    """Controller side of the link: the frames it sends and everything it receives."""

    def __init__(self, channel: str, ids: FrameIds) -> None:
        self.ids = ids
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.reader = can.AsyncBufferedReader()
        self.notifier = can.Notifier(
            self.bus, [self.reader], timeout=0.05, loop=asyncio.get_running_loop()
        )
        self.received: list[can.Message] = []  # every frame, in order
        self.counter = 0  # the last SYNC sent

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()

    def send(self, frame: Frame) -> None:
        arbitration_id, data = encode(frame, self.ids, clip=True)
        self.send_raw(arbitration_id, data)

    def send_raw(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> None:
        # python-can's Message defaults to a 29-bit identifier; ours are 11-bit
        self.bus.send(
            can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=is_extended_id)
        )

    def sync(self) -> int:
        self.counter = next_counter(self.counter) if self.counter else 1
        self.send(Sync(self.counter))
        return self.counter

    def command(self, word: ControlWord, torque: float = 0.0) -> None:
        self.send(TorqueCommand(torque, word, self.counter))

    async def next(self, timeout: float) -> can.Message | None:
        try:
            msg = await asyncio.wait_for(self.reader.get_message(), timeout)
        except TimeoutError:
            return None
        self.received.append(msg)
        return msg

    async def until(self, want: Callable[[Frame], bool], timeout: float = 2.0) -> Frame:
        """The next frame (valid for our node) for which ``want`` holds."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = await self.next(left)
            if msg is None:
                break
            try:
                frame = decode_message(msg, self.ids)
            except RejectedFrameError:
                continue
            if want(frame):
                return frame
        raise AssertionError(f"no such frame within {timeout} s")

    async def feedback(self, timeout: float = 2.0) -> tuple[FeedbackPos, FeedbackVel]:
        """FEEDBACK_POS then FEEDBACK_VEL answering the last SYNC sent."""
        pos = await self.until(lambda f: isinstance(f, FeedbackPos), timeout)
        vel = await self.until(
            lambda f: isinstance(f, FeedbackVel) and f.sync_counter == self.counter, timeout
        )
        assert isinstance(pos, FeedbackPos) and isinstance(vel, FeedbackVel)
        return pos, vel

    async def cycle(self, word: ControlWord, torque: float = 0.0) -> FeedbackVel:
        """One control cycle; returns the feedback the command answered."""
        self.sync()
        _, vel = await self.feedback()
        self.command(word, torque)
        return vel

    async def drain(self, quiet: float = 0.15) -> list[can.Message]:
        """Receive until the bus has been quiet for ``quiet`` s; returns everything so far."""
        while await self.next(quiet) is not None:
            pass
        return self.received


def with_rig(
    rig: RigConfig,
    body: Callable[[Harness, Emulator], Awaitable[T]],
    **emulator_options: Any,
) -> tuple[T, Emulator]:
    """Run ``body`` against an emulator on a fresh virtual channel until it returns.

    Returns what body returned and the emulator, stopped (its trace and stats are final).
    """

    async def main() -> tuple[T, Emulator]:
        channel = f"test-emulator-{next(_channels)}"
        harness = Harness(channel, rig.ids)  # first, so no frame of the emulator is missed
        emulator = Emulator(rig, can.Bus(interface="virtual", channel=channel), **emulator_options)
        stop = asyncio.Event()
        running = asyncio.create_task(emulator.run(stop))
        try:
            await asyncio.wait_for(emulator.ready.wait(), 5.0)
            return await body(harness, emulator), emulator
        finally:
            stop.set()
            await running
            harness.close()

    return asyncio.run(main())


async def eventually(condition: Callable[[], bool], timeout: float = 2.0) -> None:
    """Wait (yielding to the emulator, which runs in this loop) until ``condition()``."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.0005)


def decoded(messages: list[can.Message], ids: FrameIds) -> list[Frame]:
    out = []
    for msg in messages:
        with contextlib.suppress(RejectedFrameError):  # the tests count rejects themselves
            out.append(decode_message(msg, ids))
    return out


# --- feedback ------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_each_sync_gets_both_feedback_frames_with_its_counter() -> None:
    rig = rig_with(node_id=5)

    async def body(h: Harness, emu: Emulator) -> None:
        h.counter = 237  # across the 240 -> 1 wrap
        for _ in range(6):
            counter = h.sync()
            before = len(h.received)
            pos, vel = await h.feedback()
            ids = [m.arbitration_id for m in h.received[before:] if m.arbitration_id != 0x705]
            assert ids == [0x185, 0x285]  # POS then VEL, node 5
            assert vel.sync_counter == counter
            assert vel.status == StatusBits(0) and vel.fault_code is FaultCode.NONE
            assert (pos.motor_position, pos.link_position) == (0.0, 0.0)
        assert emu.stats.syncs == 6
        assert emu.stats.feedback_sent == 12

    with_rig(rig, body)


class DatagramBus(can.BusABC):  # type: ignore[misc]
    """One end of a Unix datagram socket pair: a bus with a file descriptor, which
    can.Notifier reads in the event loop, as it does socketcan and udp_multicast."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(channel="socketpair")
        self.sock = sock
        sock.setblocking(False)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sock.send(msg.arbitration_id.to_bytes(2, "big") + bytes(msg.data))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not select.select([self.sock], [], [], timeout)[0]:
            return None, False
        raw = self.sock.recv(16)
        return can.Message(arbitration_id=int.from_bytes(raw[:2], "big"), data=raw[2:],
                           is_extended_id=False, timestamp=time.time()), False

    def fileno(self) -> int:
        return self.sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.sock.close()


@pytest.mark.timeout(30)
def test_a_sync_with_a_newer_one_waiting_behind_it_is_taken_but_not_answered() -> None:
    """After a stall of the emulator, only the newest waiting SYNC gets an answer: the
    controller has given up on the others. Nothing here depends on timing: the frames are
    all in the socket before the emulator, which runs in this loop, gets to read them."""
    rig = rig_with(drive_heartbeat_s=0.0)
    ids = rig.ids

    async def main() -> tuple[list[int], list[int], EmulatorStats]:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        bus = DatagramBus(ours)
        emulator = Emulator(rig, DatagramBus(theirs))
        stop = asyncio.Event()
        running = asyncio.create_task(emulator.run(stop))

        def send(frame: Frame) -> None:
            arbitration_id, data = encode(frame, ids)
            bus.send(can.Message(arbitration_id=arbitration_id, data=data))

        async def answered(n: int) -> list[int]:
            counters: list[int] = []
            while len(counters) < n:
                msg = await asyncio.get_running_loop().run_in_executor(None, bus.recv, 2.0)
                assert msg is not None, f"answers {counters}, wanted {n}"
                frame = decode_message(msg, ids)
                if isinstance(frame, FeedbackVel):
                    counters.append(frame.sync_counter)
            return counters

        try:
            await asyncio.wait_for(emulator.ready.wait(), 5.0)
            for counter in (1, 2, 3):  # a backlog: no await in between
                send(Sync(counter))
                send(TorqueCommand(0.0, ControlWord.ENABLE, counter))
            send(Sync(4))
            first = await answered(1)
            send(Sync(5))
            second = await answered(1)
            return first, second, emulator.stats
        finally:
            stop.set()
            await running
            bus.shutdown()

    first, second, stats = asyncio.run(main())
    assert first == [4] and second == [5]
    assert stats.syncs == 5 and stats.superseded_syncs == 3
    assert stats.feedback_sent == 4 and stats.commands == 3
    assert stats.drive.stale_commands == 0, "the backlog's commands still met their SYNCs"


def test_a_batch_answers_its_newest_sync_only() -> None:
    channel = f"test-emulator-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        rig = rig_with(drive_heartbeat_s=0.0)
        emu = Emulator(rig, bus)

        def msg(frame: Frame) -> can.Message:
            arbitration_id, data = encode(frame, rig.ids)
            return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)

        emu.handle_batch([msg(Sync(7)), msg(Sync(8)), msg(LoadCommand(0.5, 8))])
        emu.handle_batch([msg(Sync(9))])
        got = [f.sync_counter for f in decoded(_all(listener), rig.ids)
               if isinstance(f, FeedbackVel)]
        assert got == [8, 9]
        assert len(emu.trace()) == 3, "a superseded SYNC still steps the plant and the trace"
        assert emu.stats.superseded_syncs == 1 and emu.stats.load_commands == 1
    finally:
        listener.shutdown()
        bus.shutdown()


def _all(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(msg)
    return out


@pytest.mark.timeout(30)
def test_malformed_and_foreign_frames_are_counted_not_fatal() -> None:
    rig = rig_with()

    async def body(h: Harness, emu: Emulator) -> None:
        h.send_raw(rig.ids.torque_cmd, b"\x00\x00\x0f")  # DLC 3
        h.send_raw(rig.ids.sync, b"\x01\x02")  # DLC 2
        h.send_raw(0x123, b"")  # unknown
        h.send_raw(rig.ids.torque_cmd, b"\x00\x00\x0f\x01", is_extended_id=True)
        h.send(
            Heartbeat(NmtState.OPERATIONAL)
        )  # a valid frame, but nothing for the drive to act on
        h.sync()
        await h.feedback()
        assert emu.stats.rejected == {
            Reject.DLC: 2, Reject.UNKNOWN_ID: 1, Reject.FRAME_TYPE: 1,
        }  # fmt: skip
        assert emu.drive.counters.malformed == {Reject.DLC: 1}
        assert emu.stats.ignored == 1
        assert emu.stats.syncs == 1
        assert emu.drive.state is DriveState.DISABLED

    with_rig(rig, body)


# --- lockstep against the direct run --------------------------------------------------------


def control_law(pos: FeedbackPos, vel: FeedbackVel, k: int) -> float:
    """Any deterministic function of the measurement; this one moves the joint around."""
    target = 0.2 * math.sin(2 * math.pi * 5.0 * k * 1e-3)
    return 3.0 * (target - pos.link_position) - 0.05 * vel.motor_velocity


def under_control_law(n: int) -> Callable[[Harness, Emulator],
                                           Awaitable[list[tuple[FeedbackPos, FeedbackVel]]]]:
    """n SYNCs, each answered by a command of control_law on its feedback; the feedback seen."""
    async def body(h: Harness, emu: Emulator) -> list[tuple[FeedbackPos, FeedbackVel]]:
        seen = []
        for k in range(n):
            h.sync()
            pos, vel = await h.feedback()
            seen.append((pos, vel))
            h.command(ControlWord.ENABLE, control_law(pos, vel, k))
        await eventually(lambda: emu.stats.commands == n)  # the last one is in the trace
        return seen

    return body


def quantized(frame: Frame, ids: FrameIds) -> Frame:
    arbitration_id, data = encode(frame, ids, clip=True)
    return decode(arbitration_id, data, ids)


def direct_step(enc: Encoders, x: np.ndarray, ids: FrameIds,
                k: int) -> tuple[FeedbackPos, FeedbackVel, TorqueCommand]:
    """Cycle k without a bus: the feedback the codec would carry, and control_law's command."""
    theta, theta_dot, q, q_dot = enc.measure(x)
    pos = quantized(FeedbackPos(theta, q), ids)
    vel = quantized(FeedbackVel(theta_dot, q_dot, StatusBits(0), FaultCode.NONE, 1), ids)
    assert isinstance(pos, FeedbackPos) and isinstance(vel, FeedbackVel)
    cmd = quantized(TorqueCommand(control_law(pos, vel, k), ControlWord.ENABLE, 1), ids)
    assert isinstance(cmd, TorqueCommand)
    return pos, vel, cmd


@pytest.mark.timeout(60)
@pytest.mark.parametrize("channel", [LoadChannel.LINK, LoadChannel.MOTOR])
def test_lockstep_reproduces_the_direct_plant_run(channel: LoadChannel) -> None:
    n = 300
    rig = rig_with(
        seed=7,
        encoders=EncoderParams(noise_counts=0.5, velocity_source="tracking", velocity_noise=0.02),
        load=LoadProfile(LoadKind.STEP, time=0.1, magnitude=0.8, duration=0.1, channel=channel),
        plant=PlantParams(initial_state=(0.01, 0.0, 0.0, 0.0)),
        drive_torque_limit=0.6,  # some commands are clipped by the drive
    )

    seen, emu = with_rig(rig, under_control_law(n))
    emu_trace = emu.trace()
    # The same loop without a bus: experiments/runner.py's order, the codec's quantization.
    plant, enc, ids = rig.make_plant(), rig.make_encoders(), rig.ids
    x = np.zeros((n, 4))
    u = np.zeros(n)
    load = np.zeros(n)
    for k in range(n):
        x[k] = plant.state
        pos, vel, cmd = direct_step(enc, x[k], ids, k)
        assert seen[k][1].fault_code is FaultCode.NONE, (k, seen[k][1])
        assert (pos, vel.motor_velocity, vel.link_velocity) == (
            seen[k][0], seen[k][1].motor_velocity, seen[k][1].link_velocity,
        )  # fmt: skip
        u[k] = min(max(cmd.torque, -0.6), 0.6)
        load[k] = rig.load.torque(plant.time)
        if channel is LoadChannel.LINK:
            plant.step(u[k], load[k])
        else:
            plant.step(u[k] + load[k], 0.0)
    assert np.any(np.abs(u) == 0.6) and np.any(load != 0.0)  # both effects were exercised
    assert len(emu_trace) == n
    assert_allclose(emu_trace.t, np.arange(n) * rig.ts, rtol=0, atol=1e-12)
    assert_allclose(emu_trace.x, x, rtol=0, atol=1e-12)  # same float operations: exact
    assert_allclose(emu_trace.u, u, rtol=0, atol=0)
    assert_allclose(emu_trace.load, load, rtol=0, atol=0)
    assert np.all(emu_trace.status[1:] & StatusBits.ENABLED)


@pytest.mark.timeout(60)
def test_lockstep_synchronous_drive_is_the_direct_run_one_sample_late() -> None:
    n = 100
    rig = rig_with(seed=7, drive_application="synchronous",
                   plant=PlantParams(initial_state=(0.01, 0.0, 0.0, 0.0)))

    seen, emu = with_rig(rig, under_control_law(n))
    plant, enc, ids = rig.make_plant(), rig.make_encoders(), rig.ids
    x, held = np.zeros((n, 4)), 0.0  # the command of SYNC k acts from SYNC k+1 on
    for k in range(n):
        x[k] = plant.state
        _, _, cmd = direct_step(enc, x[k], ids, k)
        plant.step(held)
        held = cmd.torque
    assert_array_equal(emu.trace().x, x)
    status = [v.status for _, v in seen]
    assert status == [StatusBits(0)] + [StatusBits.ENABLED] * (n - 1)  # enabled at SYNC 2
    assert emu.drive.counters.late_commands == emu.drive.counters.missed_commands == 0


@pytest.mark.timeout(30)
def test_load_command_overrides_the_profile() -> None:
    rig = rig_with(load=LoadProfile(LoadKind.STEP, time=0.0, magnitude=0.3))

    async def body(h: Harness, emu: Emulator) -> None:
        for k in range(6):
            h.sync()
            await h.feedback()
            if k == 2:  # acts over the period after SYNC 3, like the profile would
                h.send(LoadCommand(-1.5, h.counter))
        await eventually(lambda: emu.stats.load_commands == 1)

    _, emu = with_rig(rig, body)
    assert_array_equal(emu.trace().load, [0.3, 0.3, -1.5, -1.5, -1.5, -1.5])


# --- trace -----------------------------------------------------------------------------------


@pytest.mark.timeout(30)
def test_trace_is_saved_atomically_and_reads_back(tmp_path: Path) -> None:
    async def body(h: Harness, emu: Emulator) -> None:
        for _ in range(20):
            await h.cycle(ControlWord.ENABLE, 0.25)
        await eventually(lambda: emu.stats.commands == 20)

    _, emu = with_rig(rig_with(), body)
    path = tmp_path / "rig.npz"
    path.write_bytes(b"an older trace")
    emu.save_trace(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.npz"]  # no temp file left
    back = RigTrace.from_file(path)
    trace = emu.trace()
    assert len(back) == 20
    for name in (f.name for f in fields(RigTrace)):
        assert_array_equal(getattr(back, name), getattr(trace, name))
    assert_array_equal(back.sync_counter, np.arange(1, 21))
    assert_array_equal(back.u, np.full(20, 0.25))
    assert np.all(np.diff(back.wall) > 0)


def test_the_trace_gives_the_collector_nothing_to_walk() -> None:
    # A row per SYNC that the collector tracks made every full collection of the emulator's
    # process longer as the run went on: the rows, drive enums and all, must leave no object
    # tracked, whatever the run's length; and the rows come back as written, across blocks.
    recorder = TraceRecorder()
    n = TraceRecorder.BLOCK + 10
    gc.collect()
    before = len(gc.get_objects())
    for k in range(n):
        recorder.close(0.5 * k, -0.25 * k)
        recorder.open(1e-3 * k, 2e-3 * k, k % 240 + 1, np.full(4, float(k)),
                      StatusBits.ENABLED, FaultCode.WATCHDOG_TIMEOUT)
    gc.collect()
    assert len(gc.get_objects()) - before <= 2  # the recorder and its list of blocks
    trace = recorder.snapshot(7.0, 8.0)
    k = np.arange(n)
    assert_array_equal(trace.t, 1e-3 * k)
    assert_array_equal(trace.sync_counter, k % 240 + 1)
    assert_array_equal(trace.x, np.repeat(k[:, None], 4, axis=1).astype(float))
    assert_array_equal(trace.u, np.append(0.5 * k[1:], 7.0))  # the open row: what is held now
    assert_array_equal(trace.load, np.append(-0.25 * k[1:], 8.0))
    assert np.all(trace.status == StatusBits.ENABLED)
    assert np.all(trace.fault_code == FaultCode.WATCHDOG_TIMEOUT)


def test_trace_save_leaves_nothing_behind_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "missing-dir" / "rig.npz"
    trace = RigTrace(*(np.zeros(0) for _ in fields(RigTrace)))
    with pytest.raises(FileNotFoundError):
        trace.save(target)
    assert list(tmp_path.iterdir()) == []


# --- drive behaviour over the bus ------------------------------------------------------------


@pytest.mark.timeout(30)
def test_watchdog_zeroes_torque_latches_sends_emcy_and_needs_reset() -> None:
    watchdog = 0.05
    rig = rig_with(drive_watchdog_s=watchdog)

    async def body(h: Harness, emu: Emulator) -> None:
        for _ in range(5):
            await h.cycle(ControlWord.ENABLE, 1.0)
        last_command = time.monotonic()
        await eventually(lambda: emu.drive.applied_torque == 1.0)
        emcy = await h.until(lambda f: isinstance(f, Emergency), timeout=1.0)
        waited = time.monotonic() - last_command
        assert isinstance(emcy, Emergency)
        assert (emcy.error_code, emcy.fault_code) == (
            EmcyCode.RPDO_TIMEOUT, FaultCode.WATCHDOG_TIMEOUT,
        )  # fmt: skip
        # the window, plus one tick, plus scheduling slack of a busy 2-core VM
        assert watchdog <= waited <= watchdog + TICK + 0.025, waited
        assert emu.drive.applied_torque == 0.0
        fault_bits = StatusBits.FAULT | StatusBits.WATCHDOG_TRIPPED
        for _ in range(3):  # latched: ENABLE does not bring the torque back
            vel = await h.cycle(ControlWord.ENABLE, 1.0)
            assert (vel.status, vel.fault_code) == (fault_bits, FaultCode.WATCHDOG_TIMEOUT)
        await eventually(lambda: emu.drive.counters.ignored_in_fault == 3)
        assert emu.drive.applied_torque == 0.0
        await h.cycle(ControlWord.FAULT_RESET)
        reset = await h.until(lambda f: isinstance(f, Emergency))
        assert isinstance(reset, Emergency) and reset.error_code == EmcyCode.NO_ERROR
        vel = await h.cycle(ControlWord.ENABLE, 0.5)
        assert (vel.status, vel.fault_code) == (StatusBits(0), FaultCode.NONE)
        vel = await h.cycle(ControlWord.ENABLE, 0.5)
        assert vel.status == StatusBits.ENABLED
        assert emu.drive.applied_torque == 0.5
        assert emu.stats.faults == 1 and emu.stats.emcy_sent == 2

    with_rig(rig, body)


@pytest.mark.timeout(30)
def test_disable_quick_stop_and_fault_reset_over_the_bus() -> None:
    rig = rig_with(drive_torque_limit=2.0)

    async def body(h: Harness, emu: Emulator) -> list[StatusBits]:
        seen = []
        plan = [
            (ControlWord.ENABLE, 1.0),
            (ControlWord.ENABLE, 5.0),  # clipped to 2 N m
            (ControlWord.DISABLE, 1.0),
            (ControlWord.ENABLE, -1.0),
            (ControlWord.QUICK_STOP, 1.0),
            (ControlWord.ENABLE, 1.0),  # ignored in fault
            (ControlWord.FAULT_RESET, 0.0),
            (ControlWord.ENABLE, 0.5),
        ]
        for word, torque in plan:
            seen.append((await h.cycle(word, torque)).status)
        seen.append((await h.cycle(ControlWord.DISABLE)).status)
        emcy = [f for f in decoded(await h.drain(), h.ids) if isinstance(f, Emergency)]
        assert [(e.error_code, e.fault_code) for e in emcy] == [
            (EmcyCode.EXTERNAL, FaultCode.QUICK_STOP), (EmcyCode.NO_ERROR, FaultCode.NONE),
        ]  # fmt: skip
        return seen

    seen, emu = with_rig(rig, body)
    E, L = StatusBits.ENABLED, StatusBits.TORQUE_LIMITED
    Q, F = StatusBits.QUICK_STOP, StatusBits.FAULT
    # status in the feedback of each SYNC: the result of the command before it
    assert seen == [StatusBits(0), E, E | L, StatusBits(0), E, F | Q, F | Q, StatusBits(0), E]
    assert_array_equal(emu.trace().u, [1.0, 2.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.5, 0.0])


# --- fault injection -------------------------------------------------------------------------


async def send_syncs(h: Harness, emu: Emulator, n: int) -> list[can.Message]:
    for k in range(1, n + 1):
        h.sync()
        await eventually(lambda k=k: emu.stats.syncs == k)  # type: ignore[misc]
    return await h.drain()


@pytest.mark.timeout(30)
def test_dropped_feedback_fraction_is_as_configured() -> None:
    n, drop = 400, 0.2

    async def body(h: Harness, emu: Emulator) -> int:
        messages = await send_syncs(h, emu, n)
        return sum(m.arbitration_id in (h.ids.feedback_pos, h.ids.feedback_vel) for m in messages)

    got, emu = with_rig(rig_with(seed=3), body, faults=FaultInjection(drop=drop))
    sigma = math.sqrt(2 * n * drop * (1 - drop))  # binomial, 2 frames per SYNC
    assert abs(got - 2 * n * (1 - drop)) < 5 * sigma
    assert got == emu.stats.feedback_sent
    assert emu.stats.feedback_sent + emu.stats.feedback_dropped == 2 * n


def test_fault_decisions_repeat_with_the_seed() -> None:
    ids = FrameIds(1)
    config = FaultInjection(drop=0.3, malformed=0.3)

    def decisions(seed: int) -> list[object]:
        inj = FaultInjector(config, ids, seed)
        return [(inj.drop(), len(inj.junk(bytes(8), bytes(8)))) for _ in range(200)]

    assert decisions(1) == decisions(1)
    assert decisions(1) != decisions(2)


@pytest.mark.timeout(30)
def test_latency_delays_the_feedback() -> None:
    latency = 0.02

    async def body(h: Harness, emu: Emulator) -> list[float]:
        delays = []
        for _ in range(5):
            sent = time.time()
            h.sync()
            await h.feedback()
            # the virtual bus stamps a frame with time.time() when it is sent
            delays.append(h.received[-1].timestamp - sent)
        return delays

    delays, _ = with_rig(rig_with(), body, faults=FaultInjection(latency_ms=latency * 1e3))
    assert all(latency <= d < latency + 0.05 for d in delays), delays


@pytest.mark.timeout(30)
def test_malformed_frames_are_emitted() -> None:
    n, p = 200, 0.25

    async def body(h: Harness, emu: Emulator) -> tuple[int, int, int]:
        dlc = unknown = good = 0
        for msg in await send_syncs(h, emu, n):
            try:
                frame = decode_message(msg, h.ids)
            except RejectedFrameError as exc:
                if exc.reason is Reject.DLC:
                    assert msg.arbitration_id in (h.ids.feedback_pos, h.ids.feedback_vel)
                    dlc += 1
                else:
                    assert (exc.reason, msg.arbitration_id) == (Reject.UNKNOWN_ID, UNKNOWN_ID)
                    unknown += 1
                continue
            good += isinstance(frame, (FeedbackPos, FeedbackVel))
        return dlc, unknown, good

    (dlc, unknown, good), emu = with_rig(rig_with(), body, faults=FaultInjection(malformed=p))
    assert dlc == unknown == emu.stats.malformed_sent // 2
    assert abs(dlc - n * p) < 5 * math.sqrt(n * p * (1 - p))
    assert good == 2 * n  # the real feedback still goes out


@pytest.mark.timeout(30)
def test_silent_after_stops_every_frame() -> None:
    silent_after = 0.2
    rig = rig_with(drive_heartbeat_s=0.02)

    async def body(h: Harness, emu: Emulator) -> None:
        late: list[int] = []
        t0 = time.monotonic()
        while (elapsed := time.monotonic() - t0) < 0.5:
            counter = h.sync()
            if elapsed > silent_after + 0.05:
                late.append(counter)
            await asyncio.sleep(0.01)
        frames = decoded(await h.drain(), h.ids)
        assert any(isinstance(f, Heartbeat) for f in frames)  # it did talk before
        assert len(h.received) == emu.stats.feedback_sent + emu.stats.heartbeats_sent
        answered = {f.sync_counter for f in frames if isinstance(f, FeedbackVel)}
        assert late and not answered & set(late)
        assert emu.stats.suppressed > 0

    with_rig(rig, body, faults=FaultInjection(silent_after=silent_after))


@pytest.mark.timeout(30)
def test_heartbeat_period_on_the_bus() -> None:
    async def body(h: Harness, emu: Emulator) -> int:
        await asyncio.sleep(0.5)
        frames = decoded(await h.drain(quiet=0.01), h.ids)
        return sum(isinstance(f, Heartbeat) for f in frames)

    beats, _ = with_rig(rig_with(drive_heartbeat_s=0.05), body)
    assert 9 <= beats <= 12  # 0.5 s / 50 ms, first one at the first tick


# --- realtime clock --------------------------------------------------------------------------


def test_realtime_plant_advances_exactly_to_each_event() -> None:
    bus = can.Bus(interface="virtual", channel=f"test-emulator-{next(_channels)}")
    try:
        rig = rig_with(ts=1e-3, drive_heartbeat_s=0.0)
        emu = Emulator(rig, bus, clock=Clock.REALTIME)
        emu.tick(99.0)  # before the master's first SYNC the rig rests: no plant time passes
        assert emu.plant.time == 0.0
        arbitration_id, data = encode(Sync(1), rig.ids)
        emu.handle(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False),
                   100.0)
        times = [emu.plant.time]
        for now in (100.0025, 100.0034, 100.0041, 100.0099):
            emu.tick(now)
            times.append(emu.plant.time)
        # not whole steps: the time elapsed since the first SYNC, to the last bit
        assert times == [now - 100.0 for now in (100.0, 100.0025, 100.0034, 100.0041, 100.0099)]
        emu.tick(100.0050)  # a clock that stepped back advances nothing
        assert emu.plant.time == times[-1]
    finally:
        bus.shutdown()


@pytest.mark.timeout(30)
def test_realtime_plant_follows_the_wall_clock() -> None:
    rig = rig_with(ts=1e-3)

    async def body(h: Harness, emu: Emulator) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.3:
            await h.cycle(ControlWord.ENABLE, 0.2)
            await asyncio.sleep(0.01)
        lag = (time.monotonic() - emu._plant_start) - emu.plant.time  # type: ignore[operator]
        assert -1e-9 <= lag <= rig.ts + TICK + 0.02, lag
        trace = emu.trace()
        assert np.all(np.diff(trace.t) > 5e-3)  # several periods between SYNCs
        # Sampled exactly at each SYNC's arrival, on a clock that starts at the first SYNC.
        assert trace.t[0] == 0.0
        np.testing.assert_allclose(trace.t, trace.wall - trace.wall[0], rtol=0, atol=1e-9)

    with_rig(rig, body, clock=Clock.REALTIME)


# --- rig files -------------------------------------------------------------------------------


def test_example_rig_file_loads() -> None:
    rig = RigConfig.from_file(RIG_FILE)
    assert rig.ts == 1e-3 and rig.node_id == 1 and rig.seed == 1
    assert rig.drive == DriveConfig(torque_limit=12.0, watchdog_s=0.05, heartbeat_s=0.1)
    assert rig.encoders.velocity_source == "tracking"
    assert rig.plant == PlantParams()


def test_rig_plant_section_covers_plant_params() -> None:
    assert typing.get_type_hints(RigConfig)["plant"] is PlantParams


def test_a_rig_section_given_in_part_keeps_the_rest_of_its_default(tmp_path: Path) -> None:
    path = tmp_path / "rig.yaml"
    path.write_text("encoders: {noise_counts: 1.0}\n")
    assert RigConfig.from_file(path).encoders == replace(EncoderParams.ideal(), noise_counts=1.0)


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        ("ts: 0\n", "rig.yaml: ts: ts must be finite and > 0"),
        ("node_id: 128\n", "rig.yaml: node_id: node_id must be in 1..127"),
        ("plant: {K_m: -1}\n", "rig.yaml: plant.K_m: K_m must be finite and > 0"),
        ("plant: {initial_state: [0, 0]}\n", "rig.yaml: plant.initial_state: expected 4 values"),
        ("plant: {coulomb_motor: 5}\n", "rig.yaml: plant: motor friction too stiff"),
        ("encoders: {velocity_source: pll}\n", "rig.yaml: encoders.velocity_source:"),
        ("load: {kind: ramp}\n", "rig.yaml: load.kind: 'ramp' is not one of: none, step"),
        ("load: {duration: -1}\n", "rig.yaml: load.duration: duration must be >= 0"),
        ("drive: {watchdog_s: 0}\n", "rig.yaml: drive.watchdog_s: watchdog_s must be"),
        ("torque_limit: 3\n", "rig.yaml: torque_limit: unknown key"),
        ("- 1\n", "rig.yaml: expected a mapping at the top"),
    ],
)
def test_bad_rig_files_name_file_and_key(tmp_path: Path, yaml_text: str, message: str) -> None:
    path = tmp_path / "rig.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ConfigError) as info:
        RigConfig.from_file(path)
    assert str(info.value).removeprefix(f"{tmp_path}/").startswith(message), str(info.value)


# --- python -m firmware_sim ------------------------------------------------------------------


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "firmware_sim", *args],
        capture_output=True, text=True, timeout=timeout, cwd=REPO,
    )  # fmt: skip


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "args",
    [
        ["--rig", "no-such-rig.yaml"],
        ["--rig", "BAD"],
        ["--rig", str(RIG_FILE), "--drop", "2"],
        ["--rig", str(RIG_FILE), "--clock", "sometimes"],
        ["--rig", str(RIG_FILE), "--duration", "0"],
        ["--rig", str(RIG_FILE), "--trace", "/no/such/dir/t.npz"],
        ["--interface", "virtual"],
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path, args: list[str]) -> None:
    if "BAD" in args:
        bad = tmp_path / "bad.yaml"
        bad.write_text("plant: {J_m: -1}\n")
        args = [str(bad) if a == "BAD" else a for a in args]
    result = run_cli(*args)
    assert result.returncode == 2, result.stderr
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("firmware_sim: error: "), result.stderr


@pytest.mark.timeout(120)
def test_cli_runs_for_a_duration_and_writes_the_trace(tmp_path: Path) -> None:
    trace = tmp_path / "out.npz"
    result = run_cli(
        "--rig", str(RIG_FILE), "--interface", "virtual", "--channel", "cli-test",
        "--duration", "0.5", "--trace", str(trace),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    ready, stopped = result.stdout.splitlines()
    assert ready == "READY"
    assert json.loads(stopped.removeprefix("STOPPED ")) == {
        "state": "disabled", "applied_torque": 0.0, "fault": "NONE"}
    assert "Traceback" not in result.stderr
    assert len(RigTrace.from_file(trace)) == 0  # nobody sent a SYNC on the virtual bus


@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_stops_cleanly_on_a_signal(tmp_path: Path, sig: signal.Signals) -> None:
    trace = tmp_path / "out.npz"
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--rig", str(RIG_FILE), "--interface", "virtual",
         "--trace", str(trace)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "READY\n"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    assert trace.exists() and "Traceback" not in err


PARENT = """
import sys, time
from pathlib import Path
from firmware_sim.emulator import Clock
from sdc_hil.bus.emulated import EmulatorProcess
from sdc_hil.bus.session import BusChannel
emu = EmulatorProcess(Path(sys.argv[1]), BusChannel("virtual", "orphan-test"), Clock.LOCKSTEP,
                      Path(sys.argv[2]))
emu.wait_ready(120)
print(emu.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.timeout(300)
def test_an_emulator_process_ends_with_the_controller_that_started_it(tmp_path: Path) -> None:
    """A controller killed by SIGKILL (no chance to stop its emulator) leaves none behind:
    the emulator process takes its parent's end as SIGTERM (--parent-pid)."""
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(RIG_FILE),
                               str(tmp_path / "trace.npz")], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:  # gone, or a zombie its new parent has not reaped yet
            if Path(f"/proc/{child}/stat").read_text().split(") ")[1][0] == "Z":
                break
        except (FileNotFoundError, ProcessLookupError):
            break
        time.sleep(0.05)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the emulator outlived the controller that started it")
    assert (tmp_path / "trace.npz").exists(), "it stopped as on SIGTERM: trace written"
