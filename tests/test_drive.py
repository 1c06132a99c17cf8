"""The drive firmware's state machine, watchdog, torque limit, counters and heartbeat (no bus)."""

from __future__ import annotations

from collections.abc import Sequence

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.drive import DriveConfig, DriveFirmware, DriveState
from sdc_hil.bus.frames import (
    ControlWord,
    EmcyCode,
    Emergency,
    FaultCode,
    FrameIds,
    Heartbeat,
    NmtState,
    Reject,
    StatusBits,
    TorqueCommand,
    encode,
    encode_torque_command,
)
from sdc_hil.errors import ConfigError
from sdc_hil.schema.loader import build

IDS = FrameIds(1)
WATCHDOG = 0.05
LIMIT = 12.0


def make_drive(**changes: float) -> DriveFirmware:
    settings = {"torque_limit": LIMIT, "watchdog_s": WATCHDOG, "heartbeat_s": 0.1} | changes
    return DriveFirmware(IDS, DriveConfig(**settings))


def cmd(word: ControlWord, torque: float = 0.0, counter: int = 1) -> TorqueCommand:
    return TorqueCommand(torque, word, counter)


def enabled_drive(torque: float = 1.5, now: float = 0.0) -> DriveFirmware:
    drive = make_drive()
    drive.on_sync(1, now)
    assert drive.on_command(cmd(ControlWord.ENABLE, torque), now) == []
    return drive


def emcy(frames: Sequence[object]) -> list[Emergency]:
    return [f for f in frames if isinstance(f, Emergency)]


# --- state machine ---------------------------------------------------------------------------


def test_starts_disabled_with_no_torque() -> None:
    drive = make_drive()
    assert drive.state is DriveState.DISABLED
    assert drive.applied_torque == 0.0
    assert drive.status_bits == StatusBits(0)
    assert drive.fault_code is FaultCode.NONE


def test_enable_applies_the_torque() -> None:
    drive = enabled_drive(1.5)
    assert drive.state is DriveState.ENABLED
    assert drive.applied_torque == 1.5
    assert drive.status_bits == StatusBits.ENABLED


def test_torque_is_held_until_the_next_command() -> None:
    drive = enabled_drive(1.5)
    drive.tick(0.01)
    drive.on_sync(2, 0.02)
    assert drive.applied_torque == 1.5
    drive.on_command(cmd(ControlWord.ENABLE, -2.0, 2), 0.021)
    assert drive.applied_torque == -2.0


def test_disable_zeroes_the_torque() -> None:
    drive = enabled_drive(1.5)
    assert drive.on_command(cmd(ControlWord.DISABLE, 3.0), 0.01) == []
    assert drive.state is DriveState.DISABLED
    assert drive.applied_torque == 0.0
    assert drive.status_bits == StatusBits(0)


@pytest.mark.parametrize("start_enabled", [True, False])
def test_quick_stop_latches_a_fault_and_sends_emcy(start_enabled: bool) -> None:
    drive = enabled_drive(2.0) if start_enabled else make_drive()
    drive.on_sync(7, 0.001)
    out = drive.on_command(cmd(ControlWord.QUICK_STOP, 5.0, 7), 0.002)
    assert drive.state is DriveState.FAULT
    assert drive.fault_code is FaultCode.QUICK_STOP
    assert drive.applied_torque == 0.0
    assert drive.status_bits == StatusBits.FAULT | StatusBits.QUICK_STOP
    (e,) = emcy(out)
    assert out == [Emergency(EmcyCode.EXTERNAL, e.error_register, FaultCode.QUICK_STOP, 7)]
    assert drive.counters.faults == 1


@pytest.mark.parametrize("word", [ControlWord.ENABLE, ControlWord.DISABLE, ControlWord.QUICK_STOP])
def test_in_fault_every_command_but_reset_is_ignored(word: ControlWord) -> None:
    drive = enabled_drive()
    drive.on_command(cmd(ControlWord.QUICK_STOP), 0.001)
    for k in range(3):
        assert drive.on_command(cmd(word, 4.0), 0.002 + k * 1e-3) == []
        assert drive.state is DriveState.FAULT
        assert drive.applied_torque == 0.0
        assert drive.fault_code is FaultCode.QUICK_STOP  # the first fault stays latched
    assert drive.counters.ignored_in_fault == 3
    assert drive.counters.faults == 1


def test_fault_reset_clears_the_fault_then_enable_works() -> None:
    drive = enabled_drive()
    drive.on_command(cmd(ControlWord.QUICK_STOP), 0.001)
    drive.on_sync(9, 0.002)
    out = drive.on_command(cmd(ControlWord.FAULT_RESET, 4.0, 9), 0.003)
    assert drive.state is DriveState.DISABLED
    assert drive.fault_code is FaultCode.NONE
    assert drive.applied_torque == 0.0  # a reset does not enable
    assert drive.status_bits == StatusBits(0)
    # CiA 301: the error-reset EMCY (error code 0) tells the master the fault is gone
    (e,) = emcy(out)
    assert out == [Emergency(EmcyCode.NO_ERROR, e.error_register, FaultCode.NONE, 9)]
    drive.on_command(cmd(ControlWord.ENABLE, 0.5, 9), 0.004)
    assert drive.state is DriveState.ENABLED
    assert drive.applied_torque == 0.5


def test_fault_reset_without_a_fault_changes_nothing() -> None:
    drive = enabled_drive(1.5)
    assert drive.on_command(cmd(ControlWord.FAULT_RESET, 9.0), 0.01) == []
    assert drive.state is DriveState.ENABLED
    assert drive.applied_torque == 1.5
    disabled = make_drive()
    assert disabled.on_command(cmd(ControlWord.FAULT_RESET), 0.0) == []
    assert disabled.state is DriveState.DISABLED


def test_every_frame_the_drive_returns_encodes() -> None:
    drive = enabled_drive()
    frames = drive.tick(0.0) + drive.on_command(cmd(ControlWord.QUICK_STOP), 0.001)
    frames += drive.on_command(cmd(ControlWord.FAULT_RESET), 0.002)
    assert len(frames) == 3
    for frame in frames:
        arbitration_id, data = encode(frame, IDS)
        assert len(data) == type(frame).DLC


# --- torque limit ----------------------------------------------------------------------------


@pytest.mark.parametrize("torque", [12.5, -20.0, 32.767])
def test_over_torque_is_clipped_and_flagged(torque: float) -> None:
    drive = enabled_drive(torque)
    assert drive.applied_torque == pytest.approx(LIMIT if torque > 0 else -LIMIT, abs=0)
    assert drive.status_bits == StatusBits.ENABLED | StatusBits.TORQUE_LIMITED
    assert drive.state is DriveState.ENABLED  # clipping, not a fault
    assert drive.counters.clipped_commands == 1
    drive.on_command(cmd(ControlWord.ENABLE, 3.0), 0.001)
    assert drive.status_bits == StatusBits.ENABLED  # the flag follows the current command


def test_torque_at_the_limit_is_not_flagged() -> None:
    drive = enabled_drive(LIMIT)
    assert drive.applied_torque == LIMIT
    assert drive.status_bits == StatusBits.ENABLED


@given(st.floats(-32.767, 32.767, allow_nan=False))
def test_applied_torque_never_exceeds_the_limit(torque: float) -> None:
    drive = enabled_drive(torque)
    assert abs(drive.applied_torque) <= LIMIT
    assert drive.applied_torque == min(max(torque, -LIMIT), LIMIT)


# --- watchdog --------------------------------------------------------------------------------


def test_watchdog_trips_just_after_its_window() -> None:
    drive = enabled_drive(2.0, now=10.0)
    assert drive.tick(10.0 + WATCHDOG) == [Heartbeat(NmtState.OPERATIONAL)]
    assert drive.state is DriveState.ENABLED  # exactly watchdog_s is still in time
    out = drive.tick(10.0 + WATCHDOG + 1e-4)
    assert drive.state is DriveState.FAULT
    assert drive.fault_code is FaultCode.WATCHDOG_TIMEOUT
    assert drive.applied_torque == 0.0
    assert drive.status_bits == StatusBits.FAULT | StatusBits.WATCHDOG_TRIPPED
    (e,) = emcy(out)
    assert (e.error_code, e.fault_code, e.sync_counter) == (
        EmcyCode.RPDO_TIMEOUT, FaultCode.WATCHDOG_TIMEOUT, 1,
    )  # fmt: skip


def test_watchdog_fault_is_latched_until_reset() -> None:
    drive = enabled_drive(2.0)
    drive.tick(0.06)
    for k in range(10):  # later ticks and commands neither clear it nor send another EMCY
        t = 0.07 + 0.01 * k
        assert emcy(drive.tick(t)) == []
        assert drive.on_command(cmd(ControlWord.ENABLE, 2.0), t) == []
        assert drive.state is DriveState.FAULT
        assert drive.applied_torque == 0.0
    assert drive.counters.faults == 1
    drive.on_command(cmd(ControlWord.FAULT_RESET), 0.2)
    assert drive.state is DriveState.DISABLED
    assert drive.status_bits == StatusBits(0)
    drive.on_command(cmd(ControlWord.ENABLE, 1.0), 0.21)
    assert drive.applied_torque == 1.0
    assert emcy(drive.tick(0.21 + WATCHDOG)) == []  # the window restarts at the new enable


def test_each_valid_command_restarts_the_window() -> None:
    drive = enabled_drive()
    for k in range(1, 20):
        t = k * 0.9 * WATCHDOG
        drive.tick(t)
        drive.on_command(cmd(ControlWord.ENABLE, 1.0), t)
    assert drive.state is DriveState.ENABLED


def test_a_late_command_does_not_rescue_the_drive() -> None:
    drive = enabled_drive(2.0)
    out = drive.on_command(cmd(ControlWord.ENABLE, 3.0), WATCHDOG + 0.01)  # no tick in between
    assert drive.state is DriveState.FAULT
    assert drive.applied_torque == 0.0
    assert [e.fault_code for e in emcy(out)] == [FaultCode.WATCHDOG_TIMEOUT]


def test_a_sync_also_checks_the_watchdog() -> None:
    drive = enabled_drive(2.0)
    out = drive.on_sync(2, WATCHDOG + 0.01)
    assert drive.fault_code is FaultCode.WATCHDOG_TIMEOUT
    assert len(emcy(out)) == 1


def test_no_watchdog_while_disabled() -> None:
    drive = make_drive()
    assert emcy(drive.tick(100.0)) == []
    drive.on_command(cmd(ControlWord.ENABLE, 1.0), 100.0)
    drive.on_command(cmd(ControlWord.DISABLE), 100.01)
    assert emcy(drive.tick(200.0)) == []
    assert drive.state is DriveState.DISABLED


def test_malformed_commands_do_not_feed_the_watchdog() -> None:
    drive = enabled_drive(2.0)
    good = encode_torque_command(1.0, ControlWord.ENABLE, 1)
    bad_dlc = good[:3]
    bad_word = good[:2] + bytes([0x33]) + good[3:]
    bad_range = bytes([0x00, 0x80]) + good[2:]  # raw -32768 is not a valid torque
    for k, data in enumerate((bad_dlc, bad_word, bad_range)):
        assert drive.on_payload(data, 0.015 * (k + 1)) == []
        assert drive.applied_torque == 2.0  # ignored, the torque is held
    assert drive.counters.malformed == {Reject.DLC: 1, Reject.ENUM: 1, Reject.RANGE: 1}
    assert drive.counters.commands == 1  # only the enabling one
    out = drive.on_payload(bad_dlc, 0.07)
    assert drive.fault_code is FaultCode.WATCHDOG_TIMEOUT  # not MALFORMED_COMMAND
    assert len(emcy(out)) == 1


def test_on_payload_decodes_a_good_command() -> None:
    drive = make_drive()
    drive.on_payload(encode_torque_command(-1.25, ControlWord.ENABLE, 1), 0.0)
    assert drive.applied_torque == -1.25
    assert drive.counters.commands == 1


# --- counters --------------------------------------------------------------------------------


def test_stale_commands_are_counted_and_applied() -> None:
    drive = enabled_drive(1.0)
    drive.on_sync(2, 0.001)
    drive.on_command(cmd(ControlWord.ENABLE, 2.0, counter=1), 0.002)  # answers the old SYNC
    assert drive.counters.stale_commands == 1
    assert drive.applied_torque == 2.0
    assert drive.state is DriveState.ENABLED  # no fault on sequence


def test_a_period_without_its_command_sets_stale_command() -> None:
    drive = enabled_drive(1.0)  # SYNC 1 answered
    drive.on_sync(2, 0.001)
    assert not drive.status_bits & StatusBits.STALE_COMMAND
    drive.on_sync(3, 0.002)  # SYNC 2 never got its command: 1 N m held over a period
    assert drive.status_bits & StatusBits.STALE_COMMAND
    assert drive.counters.missed_commands == 1
    drive.on_command(cmd(ControlWord.ENABLE, 1.0, 3), 0.0025)
    drive.on_sync(4, 0.003)
    assert not drive.status_bits & StatusBits.STALE_COMMAND


def test_a_disabled_drive_is_never_stale() -> None:
    drive = make_drive()
    for k in range(1, 5):
        drive.on_sync(k, k * 1e-3)
    assert drive.status_bits == StatusBits(0)
    assert drive.counters.missed_commands == 0


# --- heartbeat -------------------------------------------------------------------------------


def heartbeat_times(drive: DriveFirmware, ticks: list[float]) -> list[float]:
    return [t for t in ticks if any(isinstance(f, Heartbeat) for f in drive.tick(t))]


def test_heartbeat_period_on_a_fixed_grid() -> None:
    drive = make_drive(heartbeat_s=0.1)
    ticks = [k * 0.003 for k in range(334)]  # 1 s of 3 ms ticks
    times = heartbeat_times(drive, ticks)
    assert len(times) == 10
    for k, t in enumerate(times):  # each within one tick of its grid point: no drift
        assert k * 0.1 - 1e-9 <= t < k * 0.1 + 0.003


def test_heartbeat_reports_operational() -> None:
    assert make_drive().tick(0.0) == [Heartbeat(NmtState.OPERATIONAL)]


def test_heartbeat_after_a_stall_does_not_burst() -> None:
    drive = make_drive(heartbeat_s=0.1)
    assert heartbeat_times(drive, [0.0, 0.55, 0.56, 0.64, 0.65]) == [0.0, 0.55, 0.65]


def test_heartbeat_zero_disables_it() -> None:
    drive = make_drive(heartbeat_s=0.0)
    assert heartbeat_times(drive, [k * 0.01 for k in range(100)]) == []


# --- settings --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"torque_limit": 0.0}, "drive.torque_limit"),
        ({"watchdog_s": -1.0}, "drive.watchdog_s"),
        ({"heartbeat_s": -0.1}, "drive.heartbeat_s"),
        ({"watchdog": 0.1}, "drive.watchdog"),
    ],
)
def test_bad_drive_settings_name_their_key(data: dict[str, float], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        build(DriveConfig, data, "rig.yaml", "drive")
    assert info.value.key == key
    assert str(info.value).startswith(f"rig.yaml: {key}: ")
