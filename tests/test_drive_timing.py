"""When a torque setpoint takes effect: synchronous vs on-receipt application, event-exact plant.

Everything here runs on explicit times (the drive's ``now``, the emulator's ``handle(msg, now)``
and ``tick(now)``), never on the wall clock, so no result depends on the machine's speed. The
integrated states are checked against the exact zero-order-hold solution of the frictionless
linear plant (viscous damping kept: still linear), piece by piece with scipy.linalg.expm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from itertools import count
from typing import Any

import can
import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_array_equal

from firmware_sim.drive import Application, DriveConfig, DriveFirmware, DriveState
from firmware_sim.emulator import Clock, Emulator
from firmware_sim.plant import Plant
from firmware_sim.rig import RigConfig
from sdc_hil.bus.frames import (
    ControlWord,
    FeedbackVel,
    Frame,
    FrameIds,
    StatusBits,
    Sync,
    TorqueCommand,
    decode_message,
    encode,
)
from sdc_hil.errors import ConfigError
from sdc_hil.schema.load import LoadKind, LoadProfile
from sdc_hil.schema.loader import build
from sdc_hil.schema.plant import PlantParams

IDS = FrameIds(1)
TS = 1e-3
X0 = (0.01, 0.3, -0.005, -0.2)
# Linear plant: no Coulomb friction, viscous on both sides (the rig's values).
LINEAR = PlantParams(coulomb_motor=0.0, initial_state=X0)
# Tolerances, per state component relative to the reference's largest magnitude: RK4 with the
# rig's h = ts/10 (|lambda| h ~ 0.03) stays well inside them against the exact ZOH solution
# (docs/testing.md, "What the tolerances leave room for"). A torque edge misplaced by 1 us
# changes the motor velocity by ~du * 1 us / J_m ~ 2e-3 rad/s per N m (of ~1 rad/s here), some
# 100 times the multi-period tolerance; an edge on the old 1 ms grid is off by far more still.
TOLERANCE = 1e-7  # up to a few periods
LONG_TOLERANCE = 1e-5  # 20 periods and more
_channels = count()

E, S, L = StatusBits.ENABLED, StatusBits.STALE_COMMAND, StatusBits.LATE_COMMAND


# --- the exact reference ---------------------------------------------------------------------


def linear_model(p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """Ac (4x4) and [B_u, B_w] (4x2) of the plant without Coulomb friction or end stops."""
    K, N, J, i = p.K_m, p.N_m, p.J_m, p.I_m
    Ac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-K / (J * N**2), -p.viscous_motor / J, K / (J * N), 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [K / (i * N), 0.0, -K / i, -p.viscous_link / i],
        ]
    )
    Bc = np.array([[0.0, 0.0], [1.0 / J, 0.0], [0.0, 0.0], [0.0, 1.0 / i]])
    return Ac, Bc


def exact_zoh(
    p: PlantParams,
    x0: Sequence[float] | np.ndarray,
    pieces: Sequence[tuple[float, float, float]],
) -> np.ndarray:
    """x after the (duration, motor torque, load torque) pieces, each held: per piece of length
    tau, x <- e^{A tau} x + Gamma(tau) [u, w] (the two-piece case is the brief's formula)."""
    Ac, Bc = linear_model(p)
    M = np.zeros((6, 6))
    M[:4, :4], M[:4, 4:] = Ac, Bc
    x = np.array(x0, dtype=float)
    for tau, u, w in pieces:
        Ed = scipy.linalg.expm(M * tau)
        x = Ed[:4, :4] @ x + Ed[:4, 4:] @ np.array([u, w])
    return x


def assert_close_scaled(got: np.ndarray, want: np.ndarray, tol: float = TOLERANCE) -> None:
    """Per component, relative to the reference's largest magnitude (angles cross zero)."""
    scale = np.maximum(np.max(np.abs(np.atleast_2d(want)), axis=0), 1e-12)
    err = np.max(np.abs(np.atleast_2d(got - want)) / scale)
    assert err <= tol, f"scaled error {err:.3g} > {tol:g}"


def scaled_error(got: np.ndarray, want: np.ndarray) -> float:
    scale = np.max(np.abs(want))
    return float(np.max(np.abs(got - want)) / scale)


# --- plant: integration to arbitrary instants -------------------------------------------------


PARAMS = LINEAR


@pytest.mark.parametrize("tau", [0.0, 1e-5, 0.37e-3, 0.5e-3, 0.77e-3, 0.99e-3, TS])
def test_step_with_delay_is_the_exact_two_piece_zoh(tau: float) -> None:
    u_old, u_new, w = 0.3, -0.7, 0.05
    plant = Plant(PARAMS, TS, X0)
    plant.step(u_new, w, delay=tau, previous_torque=u_old)
    want = exact_zoh(PARAMS, X0, [(tau, u_old, w), (TS - tau, u_new, w)])
    assert_close_scaled(plant.state, want)
    assert plant.time == TS
    if 0.0 < tau < TS:  # an edge on the period grid (0 or one period late) is far outside it
        for edge in (0.0, TS):
            wrong = exact_zoh(PARAMS, X0, [(edge, u_old, w), (TS - edge, u_new, w)])
            assert scaled_error(wrong, want) > 100 * TOLERANCE


def test_advance_to_switches_torque_at_the_instant_over_many_events() -> None:
    # Commands landing anywhere, several per period or none, over 20 ms.
    rng = np.random.default_rng(4)
    edges = np.sort(rng.uniform(0.0, 0.02, 40))
    torques = rng.uniform(-1.0, 1.0, len(edges) + 1)
    plant = Plant(PARAMS, TS, X0)
    pieces, start = [], 0.0
    for t, u in zip([*edges, 0.02], torques, strict=True):
        plant.advance_to(float(t), float(u), 0.0)
        assert plant.time == t  # set, not summed
        pieces.append((float(t) - start, float(u), 0.0))
        start = float(t)
    assert_close_scaled(plant.state, exact_zoh(PARAMS, X0, pieces), tol=LONG_TOLERANCE)


def test_advance_to_uses_the_nominal_sub_steps_plus_one_shorter_piece() -> None:
    # Whole periods by advance_to are bit for bit the steps they span ...
    stepped, advanced = Plant(PARAMS, TS, X0), Plant(PARAMS, TS, X0)
    for k in range(1, 51):
        stepped.step(0.2, 0.01)
        advanced.advance_to(k * TS, 0.2, 0.01)
    assert_array_equal(advanced.state, stepped.state)
    assert advanced.time == stepped.time == 50 * TS
    # ... 2.5 periods are 25 sub-steps, the same float operations as 2 steps and half a period ...
    one, other = Plant(PARAMS, TS, X0), Plant(PARAMS, TS, X0)
    one.advance_to(2.5 * TS, 0.4)
    other.step(0.4)
    other.step(0.4)
    other.advance_to(2.5 * TS, 0.4)
    assert_array_equal(one.state, other.state)
    # ... and a split period is two advances to its edge, exactly what step(delay) does.
    split, delayed = Plant(PARAMS, TS, X0), Plant(PARAMS, TS, X0)
    split.advance_to(0.37e-3, 0.3)
    split.advance_to(TS, -0.7)
    delayed.step(-0.7, delay=0.37e-3, previous_torque=0.3)
    assert_array_equal(split.state, delayed.state)
    # After an advance_to, steps count on from there.
    split.step(0.1)
    assert split.time == 2 * TS


def test_plant_time_never_goes_back_and_delay_stays_in_the_period() -> None:
    plant = Plant(PARAMS, TS, X0)
    plant.advance_to(2e-3, 0.0)
    before = plant.state
    plant.advance_to(2e-3, 5.0)  # no time passes: nothing changes
    assert_array_equal(plant.state, before)
    with pytest.raises(ValueError, match="t must be finite and >= time"):
        plant.advance_to(1e-3, 0.0)
    with pytest.raises(ValueError, match="delay must be in"):
        plant.step(0.0, delay=1.5 * TS)
    with pytest.raises(ValueError, match="torques must be finite"):
        plant.step(0.0, delay=0.5 * TS, previous_torque=float("nan"))
    plant.reset()
    assert plant.time == 0.0


# --- drive: synchronous application ------------------------------------------------------------


def sync_drive(**changes: Any) -> DriveFirmware:
    settings: dict[str, Any] = {"watchdog_s": 0.05, "heartbeat_s": 0.0} | changes
    return DriveFirmware(IDS, DriveConfig(application=Application.SYNCHRONOUS, **settings))


def enable(torque: float, counter: int) -> TorqueCommand:
    return TorqueCommand(torque, ControlWord.ENABLE, counter)


def test_synchronous_drive_applies_a_command_exactly_at_the_next_sync() -> None:
    drive = sync_drive()
    drive.on_sync(1, 0.0)
    drive.on_command(enable(1.5, 1), 0.0004)
    # latched, not applied: the drive is not even enabled until the SYNC
    assert (drive.state, drive.applied_torque, drive.pending_torque) == (
        DriveState.DISABLED, 0.0, 1.5,
    )  # fmt: skip
    assert drive.tick(0.0009) == []
    assert drive.applied_torque == 0.0
    drive.on_sync(2, 0.001)
    assert (drive.state, drive.applied_torque, drive.pending_torque) == (
        DriveState.ENABLED, 1.5, None,
    )  # fmt: skip
    assert drive.status_bits == E
    drive.on_command(enable(-2.0, 2), 0.0019)  # late in the period, still in time
    assert drive.applied_torque == 1.5  # held until SYNC 3, whenever it arrived
    drive.on_sync(3, 0.002)
    assert drive.applied_torque == -2.0 and drive.status_bits == E
    assert drive.counters.late_commands == drive.counters.stale_commands == 0


def test_synchronous_drive_flags_counts_and_defers_a_late_command() -> None:
    drive = sync_drive()
    drive.on_sync(1, 0.0)
    drive.on_command(enable(1.0, 1), 0.0003)
    drive.on_sync(2, 0.001)
    # the command for SYNC 2 misses SYNC 3: 1 N m is held, the feedback of SYNC 3 says stale
    drive.on_sync(3, 0.002)
    assert drive.applied_torque == 1.0 and drive.status_bits == E | S
    drive.on_command(enable(2.0, 2), 0.0023)  # late
    assert drive.counters.late_commands == 1 and drive.counters.stale_commands == 1
    assert drive.applied_torque == 1.0  # not half-way through the period ...
    drive.tick(0.0026)
    assert drive.applied_torque == 1.0
    drive.on_sync(4, 0.003)  # ... but at the next SYNC, and the feedback of that SYNC says so
    assert drive.applied_torque == 2.0
    assert drive.status_bits == E | S | L  # SYNC 3 did not get its own command either
    drive.on_command(enable(3.0, 4), 0.0032)
    drive.on_sync(5, 0.004)
    assert drive.applied_torque == 3.0 and drive.status_bits == E


def test_a_newer_command_supersedes_a_latched_late_one() -> None:
    drive = sync_drive()
    drive.on_sync(1, 0.0)
    drive.on_command(enable(1.0, 1), 0.0003)
    drive.on_sync(2, 0.001)
    drive.on_sync(3, 0.002)
    drive.on_command(enable(2.0, 2), 0.0021)  # late
    drive.on_command(enable(-1.0, 3), 0.0024)  # on time for SYNC 3: the newest wins
    drive.on_sync(4, 0.003)
    assert drive.applied_torque == -1.0
    assert drive.status_bits == E | L  # a late one did arrive; SYNC 3 was answered
    assert drive.counters.late_commands == 1


def test_synchronous_stop_commands_act_on_receipt_and_discard_the_latched_setpoint() -> None:
    drive = sync_drive()
    drive.on_sync(1, 0.0)
    drive.on_command(enable(1.0, 1), 0.0002)
    drive.on_sync(2, 0.001)
    drive.on_command(enable(2.0, 2), 0.0012)
    drive.on_command(TorqueCommand(0.0, ControlWord.DISABLE, 2), 0.0013)
    assert (drive.state, drive.applied_torque, drive.pending_torque) == (
        DriveState.DISABLED, 0.0, None,
    )  # fmt: skip
    drive.on_sync(3, 0.002)
    assert drive.state is DriveState.DISABLED and drive.applied_torque == 0.0
    drive.on_command(enable(2.0, 3), 0.0021)
    drive.on_command(TorqueCommand(0.0, ControlWord.QUICK_STOP, 3), 0.0022)
    assert drive.state is DriveState.FAULT and drive.pending_torque is None
    drive.on_sync(4, 0.003)
    assert drive.state is DriveState.FAULT and drive.applied_torque == 0.0


def test_synchronous_clipping_and_watchdog() -> None:
    drive = sync_drive(torque_limit=2.0)
    drive.on_sync(1, 0.0)
    drive.on_command(enable(5.0, 1), 0.0002)
    assert drive.counters.clipped_commands == 0  # clipped when it is applied
    drive.on_sync(2, 0.001)
    assert drive.applied_torque == 2.0 and drive.status_bits == E | StatusBits.TORQUE_LIMITED
    drive.on_command(enable(1.0, 2), 0.0012)
    out = drive.on_sync(3, 0.0012 + 0.06)  # the watchdog trips first: the setpoint is dropped
    assert drive.state is DriveState.FAULT and drive.applied_torque == 0.0
    assert len(out) == 1


def test_on_receipt_is_today_s_drive() -> None:
    drive = DriveFirmware(IDS, DriveConfig(heartbeat_s=0.0))
    assert drive.config.application is Application.ON_RECEIPT and drive.config.latency_s == 0.0
    drive.on_sync(1, 0.0)
    drive.on_sync(2, 0.001)
    drive.on_command(enable(2.0, 1), 0.0013)  # stale: applied at once, never flagged late
    assert drive.applied_torque == 2.0 and drive.pending_torque is None
    drive.on_sync(3, 0.002)
    assert not drive.status_bits & L and drive.counters.late_commands == 0


@pytest.mark.parametrize(
    ("data", "key", "message"),
    [
        ({"application": "cyclic"}, "drive.application",
         "'cyclic' is not one of: on_receipt, synchronous"),
        ({"latency_s": -1e-4}, "drive.latency_s", "latency_s must be finite and >= 0"),
        ({"application": "synchronous", "latency_s": 1e-4}, "drive.latency_s",
         "latency_s must be 0 with application synchronous"),
    ],
)  # fmt: skip
def test_bad_timing_settings_name_their_key(data: dict[str, Any], key: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        build(DriveConfig, data, "rig.yaml", "drive")
    assert info.value.key == key
    assert message in str(info.value)


def test_latency_beyond_the_period_is_refused_by_the_rig() -> None:
    with pytest.raises(ConfigError, match=r"rig.yaml: drive: latency_s must be <= ts"):
        build(RigConfig, {"ts": 1e-3, "drive": {"latency_s": 1.5e-3}}, "rig.yaml")
    rig = build(RigConfig, {"drive": {"application": "synchronous"}}, "<rig>")
    assert rig.drive.application is Application.SYNCHRONOUS
    with pytest.raises(ValueError, match="application must be one of"):
        DriveConfig(application="cyclic")  # type: ignore[arg-type]


# --- the emulator, driven with explicit times ---------------------------------------------------


def make_rig(**drive: Any) -> RigConfig:
    config = DriveConfig(**({"watchdog_s": 1.0, "heartbeat_s": 0.0} | drive))
    return replace(RigConfig(), plant=LINEAR, ts=TS, drive=config)


class Bench:
    """An emulator on its own virtual channel, fed frames at explicit times; ``rx`` sees what
    it sends (the virtual bus delivers synchronously, so nothing here waits)."""

    def __init__(self, rig: RigConfig, clock: Clock, t0: float = 50.0) -> None:
        channel = f"test-drive-timing-{next(_channels)}"
        self.rx = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.emu = Emulator(rig, self.bus, clock=clock)
        self.t0 = t0

    def close(self) -> None:
        self.bus.shutdown()
        self.rx.shutdown()

    def send(self, frame: Frame, at: float) -> None:
        arbitration_id, data = encode(frame, IDS)
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        self.emu.handle(msg, self.t0 + at)

    def feedback(self) -> list[FeedbackVel]:
        out = []
        while (msg := self.rx.recv(timeout=0)) is not None:
            frame = decode_message(msg, IDS)
            if isinstance(frame, FeedbackVel):
                out.append(frame)
        return out


@pytest.fixture
def bench_of() -> Any:
    made: list[Bench] = []

    def make(rig: RigConfig, clock: Clock) -> Bench:
        made.append(Bench(rig, clock))
        return made[-1]

    yield make
    for bench in made:
        bench.close()


# Irregular SYNCs and commands landing anywhere in their period, in ms after the first SYNC.
EVENTS: list[tuple[float, str, float]] = [
    (0.0, "sync", 0.0),
    (0.37, "cmd", 1.0),
    (0.8, "tick", 0.0),
    (1.13, "sync", 0.0),
    (1.42, "cmd", -0.5),
    (2.0, "tick", 0.0),
    (2.05, "sync", 0.0),
    (2.99, "cmd", 0.25),
    (3.0, "sync", 0.0),
]


def play(bench: Bench) -> list[float]:
    """EVENTS into the emulator; returns the elapsed times of the SYNCs, as it measured them."""
    counter, syncs = 0, []
    for at_ms, kind, torque in EVENTS:
        at = at_ms * 1e-3
        if kind == "sync":
            counter += 1
            bench.send(Sync(counter), at)
            syncs.append((bench.t0 + at) - bench.t0)
        elif kind == "cmd":
            bench.send(enable(torque, counter), at)
        else:
            bench.emu.tick(bench.t0 + at)
    return syncs


def expected_states(edges: list[tuple[float, float]], syncs: list[float]) -> np.ndarray:
    """States at the SYNCs for a torque that takes the value u from time t, for (t, u) in edges
    (sorted; 0 N m before the first)."""
    out, x, now, u = [], np.array(X0), 0.0, 0.0
    pending = list(edges)
    for t_sync in syncs:
        while pending and pending[0][0] <= t_sync:
            t, u_next = pending.pop(0)
            x = exact_zoh(PARAMS, x, [(t - now, u, 0.0)])
            now, u = t, u_next
        x = exact_zoh(PARAMS, x, [(t_sync - now, u, 0.0)])
        now = t_sync
        out.append(x)
    return np.array(out)


def arrival(at_ms: float, t0: float = 50.0) -> float:
    return (t0 + at_ms * 1e-3) - t0  # the elapsed time the emulator computes


def test_realtime_on_receipt_switches_torque_at_the_arrival_instant(bench_of: Any) -> None:
    bench = bench_of(make_rig(), Clock.REALTIME)
    syncs = play(bench)
    trace = bench.emu.trace()
    assert_array_equal(trace.t, syncs)  # the plant sampled exactly at each SYNC
    assert_array_equal(trace.t, trace.wall)
    edges = [(arrival(0.37), 1.0), (arrival(1.42), -0.5), (arrival(2.99), 0.25)]
    assert_close_scaled(trace.x, expected_states(edges, syncs))
    # the edge on the old 1 ms grid (0 or one period of delay) would not pass
    grid = [(1e-3, 1.0), (2e-3, -0.5), (3e-3, 0.25)]
    assert scaled_error(trace.x, expected_states(grid, syncs)) > 100 * TOLERANCE


def test_realtime_synchronous_switches_torque_at_the_next_sync(bench_of: Any) -> None:
    bench = bench_of(make_rig(application="synchronous"), Clock.REALTIME)
    syncs = play(bench)
    trace = bench.emu.trace()
    assert_array_equal(trace.t, syncs)
    # each command acts from the SYNC after it: exactly one period of delay
    edges = [(syncs[1], 1.0), (syncs[2], -0.5), (syncs[3], 0.25)]
    assert_close_scaled(trace.x, expected_states(edges, syncs))
    assert_array_equal(trace.u, [0.0, 1.0, -0.5, 0.25])  # what acted after each SYNC
    assert [f.status for f in bench.feedback()] == [StatusBits(0), E, E, E]


def test_realtime_plant_advances_exactly_between_jittered_syncs(bench_of: Any) -> None:
    # 200 SYNCs 0.2-1.8 ms apart, each answered 0.05-0.95 of the way to the next one, ticks in
    # between: between two SYNCs the plant advances by their spacing, no period skipped or
    # doubled, and the state is the exact ZOH of the commands at their arrival instants.
    bench = bench_of(make_rig(), Clock.REALTIME)
    rng = np.random.default_rng(11)
    gaps = rng.uniform(0.2e-3, 1.8e-3, 200)
    times = np.concatenate([[0.0], np.cumsum(gaps)])
    torques = np.round(rng.uniform(-0.5, 0.5, len(times)), 3)  # exact in TORQUE_CMD
    edges, counter = [], 0
    for k, t in enumerate(times[:-1]):
        counter = counter % 240 + 1
        bench.send(Sync(counter), float(t))
        landed = float(t) + rng.uniform(0.05, 0.95) * gaps[k]
        bench.send(enable(float(torques[k]), counter), landed)
        if k % 7 == 3:
            bench.emu.tick(bench.t0 + (landed + float(times[k + 1])) / 2)
        edges.append((arrival(landed * 1e3), float(torques[k])))
    bench.send(Sync(counter % 240 + 1), float(times[-1]))
    trace = bench.emu.trace()
    assert_array_equal(trace.t, trace.wall)
    assert_array_equal(np.diff(trace.t), np.diff([arrival(t * 1e3) for t in times]))
    assert_close_scaled(trace.x, expected_states(edges, list(trace.t)), tol=LONG_TOLERANCE)


@pytest.mark.parametrize("latency", [0.25e-3, 0.6e-3])
def test_lockstep_latency_holds_the_previous_torque_for_latency_s(
    bench_of: Any, latency: float
) -> None:
    bench = bench_of(make_rig(latency_s=latency), Clock.LOCKSTEP)
    commands = [1.0, -0.5, 0.25, 0.75]
    for k, u in enumerate(commands, start=1):
        # wall-clock times are irrelevant in lockstep: the command lands latency_s in
        bench.send(Sync(k), 0.01 * k)
        bench.send(enable(u, k), 0.01 * k + 0.0042)
    bench.send(Sync(len(commands) + 1), 0.05)
    trace = bench.emu.trace()
    assert_array_equal(trace.t, np.arange(len(commands) + 1) * TS)
    # period k: the torque held at SYNC k (0 N m before the first command) for latency_s,
    # the command answering SYNC k for the rest
    previous = [0.0, *commands[:-1]]
    want, x = [np.array(X0)], np.array(X0)
    reference = Plant(PARAMS, TS, X0)
    for u_old, u_new in zip(previous, commands, strict=True):
        x = exact_zoh(PARAMS, x, [(latency, u_old, 0.0), (TS - latency, u_new, 0.0)])
        want.append(x)
        reference.step(u_new, delay=latency, previous_torque=u_old)
    assert_close_scaled(trace.x, np.array(want))
    assert_array_equal(trace.x[-1], reference.state)  # the same float operations
    assert_array_equal(trace.u, [*commands, commands[-1]])  # the command that answered SYNC k


def run_lockstep(bench: Bench, commands: list[float]) -> np.ndarray:
    for k, u in enumerate(commands, start=1):
        bench.send(Sync(k), 0.01 * k)
        bench.send(enable(u, k), 0.01 * k + 0.0005)
    bench.send(Sync(len(commands) + 1), 0.01 * (len(commands) + 1))
    return bench.emu.trace().x


def test_lockstep_synchronous_is_one_period_of_delay_and_latency_ts_is_the_same(
    bench_of: Any,
) -> None:
    commands = [1.0, -0.5, 0.25, 0.75, -0.1]
    sync_bench = bench_of(make_rig(application="synchronous"), Clock.LOCKSTEP)
    x = run_lockstep(sync_bench, commands)
    delayed = Plant(PARAMS, TS, X0)  # the no-bus loop with the input one sample late
    want = [delayed.state]
    for u in [0.0, *commands[:-1]]:
        delayed.step(u)
        want.append(delayed.state)
    assert_array_equal(x, np.array(want))
    assert_array_equal(sync_bench.emu.trace().u, [0.0, *commands])
    # on receipt landing at the very end of the period is the same plant, bit for bit
    late_bench = bench_of(make_rig(latency_s=TS), Clock.LOCKSTEP)
    assert_array_equal(run_lockstep(late_bench, commands), x)
    # and latency 0 is today's lockstep: the command acts over the period it answers
    now_bench = bench_of(make_rig(), Clock.LOCKSTEP)
    direct = Plant(PARAMS, TS, X0)
    want = [direct.state]
    for u in commands:
        direct.step(u)
        want.append(direct.state)
    assert_array_equal(run_lockstep(now_bench, commands), np.array(want))


def test_synchronous_late_command_over_the_emulator(bench_of: Any) -> None:
    bench = bench_of(make_rig(application="synchronous"), Clock.REALTIME)
    bench.send(Sync(1), 0.0)
    bench.send(enable(1.0, 1), 0.0004)
    bench.send(Sync(2), 0.001)
    bench.send(Sync(3), 0.002)  # the command for SYNC 2 is late ...
    bench.send(enable(2.0, 2), 0.0023)
    bench.emu.tick(bench.t0 + 0.0026)
    assert bench.emu.drive.applied_torque == 1.0  # ... not applied inside the period
    bench.send(Sync(4), 0.003)
    assert bench.emu.drive.applied_torque == 2.0
    status = [f.status for f in bench.feedback()]
    assert status == [StatusBits(0), E, E | S, E | S | L]
    assert_array_equal(bench.emu.trace().status, status)
    assert bench.emu.stats.drive.late_commands == 1
    assert "late 1" in str(bench.emu.stats)


def test_realtime_load_profile_switches_at_its_own_time(bench_of: Any) -> None:
    load = LoadProfile(LoadKind.STEP, time=0.45e-3, magnitude=0.3, duration=1.1e-3)
    bench = bench_of(replace(make_rig(), load=load), Clock.REALTIME)
    bench.send(Sync(1), 0.0)
    bench.emu.tick(bench.t0 + 2.0e-3)  # both edges inside one advance
    bench.send(Sync(2), 2.2e-3)
    end = arrival(2.2)
    want = exact_zoh(PARAMS, X0, [(0.45e-3, 0.0, 0.0), (1.1e-3, 0.0, 0.3),
                                  (end - 1.55e-3, 0.0, 0.0)])
    assert_close_scaled(bench.emu.trace().x[1], want)
