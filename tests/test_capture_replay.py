"""CAN captures of a live run (python-can's BLF and ASC writers) and `sdc-hil replay` on them.

A lockstep closed loop over the virtual bus with the emulator writes the capture; python-can
reads it back; the replay re-runs a fresh controller on the captured measurements and must
give the live loop what it gave: the same measured-angle metrics and the same torques.

The replay is deterministic, so the tolerances are tight (the observed agreement is in
docs/testing.md): metrics rel 1e-9, torques within one LSB (1 mN m) in at least 99 % of cycles,
as the acceptance asks.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest
from can.io.blf import FILE_HEADER_STRUCT

from firmware_sim.drive import DriveConfig
from firmware_sim.faults import FaultInjection
from sdc_hil.bus.capture import CaptureError, CaptureWriter
from sdc_hil.bus.emulated import rig_of
from sdc_hil.bus.frames import FrameIds
from sdc_hil.cli import main
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import SdcError
from sdc_hil.experiments.bus_runner import BusRun, run_on_bus
from sdc_hil.experiments.metrics import METRICS, compute
from sdc_hil.experiments.replay import (
    TORQUE_LSB,
    Replay,
    period_index,
    read_capture,
    read_capture_file,
    read_messages,
    replay_capture,
    replay_metrics,
)
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.runtime.loop import ControlLoop, LoopSettings
from sdc_hil.schema.scenario import Scenario, scenario_dir
from tests.harness import emulated

pytestmark = pytest.mark.timeout(240)

IDS = FrameIds(1)
METRIC_RTOL, METRIC_ATOL = 1e-9, 1e-12  # the same decoded frames, the same controller
MIN_AGREEMENT = 0.99  # fraction of cycles whose replayed torque is within one LSB


def live_metrics(s: Scenario, b: BusRun, n: int) -> dict[str, float | None]:
    """The live run's metrics on the measured angles: from its loop record."""
    rec = b.loop.record
    tr = dataclasses.replace(b.trace, t=rec.t[:n], reference=rec.reference[:n], x=rec.x[:n],
                             u=rec.u[:n])
    return compute(s, tr)


def assert_replays_live_run(s: Scenario, b: BusRun, r: Replay) -> None:
    n = r.steps
    rec = b.loop.record
    assert n == (b.loop.fault_cycle if b.loop.fault_cycle is not None else b.loop.cycles)
    # The replay saw the samples the live loop saw, and predicted where it predicted.
    np.testing.assert_array_equal(r.valid, rec.valid[:n])
    assert r.captured.rejects == b.loop.rejects  # and rejected the frames it rejected
    np.testing.assert_allclose(r.t, rec.t[:n], rtol=0, atol=0)
    np.testing.assert_allclose(r.x, rec.x[:n], rtol=1e-12, atol=1e-12)
    # Torques: the live loop's own floats, and the captured (quantized) commands.
    np.testing.assert_allclose(r.u, rec.u[:n], rtol=1e-9, atol=1e-9)
    assert r.agreement.cycles == n
    assert r.agreement.within_lsb >= MIN_AGREEMENT
    assert r.agreement.max_abs_diff <= TORQUE_LSB / 2 + 1e-12  # the quantization, no more
    live, replayed = live_metrics(s, b, n), replay_metrics(s, r)
    for key in METRICS:
        if live[key] is None:
            assert replayed[key] is None, key
        else:
            assert replayed[key] is not None, key
            np.testing.assert_allclose(replayed[key], live[key], rtol=METRIC_RTOL,
                                       atol=METRIC_ATOL, err_msg=key)


def emulator_count(b: BusRun, what: str) -> int:
    m = re.search(rf"{what} (\d+)", b.emulator_stats)
    assert m is not None, (what, b.emulator_stats)
    return int(m.group(1))


# --- a lockstep run, captured as BLF and as ASC --------------------------------------------


@pytest.fixture(scope="module", params=["blf", "asc"])
def lockstep(request: pytest.FixtureRequest,
             tmp_path_factory: pytest.TempPathFactory) -> tuple[Scenario, BusRun, Path]:
    s = dataclasses.replace(load_named("table2_group1", trials=None), trials=1)
    path = tmp_path_factory.mktemp("capture") / f"run.{request.param}"
    return s, run_on_bus(s, "sdc_mpc", s.seed, capture=path), path


def test_python_can_reads_every_frame_of_the_capture_back(
        lockstep: tuple[Scenario, BusRun, Path]) -> None:
    s, b, path = lockstep
    messages = list(can.LogReader(path))
    by_kind = Counter((m.arbitration_id, m.is_rx) for m in messages)
    cycles = b.loop.cycles
    # (A loaded machine may stall the loop past the drive's 50 ms watchdog: a safe stop. The
    # loop still sends SYNC and a DISABLE every cycle and the drive still answers, so the
    # counts hold; the replay then covers the cycles before it.)
    assert cycles == s.steps
    # Sent by us (Tx): in lockstep the answered startup SYNC is cycle 0's, and the final
    # DISABLE follows the last cycle.
    assert by_kind[(IDS.sync, False)] == cycles
    assert by_kind[(IDS.torque_cmd, False)] == cycles + 1
    # ... which is exactly what the emulator received.
    sent = by_kind[(IDS.sync, False)] + by_kind[(IDS.torque_cmd, False)]
    assert sent == emulator_count(b, "received")
    # Received (Rx): both feedback frames of every SYNC, and the emulator's heartbeats.
    assert by_kind[(IDS.feedback_pos, True)] == by_kind[(IDS.feedback_vel, True)] == cycles
    assert 2 * cycles == emulator_count(b, "feedback sent")
    assert 0 < by_kind[(IDS.heartbeat, True)] <= emulator_count(b, "heartbeats")
    assert set(by_kind) <= {(IDS.sync, False), (IDS.torque_cmd, False), (IDS.feedback_pos, True),
                            (IDS.feedback_vel, True), (IDS.heartbeat, True), (IDS.emcy, True)}
    assert by_kind[(IDS.emcy, True)] == emulator_count(b, "emcy")
    assert len(messages) == sum(by_kind.values())
    assert all(not m.is_extended_id and not m.is_error_frame for m in messages)
    assert len(read_messages(path)) == len(messages)  # and the replay's reader agrees


def test_replay_reproduces_the_live_run(lockstep: tuple[Scenario, BusRun, Path]) -> None:
    s, b, path = lockstep
    r = replay_capture(path, s, "sdc_mpc")
    assert not r.captured.paced and r.captured.cycles == b.loop.cycles
    assert r.disabled_from == b.loop.fault_cycle and r.ramp_from is None
    assert r.agreement.over_lsb == 0  # lockstep: every cycle within one LSB
    assert_replays_live_run(s, b, r)
    if r.disabled_from is None:
        m = replay_metrics(s, r)
        assert m["mad"] is not None and m["settling_time"] is not None  # the load step is in


def test_replay_cli_reports_the_metrics_and_agreement(
        lockstep: tuple[Scenario, BusRun, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    s, b, path = lockstep
    out = tmp_path / "replay.json"
    assert main(["replay", str(path), "--scenario", s.name, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tracking (measured): rmse" in text and "torque agreement" in text
    data = json.loads(out.read_text())
    assert data["cycles"] == b.loop.cycles and data["missed"] == 0
    assert data["agreement"]["within_lsb"] == 1.0
    assert data["steps"] == (b.loop.fault_cycle or b.loop.cycles)
    rmse = live_metrics(s, b, data["steps"])["rmse"]
    assert rmse is not None
    np.testing.assert_allclose(data["metrics"]["rmse"], rmse, rtol=METRIC_RTOL)


# --- the prediction path and late frames -----------------------------------------------------


def test_replay_predicts_through_dropped_feedback_as_the_loop_did(tmp_path: Path) -> None:
    s = load_named("table1_limit_0.50", trials=None)
    # A lost frame is known lost when the wait ends: 0.1 s, above a loaded host's stalls, so
    # the misses are the drops, not the host's speed (tests/test_bus_runner.py, the same).
    settings = LoopSettings(period_s=s.ts, lockstep=True, lockstep_timeout_s=0.1,
                            watchdog_cycles=50)
    path = tmp_path / "drop.blf"
    b = run_on_bus(s, "sdc_mpc", s.seed, settings=settings, faults=FaultInjection(drop=0.05),
                   cycles=1500, capture=path)
    r = replay_capture(path, s, "sdc_mpc")
    misses = int(np.count_nonzero(~r.valid))
    assert misses > 50  # p ~ 0.0975 per cycle: the prediction path was taken, many times
    assert_replays_live_run(s, b, r)


def test_malformed_frames_in_the_capture_are_rejected_as_the_link_rejected_them(
        tmp_path: Path) -> None:
    s = load_named("table2_group1", trials=None)
    path = tmp_path / "junk.asc"
    b = run_on_bus(s, "sdc_mpc", s.seed, faults=FaultInjection(malformed=0.2), cycles=500,
                   capture=path)
    r = replay_capture(path, s, "sdc_mpc")
    assert sum(r.captured.rejects.values()) >= 2 * 0.1 * 500  # two junk frames per junk cycle
    assert_replays_live_run(s, b, r)


def test_feedback_arriving_at_the_deadline_is_replayed_as_the_loop_saw_it(
        tmp_path: Path) -> None:
    """Frames delayed to about the feedback deadline: some are in time, some are not, and a
    frame may arrive while the loop handles its deadline. The capture's order is the loop's,
    so the replay takes exactly the samples the loop took (ControllerLink.feedback)."""
    s = load_named("table2_group1", trials=None)
    settings = LoopSettings(period_s=s.ts, lockstep=True, lockstep_timeout_s=0.005,
                            watchdog_cycles=100_000)
    path = tmp_path / "late.asc"
    b = run_on_bus(s, "sdc_mpc", s.seed, settings=settings,
                   faults=FaultInjection(drop=0.02, latency_ms=4.0), cycles=400, capture=path)
    r = replay_capture(path, s, "sdc_mpc")
    assert 0 < np.count_nonzero(~r.valid) < r.steps  # a mix of samples and misses
    assert_replays_live_run(s, b, r)


def test_a_stopped_run_is_replayed_with_its_stop_ramp(tmp_path: Path) -> None:
    s = load_named("table2_group1", trials=None)
    # The drive's watchdog runs on the wall clock: at 50 ms a loaded host once faulted the
    # drive before the stop, and a disabled drive has no ramp to replay.
    rig = rig_of(s, s.seed, drive=DriveConfig(watchdog_s=1.0))
    path = tmp_path / "stopped.blf"
    settings = LoopSettings(period_s=s.ts, lockstep=True, stop_ramp_s=0.05)

    async def main() -> ControlLoop:
        async with emulated(rig, capture=path) as session:  # lockstep
            assert session.emulated is not None
            emulator = session.emulated.emulator
            loop = ControlLoop(session.link, scenario_controller(s, "sdc_mpc"),
                               lambda t: float(s.reference(t)), settings, cycles=100_000)
            stop = asyncio.Event()
            task = asyncio.create_task(loop.run(stop))
            while emulator.plant.time < 0.5:  # in motion
                await asyncio.sleep(0.01)
            stop.set()  # what the daemon does on SIGTERM
            await task
        return loop

    loop = asyncio.run(main())
    r = replay_capture(path, s, "sdc_mpc", stop_ramp_s=0.05)
    n_ramp = settings.ramp_cycles
    assert r.ramp_from is not None and r.steps - r.ramp_from == n_ramp
    assert r.u[-1] == 0.0 and r.agreement.over_lsb == 0
    np.testing.assert_allclose(r.u, loop.record.u[: r.steps], rtol=1e-9, atol=1e-9)


# --- bad captures ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_captures(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    s = load_named("table2_group1", trials=None)
    d = tmp_path_factory.mktemp("short")
    paths = {}
    for suffix in ("blf", "asc"):
        paths[suffix] = d / f"short.{suffix}"
        run_on_bus(s, "sdc_mpc", s.seed, cycles=800, capture=paths[suffix])
    return paths


def _bad_files(short: dict[str, Path], d: Path) -> dict[str, tuple[Path, str]]:
    blf = short["blf"].read_bytes()
    files = {
        "truncated blf": ("cut.blf", blf[: len(blf) // 2], "truncated capture"),
        "blf cut after its header": ("head.blf", blf[:100], "truncated capture"),
        "blf cut in its header": ("head2.blf", blf[:50], "not a readable BLF capture"),
        "garbage blf": ("junk.blf", os.urandom(4096), "not a readable BLF capture"),
        "garbage asc": ("junk.asc", bytes(range(256)) * 8, "not a readable ASC capture"),
        "text asc": ("text.asc", b"no frames here\n", "no CAN frames"),
        "empty blf": ("empty.blf", b"", "not a readable BLF capture"),
    }
    out = {}
    for name, (fname, data, message) in files.items():
        (d / fname).write_bytes(data)
        out[name] = (d / fname, message)
    out["missing"] = (d / "missing.blf", "no such capture file")
    out["wrong suffix"] = (d / "run.csv", "must be .asc or .blf")
    return out


BAD = ["truncated blf", "blf cut after its header",
       "blf cut in its header", "garbage blf", "garbage asc", "text asc", "empty blf", "missing",
       "wrong suffix"]


@pytest.mark.parametrize("kind", BAD)
def test_a_bad_capture_is_a_clear_error(kind: str, short_captures: dict[str, Path],
                                        tmp_path: Path) -> None:
    path, message = _bad_files(short_captures, tmp_path)[kind]
    with pytest.raises(CaptureError, match=message) as info:
        read_capture(path)
    assert isinstance(info.value, SdcError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize("kind", BAD)
def test_the_cli_turns_a_bad_capture_into_one_line_and_exit_2(
        kind: str, short_captures: dict[str, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    path, message = _bad_files(short_captures, tmp_path)[kind]
    assert main(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sdc-hil: error: ") and message in err


def _never_closed(short: dict[str, Path], d: Path) -> dict[str, Path]:
    """Captures whose writer was killed: what reached the disk, cut anywhere."""
    blf, asc = short["blf"].read_bytes(), short["asc"].read_bytes()
    # An ASC without its end line: cut at a line's end, and inside a frame line right after
    # its direction (python-can cannot parse that last line).
    files = {"asc cut at a line": ("cut.asc", asc[: asc.index(b"\n", len(asc) // 2) + 1]),
             "asc cut mid-line": ("mid.asc", asc[: asc.index(b"Rx", len(asc) // 2) + 2])}
    out = {}
    for name, (fname, data) in files.items():
        (d / fname).write_bytes(data)
        out[name] = d / fname
    # A BLF whose writer never stopped has no frame count in its header: rewrite the closed
    # one's header as the writer left it while running (count 0), cut inside a container.
    size = FILE_HEADER_STRUCT.size
    header = list(FILE_HEADER_STRUCT.unpack(blf[:size]))
    header[12] = 0  # object_count, as python-can's BLFWriter writes it at its start
    killed = d / "killed.blf"
    killed.write_bytes(FILE_HEADER_STRUCT.pack(*header) + blf[size: len(blf) * 2 // 3])
    out["blf never closed"] = killed
    return out


@pytest.mark.parametrize("kind", ["asc cut at a line", "asc cut mid-line", "blf never closed"])
def test_a_capture_never_closed_is_read_to_its_last_complete_cycle(
        kind: str, short_captures: dict[str, Path], tmp_path: Path) -> None:
    """Issue 13, class 6: a killed daemon's capture replays (post-mortem), up to the last
    command on disk, and its cycles are the closed capture's first ones, frame for frame."""
    path = _never_closed(short_captures, tmp_path)[kind]
    full = read_capture(short_captures[path.suffix[1:]])
    cut = read_capture(path)
    assert not cut.closed and full.closed
    assert 0 < cut.cycles < full.cycles
    n = cut.cycles
    np.testing.assert_array_equal(cut.counter, full.counter[:n])
    np.testing.assert_array_equal(cut.torque, full.torque[:n])
    np.testing.assert_array_equal(cut.valid, full.valid[:n])
    s = load_named("table2_group1", trials=None)
    r = replay_capture(path, s)
    assert r.steps == n and r.agreement.over_lsb == 0


def test_a_blf_writer_left_running_reaches_the_disk_within_its_flush_interval(
        tmp_path: Path) -> None:
    """What a SIGKILL leaves: the file as the OS has it while the writer still runs. Every
    frame put more than FLUSH_INTERVAL_S ago is in it (polled, no assumption of speed)."""
    path = tmp_path / "running.blf"
    w = CaptureWriter(path)
    try:
        for i in range(2000):  # far less than python-can's 128 KiB container
            w.on_message_received(can.Message(timestamp=1.0 + i * 1e-4, arbitration_id=0x181,
                                              data=bytes(8), is_extended_id=False))
        deadline = time.monotonic() + 60
        while True:
            copy = tmp_path / "copy.blf"
            copy.write_bytes(path.read_bytes())
            with contextlib.suppress(CaptureError):
                messages, closed = read_capture_file(copy)
                if len(messages) == 2000:
                    break
            assert time.monotonic() < deadline, "the frames never reached the disk"
            time.sleep(0.05)
        assert not closed
    finally:
        w.stop()
    messages, closed = read_capture_file(path)
    assert closed and len(messages) == 2000  # stopped: closed, its header counts them


def test_a_demo_capture_path_with_another_suffix_is_refused_before_anything_runs(
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["demo", "--capture", "out/run.trc"])
    assert info.value.code == 2 and "must be .asc or .blf" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", ["blf", "asc"])
def test_capture_writer_stop_is_idempotent_and_the_file_complete(suffix: str,
                                                                 tmp_path: Path) -> None:
    path = tmp_path / f"w.{suffix}"
    w = CaptureWriter(path)
    for i in range(100):
        # A virtual bus names its channel; one ending in many digits once broke BLF's
        # 16-bit channel field (python-can reads the trailing digits as the number).
        w.on_message_received(can.Message(timestamp=float(i), arbitration_id=0x181,
                                          data=bytes(8), is_extended_id=False,
                                          channel=f"sdc-hil-{10**12 + i}"))
    w.stop()
    w.stop()  # the Notifier and ControllerLink.close() both call it
    w.on_message_received(can.Message(arbitration_id=0x181, data=bytes(8)))  # after: ignored
    assert w.frames == 100 and w.error is None
    assert len(list(can.LogReader(path))) == 100


# --- a capture survives an interrupted run; replay needs no firmware_sim --------------------


def test_an_interrupted_demo_leaves_a_complete_capture(tmp_path: Path) -> None:
    path = tmp_path / "demo.blf"
    log = (tmp_path / "demo.log").open("w")  # a file: a full pipe would stall the demo
    proc = subprocess.Popen(
        # No safe stop from a stall of a loaded machine: the capture after Ctrl-C is under test.
        [sys.executable, "-m", "sdc_hil.cli", "demo", "--seconds", "60", "--virtual",
         "--watchdog-cycles", "1000000", "--capture", str(path), "--plot", "", "--json", ""],
        stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120  # a loaded CI machine starts slowly
        # Running: BLF containers (thousands of frames each) reach the disk as it goes.
        while not (path.exists() and path.stat().st_size > 1000):
            assert proc.poll() is None, (tmp_path / "demo.log").read_text()
            assert time.monotonic() < deadline, "no frames on disk after 120 s"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the loop's stop, then the link closes
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    assert proc.returncode == 130, (proc.returncode, (tmp_path / "demo.log").read_text())
    assert "torque faded to zero and the drive was disabled" in (tmp_path / "demo.log").read_text()
    messages = read_messages(path)  # complete: the header's frame count is all there
    assert len(messages) > 1000


def test_reading_and_replaying_a_capture_needs_no_firmware_sim(
        lockstep: tuple[Scenario, BusRun, Path]) -> None:
    s, _, path = lockstep
    code = (
        "import sys\n"
        "from sdc_hil.schema.scenario import load_scenario\n"
        "from sdc_hil.experiments.replay import replay_capture\n"
        f"s = load_scenario({str(scenario_dir() / (s.name + '.yaml'))!r})\n"
        f"r = replay_capture({str(path)!r}, s)\n"
        "assert r.agreement.over_lsb == 0, r.agreement\n"
        "loaded = [m for m in sys.modules if m.split('.')[0] == 'firmware_sim']\n"
        "assert not loaded, loaded\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# --- the period index of a paced run from its SYNC timestamps --------------------------------


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("first_late", [False, True])
def test_period_index_recovers_skipped_periods_from_prompt_wake_ups(
        seed: int, first_late: bool) -> None:
    """Wake-ups tens of microseconds after the deadline, 5 % of them anywhere up to 0.9 of a
    period late, 2 % of the cycles skipping 1-3 periods: every index is recovered exactly."""
    rng = np.random.default_rng(seed)
    ts, n = 1e-3, 3000
    steps = 1 + (rng.random(n - 1) < 0.02) * rng.integers(1, 4, n - 1)
    k = np.concatenate([[0], np.cumsum(steps)]) + int(first_late)
    lat = rng.gamma(2.0, 30e-6, n)
    late = rng.random(n) < 0.05
    lat[late] = rng.uniform(0.0, 0.9 * ts, late.sum())
    d0 = 1.7e9 + rng.random()  # epoch seconds, as python-can stamps them
    answer = d0 - ts - rng.uniform(0.0, 0.5 * ts)  # the timer starts on the drive's answer
    np.testing.assert_array_equal(period_index(d0 + k * ts + lat, ts, answer), k)
    if not first_late:  # without the answer: cycle 0 is period 0
        np.testing.assert_array_equal(period_index(d0 + k * ts + lat, ts), k)
