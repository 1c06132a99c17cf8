"""The operator's commands carried out by the loop against the drive emulator (in process).

Lockstep, so every run is deterministic: the emulator advances its plant one period per SYNC
and the commands are given at fixed cycles from the loop's own cycle hook (the command socket
calls the same Operator between cycles; tests/test_command_socket.py covers the socket and
test_service.py the daemon end to end). What is checked is what the operator would see on the
rig: nothing moves until enable, a jog arrives and holds, refusals name the reason and change
nothing, disable fades the torque to zero with the joint held, a quick stop latches until reset,
and soft limits move the CBF bound live and are persisted atomically.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from sdc_hil.bus.emulated import rig_of
from sdc_hil.bus.frames import ControlWord, StatusBits
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import ConfigError
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.runtime.loop import ControlLoop, LoopEvents, LoopSettings
from sdc_hil.runtime.references import Jog, Sine, Trajectory
from sdc_hil.runtime.supervisor import Mode, Supervisor
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.schema.load import LoadKind, LoadProfile
from sdc_hil.service.command import wire as proto
from sdc_hil.service.command.operator import (
    CommandRefused,
    JogSettings,
    Operator,
    ServiceInfo,
    load_soft_limits,
)
from tests.harness import emulated

pytestmark = pytest.mark.timeout(120)

HARD = AngleLimits(-0.6, 0.6)


class Script(LoopEvents):
    """Calls `actions[i](operator)` after cycle i; keeps what each returned or raised."""

    def __init__(self, actions: dict[int, Callable[[Operator], object]],
                 until: Callable[[], bool] | None = None) -> None:
        self.actions = actions
        self.results: dict[int, object] = {}
        self.operator: Operator | None = None
        self.cycle_no = 0
        self.until, self.stop = until, asyncio.Event()  # the daemon's SIGTERM once until()

    def cycle(self, now_ns: int) -> None:
        if self.until is not None and self.until():
            self.stop.set()
        action = self.actions.get(self.cycle_no)
        self.cycle_no += 1
        if action is None or self.operator is None:
            return
        try:
            self.results[self.cycle_no - 1] = action(self.operator)
        except CommandRefused as exc:
            self.results[self.cycle_no - 1] = exc


def run(actions: dict[int, Callable[[Operator], object]], cycles: int,
        limits_file: Path | None = None, words: list[int] | None = None,
        load: LoadProfile | None = None, stop_at: int | None = None, start_at: float = 0.0,
        until: Callable[[], bool] | None = None, drive: DriveTiming | None = None,
        trajectory_dirs: tuple[Path, ...] = ()):
    s = load_named("table2_group1", None)
    s = replace(s, drive=drive) if drive is not None else s
    rig = rig_of(s, 1)
    rig = replace(rig, load=load or LoadProfile(), drive=replace(rig.drive, watchdog_s=1.0),
                  plant=replace(rig.plant, initial_state=(start_at, 0.0, start_at, 0.0)))

    async def main():
        async with emulated(rig) as session:
            assert session.emulated is not None
            spy = session.transport.open()  # sees what the drive receives
            notifier = can.Notifier(spy, [lambda m: words.append(m.data[2])
                                          if words is not None
                                          and m.arbitration_id == rig.ids.torque_cmd else None])
            script = Script(actions, until)
            stop_event = script.stop
            if stop_at is not None:  # the daemon's first SIGTERM, after cycle stop_at
                actions[stop_at] = lambda op: stop_event.set()
            sup = Supervisor(s.limits.angle)
            loop = ControlLoop(session.link, scenario_controller(s, "sdc_mpc"), sup.reference,
                               LoopSettings(period_s=s.ts, lockstep=True, stop_ramp_s=0.05),
                               cycles, script, sup)
            script.operator = Operator(loop, HARD, limits_file, JogSettings(),
                                       ServiceInfo("sdc_mpc", "virtual:test", "none"),
                                       trajectory_dirs)
            try:
                result = await loop.run(stop_event)
                await asyncio.sleep(0.02)
            finally:
                notifier.stop()
                spy.shutdown()
        return loop, result, script, session.emulated.emulator

    return asyncio.run(main())


def test_nothing_moves_until_enabled_then_jog_arrives_and_holds():
    loop, result, script, emulator = run({
        50: lambda op: op.jog(to=0.2),
        100: lambda op: op.enable(),
        150: lambda op: op.jog(to=0.2, speed=0.5),
    }, cycles=1200)
    rec = loop.record
    assert isinstance(script.results[50], CommandRefused)
    assert "enable" in str(script.results[50])
    assert np.all(rec.u[:101] == 0.0) and np.all(rec.mode[:101] == Mode.DISABLED)
    assert np.all(rec.mode[101:1200] == Mode.ENABLED)
    # 0.2 rad at 0.5 rad/s: the reference arrives 0.4 s after the jog, the joint shortly after.
    assert rec.reference[151 + 390] < 0.2 and rec.reference[151 + 410] == 0.2
    np.testing.assert_allclose(rec.x[1000:1200, 0], 0.2, atol=2e-3)
    assert result.fault is None
    np.testing.assert_allclose(emulator.trace().x[-1, 2], 0.2, atol=5e-3)  # the true link


def test_jog_and_reference_beyond_the_soft_limits_are_refused_and_change_nothing():
    loop, _, script, _ = run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.55),  # inside the hard limits, beyond the soft 0.5
        21: lambda op: op.jog(by=-0.7),
        22: lambda op: op.set_reference(Sine(0.3, 1.0, 0.3, op._now())),
        23: lambda op: op.jog(to=0.1, speed=5.0),  # faster than max_speed
        30: lambda op: op.status(),
    }, cycles=40)
    for i, word in ((20, "0.5500"), (21, "-0.7000"), (22, "0.6000"), (23, "speed")):
        assert isinstance(script.results[i], CommandRefused), i
        assert word in str(script.results[i])
    status = script.results[30]
    assert status["state"] == "enabled"
    assert status["reference"]["text"].startswith("hold")
    assert np.all(loop.record.reference[11:40] == loop.record.reference[11])


def test_a_synchronous_drive_is_enabled_jogged_and_shown_like_any_other():
    """The controller predicts with one period of delay (a five-state model): enable, jog and
    status read the joint angle from the measured four states."""
    shown: list[dict] = []
    loop, result, _, emulator = run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.15, speed=1.0),
        700: lambda op: shown.append(op.status()),
    }, cycles=800, drive=DriveTiming(Application.SYNCHRONOUS))
    assert loop.controller.model is not None and loop.controller.model.delayed
    assert result.fault is None and np.all(loop.record.mode[650:800] == Mode.ENABLED)
    np.testing.assert_allclose(loop.record.x[650:800, 0], 0.15, atol=3e-3)
    assert shown and abs(shown[0]["joint"]["motor"] - 0.15) < 3e-3  # theta / N_m, from C


def test_disable_fades_the_torque_holding_the_joint_then_disables():
    loop, result, _, emulator = run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.15, speed=1.0),
        600: lambda op: op.disable(),
    }, cycles=800)
    rec = loop.record
    n = loop.settings.ramp_cycles
    ramp = slice(601, 601 + n)
    assert np.all(rec.mode[ramp][:-1] == Mode.DISABLING)
    assert np.all(rec.mode[601 + n:800] == Mode.DISABLED) and np.all(rec.u[601 + n:] == 0.0)
    # While fading, the joint stays where it was held (a replayed torque would push it away).
    np.testing.assert_allclose(rec.x[ramp, 0], 0.15, atol=3e-3)
    assert emulator.drive.state.value == "disabled"
    assert result.fault is None


def test_the_observer_sees_the_faded_torque():
    """Fading the torque under a 2 N m load: the DOB is told the torque actually applied, so
    its estimate stays on the load instead of running off with the fade."""
    load = LoadProfile(kind=LoadKind.STEP, time=0.1, magnitude=2.0)  # after the enable
    loop, _, _, _ = run({10: lambda op: op.enable(), 600: lambda op: op.disable()},
                        cycles=800, load=load)
    rec = loop.record
    n = loop.settings.ramp_cycles
    np.testing.assert_allclose(rec.d_hat[590:600, 1], 2.0 / 1.0e-3, rtol=0.05)  # load / I_m
    # Motor side: ~0 before the fade, ~110 rad/s^2 by its end as the joint starts to give way
    # (the inertia mismatch); told the full torque was applied it would reach thousands.
    assert np.max(np.abs(rec.d_hat[590:600 + n, 0])) < 500.0


def test_quick_stop_latches_in_the_drive_until_reset():
    words: list[int] = []
    loop, result, script, emulator = run({
        10: lambda op: op.enable(),
        100: lambda op: op.quick_stop(),
        150: lambda op: op.enable(),
        200: lambda op: op.reset(),
        250: lambda op: op.reset(),  # nothing to reset any more
        300: lambda op: op.enable(),
    }, cycles=400, words=words)
    rec = loop.record
    assert words[101] == ControlWord.QUICK_STOP
    assert np.all(rec.mode[102:201] == Mode.FAULT) and np.all(rec.u[101:202] == 0.0)
    assert isinstance(script.results[150], CommandRefused)
    assert "reset" in str(script.results[150])
    assert words[201] == ControlWord.FAULT_RESET
    assert isinstance(script.results[250], CommandRefused)
    assert np.all(rec.mode[202:301] == Mode.DISABLED)
    assert np.all(rec.mode[302:400] == Mode.ENABLED)
    assert loop.last_feedback.status & StatusBits.ENABLED
    assert result.fault is None and result.faults == 1


def test_soft_limits_move_the_cbf_bound_and_are_persisted(tmp_path):
    path = tmp_path / "limits.yaml"
    pending: dict[str, asyncio.Task] = {}

    def set_limits(lo, hi):
        def act(op):
            pending[f"{lo},{hi}"] = asyncio.ensure_future(op.set_limits(lo, hi))
        return act

    loop, _, script, _ = run({
        10: lambda op: op.enable(),
        20: set_limits(-0.7, 0.3),  # beyond the hard limits
        21: set_limits(-0.3, 0.1),  # the joint holds at 0 inside: accepted
        400: lambda op: op.jog(to=0.2),  # beyond the new upper limit
        401: lambda op: op.set_reference(Jog(0.0, 0.1, 1.0, op._now())),
    }, cycles=900, limits_file=path)
    refused = pending["-0.7,0.3"]
    assert isinstance(refused.exception(), CommandRefused)
    assert "hard limits" in str(refused.exception())
    assert pending["-0.3,0.1"].result().startswith("soft limits [-0.3, 0.1]")
    assert isinstance(script.results[400], CommandRefused)
    assert load_soft_limits(path, HARD) == AngleLimits(-0.3, 0.1)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    # The joint goes to 0.1 and no further: the controller's CBF bound is the new limit.
    assert loop.controller.limits.upper == 0.1
    assert np.max(loop.record.x[401:900, 0]) <= 0.1 + 1e-3


def test_soft_limits_file_outside_the_hard_limits_is_a_config_error(tmp_path):
    path = tmp_path / "limits.yaml"
    path.write_text("lower: -0.8\nupper: 0.2\n")
    with pytest.raises(ConfigError, match="lower: soft limits .* outside the rig's hard"):
        load_soft_limits(path, HARD)
    path.write_text("lower: 0.3\nupper: 0.2\n")
    with pytest.raises(ConfigError, match="below upper"):
        load_soft_limits(path, HARD)


def test_handle_dispatches_protocol_requests():
    replies: dict[int, object] = {}

    def call(req):
        def act(op):
            replies[len(replies)] = asyncio.ensure_future(op.handle(req))
        return act

    run({
        5: call(proto.Request("enable")),
        6: call(proto.Request("jog", proto.Jog(by=0.05))),
        7: call(proto.Request("limits", proto.LimitsShow())),
        8: call(proto.Request("reference", proto.StepReference(0.02))),
        9: call(proto.Request("status")),
    }, cycles=30)
    assert replies[0].result()["message"].startswith("enabling")
    assert replies[1].result()["message"].startswith("jog to 0.05")
    assert replies[2].result() == {"soft": [-0.5, 0.5], "hard": [-0.6, 0.6],
                                   "angle": "motor angle / N"}
    assert replies[3].result()["message"] == "jog to 0.0200 rad at 0.20 rad/s"  # a step jogs
    assert replies[4].result()["reference"]["text"] == "jog to 0.0200 rad at 0.20 rad/s"


def test_sigterm_during_a_jog_fades_with_the_joint_held():
    """Stopping 1 rad/s into a jog: the controller keeps holding the reference of the stop
    cycle while its torque fades; replaying the last torque open loop throws the link far past
    the limit (docs/operations.md)."""
    loop, result, script, emulator = run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.45, speed=1.0),
        230: lambda op: op.jog(to=0.0),  # during the stop: refused
    }, cycles=2000, stop_at=220)
    assert result.stopped == "ramp" and result.stop_cycle == 221
    assert isinstance(script.results[230], CommandRefused)
    n = loop.settings.ramp_cycles
    assert result.cycles == 221 + n
    rec = loop.record
    assert np.all(rec.mode[221:221 + n] == Mode.STOPPING)
    held = rec.reference[221]
    assert np.all(rec.reference[221:221 + n] == held) and 0.19 < held < 0.22
    true_link = emulator.trace().x[:, 2]
    assert np.max(np.abs(true_link)) < 0.25  # held near 0.2, far from the 0.5 limit
    assert rec.u[220 + n] == 0.0 and emulator.drive.state.value == "disabled"


def test_a_disable_right_after_an_enable_wins():
    loop, _, script, _ = run({
        10: lambda op: (op.enable(), op.disable()),
    }, cycles=40)
    assert script.results[10][1] == "enable cancelled: the drive stays disabled"
    assert np.all(loop.record.mode[:40] == Mode.DISABLED)


def test_limits_changed_with_an_enable_pending_are_checked_against_the_joint(tmp_path):
    pending: dict[str, asyncio.Task] = {}

    def enable_then_narrow(op):
        op.enable()
        pending["set"] = asyncio.ensure_future(op.set_limits(-0.4, -0.15))

    loop, _, _, _ = run({10: enable_then_narrow}, cycles=200, limits_file=tmp_path / "l.yaml")
    assert isinstance(pending["set"].exception(), CommandRefused)
    assert "outside [-0.4, -0.15]" in str(pending["set"].exception())
    assert np.all(loop.record.mode[11:200] == Mode.ENABLED)
    np.testing.assert_allclose(loop.record.x[11:200, 0], 0.0, atol=2e-3)  # held, not driven


def _asker(replies: dict):
    """ask(i, args): an action that sends the `reference` request args, its reply replies[i]."""
    def ask(i, args):
        def act(op):
            replies[i] = asyncio.ensure_future(op.reference(args))
        return act
    return ask


def test_references_are_held_to_the_jog_speed_and_must_start_where_the_joint_is(tmp_path):
    fast = tmp_path / "fast.csv"
    fast.write_text("0, 0\n0.01, 0.3\n")
    replies: dict[int, asyncio.Task] = {}

    ask = _asker(replies)

    run({
        10: lambda op: op.enable(),
        20: ask(0, proto.SineReference(0.3, 40.0, 0.0)),  # 75 rad/s peak
        21: ask(1, proto.SineReference(0.05, 0.5, 0.3)),  # starts 0.3 rad away
        22: ask(2, proto.FileReference(str(fast))),  # 30 rad/s, loaded in a process
        23: ask(3, proto.FileReference(str(fast))),  # while the first is loading
        24: ask(4, proto.SineReference(0.05, 0.5, 0.0)),  # 0.16 rad/s from here: taken
    }, cycles=30_000, until=lambda: len(replies) == 5 and all(r.done() for r in replies.values()),
        trajectory_dirs=(tmp_path,))
    assert "faster than jog.max_speed" in str(replies[0].exception())
    assert "jog --to 0.3000" in str(replies[1].exception())
    assert "faster than jog.max_speed" in str(replies[2].exception())
    assert f"still loading {fast}: try again" in str(replies[3].exception())
    assert replies[4].result().startswith("sine 0.0500 rad")


def test_a_trajectory_file_is_taken_from_the_loader_process(tmp_path):
    slow, bad = tmp_path / "slow.csv", tmp_path / "bad.csv"
    slow.write_text("t,angle\n0, 0\n1, 0.05\n2, 0.05\n")
    bad.write_text("0, 0\n1, oops\n")
    paths = [bad, tmp_path / "missing.csv", slow]
    replies: list[asyncio.Task] = []

    def next_one(op):  # one at a time: the operator loads one file at a time
        if len(replies) < len(paths) and (not replies or replies[-1].done()):
            replies.append(asyncio.ensure_future(
                op.reference(proto.FileReference(str(paths[len(replies)])))))

    run({10: lambda op: op.enable()} | dict.fromkeys(range(20, 30_000), next_one),
        cycles=30_000, until=lambda: len(replies) == 3 and replies[-1].done(),
        trajectory_dirs=(tmp_path,))
    assert str(replies[0].exception()) == f"{bad}: line 2: expected two numbers"
    assert str(replies[1].exception()) == f"{tmp_path / 'missing.csv'}: file not found"
    assert replies[2].result() == f"file {slow} (3 points over 2 s)"  # what the reply says


def test_start_disabled_without_a_socket_is_a_config_error(tmp_path):
    from sdc_hil.service.config import load_service_config

    cfg = tmp_path / "daemon.yaml"
    cfg.write_text("scenario: table2_group1\n")
    with pytest.raises(ConfigError, match="start: disabled needs a `socket:`"):
        load_service_config(cfg)


def test_a_coasting_joint_is_not_enabled():
    """Disabled under a 2 N m load the joint spins up; enabling it then would brake it at full
    torque (the operator is told to wait)."""
    load = LoadProfile(kind=LoadKind.STEP, time=0.0, magnitude=2.0)
    loop, _, script, _ = run({12: lambda op: op.enable()}, cycles=40, load=load)
    assert isinstance(script.results[12], CommandRefused)
    assert "is moving at" in str(script.results[12])
    assert np.all(loop.record.mode[:40] == Mode.DISABLED)


def test_enabling_away_from_zero_holds_without_a_kick():
    """The joint at rest at 0.3 rad: the first enabled cycle already holds 0.3 rad (it once
    used the reference from before the enable, 0, and commanded -12 N m)."""
    loop, _, _, _ = run({20: lambda op: op.enable()}, cycles=120, start_at=0.3)
    rec = loop.record
    assert np.all(rec.reference[21:120] == rec.reference[21])
    np.testing.assert_allclose(rec.reference[21], 0.3, atol=1e-3)
    assert np.max(np.abs(rec.u[21:120])) < 1.0
    np.testing.assert_allclose(rec.x[21:120, 0], 0.3, atol=2e-3)


def test_a_flag_turns_off_what_the_config_file_turns_on(tmp_path):
    from sdc_hil.cli import build_parser
    from sdc_hil.service.cli import _service_config

    cfg = tmp_path / "daemon.yaml"
    cfg.write_text("scenario: table2_group1\nstart: scenario\n"
                   "realtime: {mlockall: true, freeze_gc: true}\n")
    parse = build_parser().parse_args
    kept = _service_config(parse(["run", "--config", str(cfg)])).realtime
    assert kept.mlockall and kept.freeze_gc
    off = _service_config(parse(["run", "--config", str(cfg), "--no-mlockall"])).realtime
    assert not off.mlockall and off.freeze_gc


def test_loop_settings_come_from_the_file_and_flags_in_seconds(tmp_path):
    from sdc_hil.cli import build_parser
    from sdc_hil.schema.loop import LoopSettings
    from sdc_hil.service.cli import _service_config

    cfg = tmp_path / "daemon.yaml"
    cfg.write_text("scenario: table2_group1\nstart: scenario\n"
                   "loop: {period_s: 2.0e-3, lockstep: true, lockstep_timeout_s: 0.5}\n")
    parse = build_parser().parse_args
    loop = _service_config(parse(["run", "--config", str(cfg)])).loop
    assert loop == LoopSettings(period_s=2e-3, lockstep=True, lockstep_timeout_s=0.5,
                                record_s=60.0)  # a section given in part keeps the daemon's
    flagged = _service_config(parse(["run", "--config", str(cfg), "--no-lockstep",
                                     "--period-s", "0.001", "--lockstep-timeout-s", "2"])).loop
    assert (flagged.lockstep, flagged.period_s, flagged.lockstep_timeout_s) == (False, 1e-3, 2.0)


def test_an_old_loop_key_is_one_line_naming_the_new_ones(tmp_path):
    from sdc_hil.service.config import load_service_config

    cfg = tmp_path / "daemon.yaml"
    cfg.write_text("scenario: table2_group1\nstart: scenario\nloop: {period_ms: 1.0}\n")
    with pytest.raises(ConfigError) as info:
        load_service_config(cfg)
    message = str(info.value)
    assert message.startswith(f"{cfg}: loop.period_ms: unknown key (allowed: ")
    assert "period_s" in message and "\n" not in message


class _Raises:
    """A reference that fails from t_bad on, as a bug in one would."""

    def __init__(self, t_bad: float) -> None:
        self.t_bad = t_bad

    def __call__(self, t: float) -> float:
        if t >= self.t_bad:
            raise ValueError("math domain error")
        return 0.0

    def describe(self) -> str:
        return "a failing reference"

    def span(self) -> tuple[float, float]:
        return 0.0, 0.0


def _nan_limits() -> AngleLimits:
    lim = AngleLimits(-0.5, 0.5)
    object.__setattr__(lim, "lower", float("nan"))  # past its own check, as a bug would
    return lim


@pytest.mark.parametrize("bad, cause", [
    (lambda op: op._sup.set_reference(_Raises(op._now() + 0.05)), "ValueError: math domain"),
    (lambda op: op._sup.set_reference(Sine(0.0, math.inf, 0.0, op._now())), "gave nan"),
    (lambda op: op._sup.set_reference(Jog(0.0, 0.1, math.nan, op._now())), "gave nan"),
    (lambda op: op._sup.set_reference(Trajectory(np.array([0.0, 1.0]),
                                                 np.array([0.0, math.inf]), op._now())),
     "gave inf"),
    (lambda op: op._sup.set_limits(_nan_limits()), "soft limits not taken"),
], ids=["raises", "sine", "jog", "trajectory", "limits"])
def test_a_reference_or_limit_the_loop_cannot_evaluate_fades_into_a_safe_stop(bad, cause):
    """Whatever goes wrong evaluating the reference or the limits inside a cycle: the loop
    holds the last good reference, fades the torque to zero, then safe-stops with the cause;
    it goes on running and the drive ends disabled (once, the daemon died of it)."""
    load = LoadProfile(kind=LoadKind.STEP, time=0.1, magnitude=2.0)  # a torque to fade
    shown: list[dict] = []
    loop, result, _, emulator = run({
        10: lambda op: op.enable(),
        300: bad,
        301: lambda op: shown.append(op.status()),
    }, cycles=600, load=load)
    rec = loop.record
    assert result.cycles == 600 and result.fault is not None and cause in result.fault
    assert result.fault.startswith(("reference error", "soft limits not taken"))
    first = int(np.argmax(rec.mode == Mode.DISABLING))
    n = loop.settings.ramp_cycles
    assert 300 < first < 360 and np.all(rec.mode[first:first + n - 1] == Mode.DISABLING)
    assert np.all(rec.mode[first + n:600] == Mode.FAULT) and np.all(rec.u[first + n:] == 0.0)
    assert np.all(np.isfinite(rec.reference[:600]))
    u = np.abs(rec.u[first - 1:first + n])  # u[k]: the k-th command of the fade
    envelope = (1 - np.arange(n + 1) / n) * loop.controller.limits.torque_max  # the ramp's
    assert u[0] > 1.0 and np.all(u <= envelope + 1e-9) and u[n // 2] > 0.3 * u[0]  # not cut
    assert np.all(rec.reference[first - 1:first + n] == rec.reference[first - 1])  # held
    assert emulator.drive.state.value == "disabled"
    assert shown and shown[0]["state"] in ("enabled", "disabling")  # status did not fail


def test_references_are_checked_as_the_loop_evaluates_them():
    """Non-finite anywhere the loop would evaluate it means refusal, with one line."""
    traj = Trajectory(np.array([0.0, 1.0]), np.array([0.0, math.nan]))
    replies: dict[int, object] = {}

    ask = _asker(replies)

    _, result, script, _ = run({
        10: lambda op: op.enable(),
        20: ask(0, proto.SineReference(0.0, 1e308, 0.0)),  # 2 pi f A = inf * 0 = nan
        21: ask(1, proto.SineReference(1e-300, 1e300, 0.0)),  # above Nyquist
        22: ask(2, proto.SineReference(1e308, 1e-310, 0.0)),  # slow, to a huge angle
        23: lambda op: op.set_reference(replace(traj, t0=op._now())),
        24: lambda op: op.jog(by=1.7e308),
        30: ask(3, proto.SineReference(0.01, 2.0, 0.0)),  # 0.13 rad/s: taken
    }, cycles=60)
    assert "Nyquist" in str(replies[0].exception())
    assert "Nyquist" in str(replies[1].exception())
    assert "beyond the soft limits" in str(replies[2].exception())
    assert isinstance(script.results[23], CommandRefused)
    assert "not a finite angle" in str(script.results[23])
    assert isinstance(script.results[24], CommandRefused)
    for error in [replies[i].exception() for i in range(3)] + [script.results[23],
                                                                 script.results[24]]:
        assert "\n" not in str(error)
    assert replies[3].result().startswith("sine 0.0100 rad")
    assert result.fault is None


def test_after_a_fault_the_answers_say_what_is_so():
    """A quick stop during a jog: status names the fault as the drive does, disable says the
    joint is in safe stop (refused: it is not `disabled`), and after the reset the reference
    is a hold, not the jog it followed before."""
    shown: dict[str, dict] = {}
    loop, result, script, _ = run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.3, speed=0.2),
        100: lambda op: op.quick_stop(),
        120: lambda op: shown.setdefault("fault", op.status()),
        121: lambda op: op.disable(),
        122: lambda op: op.reset(),
        160: lambda op: shown.setdefault("reset", op.status()),
        161: lambda op: op.disable(),
    }, cycles=180)
    assert shown["fault"]["drive"]["fault"] == "QUICK_STOP"
    assert shown["fault"]["fault"] == "quick stop by the operator"
    assert isinstance(script.results[121], CommandRefused)
    assert "in safe stop (quick stop by the operator)" in str(script.results[121])
    assert "`sdc-hil reset`" in str(script.results[121])
    after = shown["reset"]
    assert after["state"] == "disabled" and after["reference"]["text"].startswith("hold")
    np.testing.assert_allclose(after["reference"]["value"], after["joint"]["motor"], atol=5e-3)
    assert script.results[161] == "already disabled"
    assert result.faults == 1


def test_a_reference_refused_while_a_trajectory_runs_says_what_runs(tmp_path):
    """Not "the joint is held at": the joint follows a sine."""
    replies: dict[int, asyncio.Task] = {}

    ask = _asker(replies)

    run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.05, speed=1.0),
        150: ask(2, proto.SineReference(0.05, 0.5, 0.2)),  # the jog is done: held
        160: ask(0, proto.SineReference(0.05, 0.5, 0.05)),
        300: ask(1, proto.SineReference(0.05, 0.5, 0.2)),
    }, cycles=320)
    assert "the joint is held at 0.0500 rad: `sdc-hil jog --to 0.2000` first" in str(
        replies[2].exception())
    assert replies[0].result().startswith("sine")
    message = str(replies[1].exception())
    assert "held at" not in message
    assert "the present reference (sine 0.0500 rad at 0.5 Hz about 0.0500 rad) is at" in message
    assert "`sdc-hil reference hold`" in message


def test_the_daemon_bounds_the_link_and_refuses_soft_limits_the_link_cannot_reach(tmp_path):
    from sdc_hil.schema.limits import LimitOutput
    from sdc_hil.service.config import load_service_config
    from sdc_hil.service.daemon import plan

    cfg = tmp_path / "daemon.yaml"
    cfg.write_text("scenario: table2_group1\nstart: scenario\n"
                   "limits: {hard: {lower: -0.6, upper: 0.6}, soft_file: limits.yaml}\n")
    p = plan(load_service_config(cfg), emulate=True)
    # The scenario bounds the motor angle (the paper's); the daemon the link, by default.
    assert load_named("table2_group1", None).limits.output is LimitOutput.MOTOR
    assert p.hard.output is p.soft.output is p.scenario.limits.output is LimitOutput.LINK
    # (the emulated drive is synchronous: the fifth state, the torque in flight, has C = 0)
    assert scenario_controller(p.scenario, "sdc_mpc").model.C.tolist() == [0, 0, 1, 0, 0]
    (tmp_path / "limits.yaml").write_text("lower: -0.7\nupper: 0.3\n")
    with pytest.raises(ConfigError, match="on the link angle outside the rig's hard limits "
                                          r"\[-0.6, 0.6\]: the link cannot reach them"):
        plan(load_service_config(cfg), emulate=True)
    (tmp_path / "limits.yaml").write_text("lower: -0.4\nupper: 0.3\noutput: motor\n")
    with pytest.raises(ConfigError, match="output: soft limits on the motor angle / N"):
        plan(load_service_config(cfg), emulate=True)
    cfg.write_text("scenario: table2_group1\nstart: scenario\nlimits: {output: motor}\n")
    assert plan(load_service_config(cfg), emulate=True).hard.output is LimitOutput.MOTOR


def test_a_joint_the_barrier_has_lost_trips_the_safe_stop():
    """A load beyond what the torque can hold (30 N m on the link against 12 N m) pushes the
    joint through its limit: once measured trip_rad past it, the loop safe-stops with the
    cause instead of pushing on, and the drive ends disabled."""
    load = LoadProfile(kind=LoadKind.STEP, time=0.05, magnitude=30.0)
    loop, result, _, emulator = run({10: lambda op: op.enable()}, cycles=1500, load=load)
    assert result.fault is not None and "past its upper limit" in result.fault, result.fault
    rec = loop.record
    tripped = result.fault_cycle
    assert tripped is not None and 60 < tripped < 1500
    assert np.all(rec.u[tripped + 1:1500] == 0.0)  # torque off from the trip on
    assert emulator.drive.state.value == "disabled"
