"""The frame codec against the DBC (byte for byte, through cantools) and its rejections."""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
from importlib.resources import as_file, files

import can
import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sdc_hil.bus import frames as p
from sdc_hil.errors import FrameError

IDS = p.FrameIds()  # node 1, the node the DBC is written for

with as_file(p.DBC_PATH) as _path:
    _db = cantools.database.load_file(_path)
assert isinstance(_db, cantools.database.can.Database)
DB = _db

SCALED = {
    "motor_position": p.POSITION,
    "link_position": p.POSITION,
    "motor_velocity": p.VELOCITY,
    "link_velocity": p.VELOCITY,
    "torque": p.TORQUE,
    "disturbance_torque": p.TORQUE,
}


def scaled(scaling: p.Scaling) -> st.SearchStrategy[float]:
    return st.floats(-scaling.maximum, scaling.maximum, allow_nan=False)


COUNTERS = st.integers(1, 240)
ECHOES = st.integers(0, 240)
FRAMES: dict[type[p.Frame], st.SearchStrategy[p.Frame]] = {
    p.Sync: st.builds(p.Sync, COUNTERS),
    p.FeedbackPos: st.builds(p.FeedbackPos, scaled(p.POSITION), scaled(p.POSITION)),
    p.FeedbackVel: st.builds(
        p.FeedbackVel,
        scaled(p.VELOCITY),
        scaled(p.VELOCITY),
        st.integers(0, 0x7F).map(p.StatusBits),
        st.sampled_from(p.FaultCode),
        ECHOES,
    ),
    p.TorqueCommand: st.builds(
        p.TorqueCommand, scaled(p.TORQUE), st.sampled_from(p.ControlWord), COUNTERS
    ),
    p.LoadCommand: st.builds(p.LoadCommand, scaled(p.TORQUE), COUNTERS),
    p.Emergency: st.builds(
        p.Emergency,
        st.integers(0, 0xFFFF),
        st.integers(0, 0xFF).map(p.ErrorRegister),
        st.sampled_from(p.FaultCode),
        ECHOES,
    ),
    p.Heartbeat: st.builds(p.Heartbeat, st.sampled_from(p.NmtState)),
}


def status_signal(flag: p.StatusBits) -> str:
    assert flag.name is not None
    return f"status_{flag.name.lower()}"


def signals_of(frame: p.Frame) -> dict[str, int | float]:
    """The frame as cantools signal values: field names are signal names, enums are ints,
    and the FEEDBACK_VEL status byte is one signal per bit."""
    values: dict[str, int | float] = {}
    for f in dataclasses.fields(frame):
        value = getattr(frame, f.name)
        if f.name == "status":
            values |= {status_signal(flag): int(flag in value) for flag in p.StatusBits}
        else:
            values[f.name] = int(value) if isinstance(value, int) else value  # IntEnum -> int
    return values


def lsb(name: str) -> float:
    return SCALED[name].scale if name in SCALED else 0.0


# --- the codec equals cantools on the DBC ---------------------------------------------------


@pytest.mark.parametrize("frame_type", p.FRAME_TYPES, ids=lambda t: t.NAME)
@given(data=st.data())
def test_encode_matches_cantools_byte_for_byte(frame_type: type[p.Frame], data: st.DataObject):
    frame = data.draw(FRAMES[frame_type])
    arbitration_id, payload = p.encode(frame, IDS)
    message = DB.get_message_by_frame_id(arbitration_id)
    assert message.name == frame_type.NAME
    assert len(payload) == message.length == frame_type.DLC
    # strict=True (the default): cantools also checks every signal is given and in [min, max]
    assert payload == message.encode(signals_of(frame), strict=True)


@pytest.mark.parametrize("frame_type", p.FRAME_TYPES, ids=lambda t: t.NAME)
@given(data=st.data())
def test_decode_matches_cantools(frame_type: type[p.Frame], data: st.DataObject):
    frame = data.draw(FRAMES[frame_type])
    arbitration_id, payload = p.encode(frame, IDS)
    message = DB.get_message_by_frame_id(arbitration_id)
    theirs = message.decode(payload, decode_choices=False)
    assert isinstance(theirs, dict)
    sent = signals_of(frame)
    ours = signals_of(p.decode(arbitration_id, payload, IDS))
    assert set(theirs) == set(sent) == set(ours)
    for name, value in sent.items():
        their = theirs[name]
        assert isinstance(their, int | float), name  # decode_choices=False: numbers only
        # quantisation is at most half an LSB; allow one
        assert math.isclose(their, value, rel_tol=0.0, abs_tol=lsb(name)), name
        assert ours[name] == their, name  # both compute raw * scale: exactly equal


@pytest.mark.parametrize("frame_type", p.FRAME_TYPES, ids=lambda t: t.NAME)
@given(data=st.data())
def test_decodes_what_cantools_encodes(frame_type: type[p.Frame], data: st.DataObject):
    frame = data.draw(FRAMES[frame_type])
    message = DB.get_message_by_name(frame_type.NAME)
    payload = message.encode(signals_of(frame))
    back = p.decode(message.frame_id, payload, IDS)
    assert type(back) is frame_type
    for name, value in signals_of(back).items():
        assert math.isclose(value, signals_of(frame)[name], rel_tol=0.0, abs_tol=lsb(name)), name


# --- the DBC layout is the codec's layout ---------------------------------------------------


def test_dbc_ids_are_the_node_1_defaults():
    assert {m.name for m in DB.messages} == {t.NAME for t in p.FRAME_TYPES}
    for frame_type in p.FRAME_TYPES:
        assert DB.get_message_by_name(frame_type.NAME).frame_id == IDS.id_of(frame_type)
    assert (IDS.sync, IDS.feedback_pos, IDS.feedback_vel, IDS.torque_cmd) == (
        0x080, 0x181, 0x281, 0x201,
    )  # fmt: skip
    assert (IDS.load_cmd, IDS.emcy, IDS.heartbeat) == (0x301, 0x081, 0x701)


def test_frame_ids_follow_the_node_id():
    ids = p.FrameIds(node_id=0x2A)
    assert ids.sync == 0x080  # SYNC carries no node id
    assert (ids.feedback_pos, ids.feedback_vel, ids.torque_cmd) == (0x1AA, 0x2AA, 0x22A)
    assert (ids.load_cmd, ids.emcy, ids.heartbeat) == (0x32A, 0x0AA, 0x72A)
    assert len(ids.by_id) == len(p.FRAME_TYPES)  # no two frames share an id
    assert len(p.FrameIds(127).by_id) == len(p.FRAME_TYPES)


@pytest.mark.parametrize("node_id", [0, 128, -1, True, 1.0])
def test_frame_ids_reject_bad_node_id(node_id: int):
    with pytest.raises(FrameError, match="node_id"):
        p.FrameIds(node_id)


@pytest.mark.parametrize("frame_type", p.FRAME_TYPES, ids=lambda t: t.NAME)
def test_dbc_signal_layout(frame_type: type[p.Frame]):
    message = DB.get_message_by_name(frame_type.NAME)
    assert message.length == frame_type.DLC
    names = [f.name for f in dataclasses.fields(frame_type)]
    if "status" in names:
        at = names.index("status")
        names[at : at + 1] = [status_signal(flag) for flag in p.StatusBits]
    assert [s.name for s in message.signals] == names  # same names, in the same order
    for signal in message.signals:
        assert signal.byte_order == "little_endian", signal.name
        assert signal.offset == 0 and not signal.is_float, signal.name
        assert signal.comment, f"{signal.name} has no CM_ comment"
        if signal.name in SCALED:
            scaling = SCALED[signal.name]
            assert signal.is_signed and signal.unit == scaling.unit
            assert signal.scale == scaling.scale
            assert (signal.minimum, signal.maximum) == (-scaling.maximum, scaling.maximum)
            assert 2 ** (signal.length - 1) - 1 == scaling.raw_limit
        else:
            assert not signal.is_signed and signal.scale == 1, signal.name
            assert signal.length in (1, 8, 16), signal.name
    assert message.comment


def test_dbc_counters_and_status_bits():
    for name in ("SYNC", "TORQUE_CMD", "LOAD_CMD"):
        counter = DB.get_message_by_name(name).get_signal_by_name("counter")
        assert (counter.minimum, counter.maximum) == (p.COUNTER_FIRST, p.COUNTER_LAST)
    for name in ("FEEDBACK_VEL", "EMCY"):
        echo = DB.get_message_by_name(name).get_signal_by_name("sync_counter")
        assert (echo.minimum, echo.maximum) == (0, p.COUNTER_LAST)
    feedback_vel = DB.get_message_by_name("FEEDBACK_VEL")
    for flag in p.StatusBits:
        bit = feedback_vel.get_signal_by_name(status_signal(flag))
        assert (bit.start, bit.length) == (32 + flag.bit_length() - 1, 1)


@pytest.mark.parametrize(
    ("message", "signal", "enum_type"),
    [
        ("TORQUE_CMD", "control_word", p.ControlWord),
        ("FEEDBACK_VEL", "fault_code", p.FaultCode),
        ("EMCY", "fault_code", p.FaultCode),
        ("EMCY", "error_code", p.EmcyCode),
        ("HEARTBEAT", "nmt_state", p.NmtState),
    ],
)
def test_dbc_value_tables_are_the_enums(message: str, signal: str, enum_type: type[enum.IntEnum]):
    sig = DB.get_message_by_name(message).get_signal_by_name(signal)
    assert sig.choices is not None
    assert {value: str(name) for value, name in sig.choices.items()} == {
        m.value: m.name for m in enum_type
    }
    if enum_type is not p.EmcyCode:  # any EMCY code is accepted, the DBC range is all of uint16
        assert (sig.minimum, sig.maximum) == (min(enum_type), max(enum_type))


def test_cycle_frames_are_cyclic_in_the_dbc():
    for frame_type in p.FRAME_TYPES:
        cycle_time = DB.get_message_by_name(frame_type.NAME).cycle_time
        assert cycle_time == (1 if frame_type in p.CYCLE_FRAMES else None), frame_type.NAME


def test_dbc_is_a_package_resource():
    resource = files("sdc_hil") / "data" / "sdc_hil.dbc"
    assert resource.is_file()
    assert resource.read_text() == p.DBC_PATH.read_text()


# --- rejections -----------------------------------------------------------------------------


@pytest.mark.parametrize("frame_type", p.FRAME_TYPES, ids=lambda t: t.NAME)
@pytest.mark.parametrize("delta", [-1, 1])
def test_wrong_dlc_is_rejected(frame_type: type[p.Frame], delta: int):
    with pytest.raises(FrameError, match=f"wrong DLC: {frame_type.NAME}"):
        p.decode(IDS.id_of(frame_type), bytes(frame_type.DLC + delta), IDS)


@pytest.mark.parametrize("arbitration_id", [0x000, 0x182, 0x185, 0x7FF, 0x601])
def test_unknown_id_is_rejected(arbitration_id: int):
    with pytest.raises(FrameError, match=f"unknown id: {arbitration_id:#05x}"):
        p.decode(arbitration_id, bytes(8), IDS)


@pytest.mark.parametrize(
    ("arbitration_id", "data", "match"),
    [
        (0x201, b"\x00\x00\x01\x01", "unknown enum value: control_word=1"),
        (0x201, b"\x00\x00\x0f\x00", "out of range: counter=0"),
        (0x201, b"\x00\x80\x0f\x01", "out of range: torque raw -32768"),
        (0x301, b"\x00\x80\x01", "out of range: disturbance_torque raw -32768"),
        (0x080, b"\xf1", "out of range: counter=241"),
        (0x181, b"\x00\x00\x00\x80\x00\x00\x00\x00", "out of range: motor_position raw"),
        (0x181, b"\x00\x00\x00\x00\x00\x00\x00\x80", "out of range: link_position raw"),
        (0x281, b"\x00\x80\x00\x00\x00\x00\x00\x00", "out of range: motor_velocity raw"),
        (0x281, b"\x00\x00\x00\x00\x80\x00\x00\x00", "unknown enum value: status=0x80"),
        (0x281, b"\x00\x00\x00\x00\x00\x07\x00\x00", "unknown enum value: fault_code=7"),
        (0x281, b"\x00\x00\x00\x00\x00\x00\xf1\x00", "out of range: sync_counter=241"),
        (0x081, b"\x00\x00\x00\x09\x00\x00\x00\x00", "unknown enum value: fault_code=9"),
        (0x701, b"\x03", "unknown enum value: nmt_state=3"),
        (0x701, b"\x85", "unknown enum value: nmt_state=133"),  # node-guarding toggle bit
    ],
)
def test_out_of_range_fields_are_rejected(arbitration_id: int, data: bytes, match: str):
    with pytest.raises(FrameError, match=match):
        p.decode(arbitration_id, data, IDS)


def test_reserved_bytes_are_ignored_and_foreign_emcy_codes_accepted():
    vel = p.decode(0x281, b"\x01\x00\xff\xff\x03\x00\x07\xaa", IDS)
    assert vel == p.FeedbackVel(0.01, -0.01, p.StatusBits(3), p.FaultCode.NONE, 7)
    emcy = p.decode(0x081, b"\x10\x43\x09\x00\x00\xff\xff\xff", IDS)  # 0x4310: over-temperature
    assert emcy == p.Emergency(0x4310, p.ErrorRegister(9), p.FaultCode.NONE, 0)


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        ({"is_extended_id": True}, "extended-id"),
        ({"is_remote_frame": True, "data": b""}, "remote"),
        ({"is_error_frame": True}, "error"),
        ({"is_fd": True}, "CAN FD"),
    ],
)
def test_decode_message_rejects_non_classic_frames(flags: dict[str, object], match: str):
    fields: dict[str, object] = {"arbitration_id": 0x181, "data": bytes(8), "is_extended_id": False}
    msg = can.Message(**(fields | flags))  # type: ignore[arg-type]
    with pytest.raises(FrameError, match=f"not a classic data frame: .*{match}"):
        p.decode_message(msg, IDS)


def test_decode_message_accepts_a_classic_frame():
    data = p.encode_torque_command(-1.5, p.ControlWord.ENABLE, 9)
    msg = can.Message(arbitration_id=IDS.torque_cmd, data=data, is_extended_id=False)
    assert p.decode_message(msg, IDS) == p.TorqueCommand(-1.5, p.ControlWord.ENABLE, 9)


@pytest.mark.parametrize(
    ("encode", "match"),
    [
        (lambda: p.encode_torque_command(32.768, p.ControlWord.ENABLE, 1), r"torque=32\.768"),
        (lambda: p.encode_torque_command(-40.0, p.ControlWord.ENABLE, 1), "torque=-40.0"),
        (lambda: p.encode_torque_command(math.nan, p.ControlWord.ENABLE, 1), "not finite"),
        (lambda: p.encode_torque_command(1.0, 0x01, 1), "control_word=1"),
        (lambda: p.encode_torque_command(1.0, p.ControlWord.ENABLE, 0), "counter=0"),
        (lambda: p.encode_load_command(math.inf, 1, clip=True), "disturbance_torque=inf"),
        (lambda: p.encode_sync(241), "counter=241"),
        (lambda: p.encode_sync(1.0), "counter=1.0 is not an integer"),  # type: ignore[arg-type]
        (lambda: p.encode_feedback_pos(0.0, 1e6), "link_position=1000000.0"),
        (lambda: p.encode_feedback_vel(400.0, 0.0, 0, 0, 0), "motor_velocity=400.0"),
        (lambda: p.encode_feedback_vel(0.0, 0.0, 0x80, 0, 0), "status=0x80"),
        (lambda: p.encode_feedback_vel(0.0, 0.0, 0, 42, 0), "fault_code=42"),
        (lambda: p.encode_emergency(0x10000, 0, 0), "error_code=65536"),
        (lambda: p.encode_heartbeat(0x06), "nmt_state=6"),
    ],
)
def test_encode_out_of_range_raises_naming_the_signal(encode, match: str):
    with pytest.raises(FrameError, match=match):
        encode()


def test_cantools_refuses_the_same_out_of_range_torque():
    message = DB.get_message_by_name("TORQUE_CMD")
    with pytest.raises(cantools.database.EncodeError):
        message.encode({"torque": 32.768, "control_word": 15, "counter": 1})


def test_torques_clip_only_when_asked():
    most = p.encode_torque_command(32.767, p.ControlWord.ENABLE, 1)
    assert p.encode_torque_command(50.0, p.ControlWord.ENABLE, 1, clip=True) == most
    assert p.encode(p.TorqueCommand(-50.0, p.ControlWord.ENABLE, 1), IDS, clip=True)[1] == (
        p.encode_torque_command(-32.767, p.ControlWord.ENABLE, 1)
    )
    assert p.encode_load_command(-99.0, 3, clip=True) == p.encode_load_command(-32.767, 3)
    with pytest.raises(FrameError, match="torque"):
        p.encode(p.TorqueCommand(-50.0, p.ControlWord.ENABLE, 1), IDS)


# --- counters and reject statistics ---------------------------------------------------------


def test_counter_wraps_like_canopen_sync():
    assert [p.next_counter(c) for c in (1, 2, 239, 240)] == [2, 3, 240, 1]
    with pytest.raises(FrameError, match="counter=0"):
        p.next_counter(0)


def test_counter_check_reports_gaps_and_repeats_and_resynchronises():
    check = p.CounterCheck("sync echo")
    for counter in (238, 239, 240, 1, 2):  # the first is taken as is; wrap 240 -> 1
        check.check(counter)
    with pytest.raises(FrameError, match=r"sync echo: expected 3, got 5 \(2 missed\)"):
        check.check(5)
    check.check(6)  # resynchronised on 5: one loss is reported once
    with pytest.raises(FrameError, match=r"counter out of sequence: sync echo: .*\(repeated\)"):
        check.check(6)
    with pytest.raises(FrameError, match="sync echo=0"):
        check.check(0)
    check.expect(100)
    with pytest.raises(FrameError, match="expected 100, got 7"):
        check.check(7)
    check.reset()
    check.check(42)
    assert check.expected == 43


def test_reject_counters_count_by_reason():
    rejects = p.RejectCounters()
    assert str(rejects) == "no rejects"
    bad = [(0x181, bytes(7)), (0x181, bytes(9)), (0x555, bytes(8)), (0x701, b"\x03")]
    for arbitration_id, data in bad:
        try:
            p.decode(arbitration_id, data, IDS)
        except FrameError as error:
            rejects.record(error)
    rejects.record(FrameError("raised elsewhere"))
    assert rejects == {
        p.Reject.DLC: 2,
        p.Reject.UNKNOWN_ID: 1,
        p.Reject.ENUM: 1,
        p.Reject.OTHER: 1,
    }
    assert str(rejects).startswith("wrong DLC: 2")


def test_emergency_for_every_fault():
    for fault in p.FaultCode:
        emcy = p.emergency_for(fault, sync_counter=17)
        arbitration_id, data = p.encode(emcy, IDS)
        assert p.decode(arbitration_id, data, IDS) == emcy
        assert (emcy.error_code == p.EmcyCode.NO_ERROR) == (fault is p.FaultCode.NONE)
        generic = bool(emcy.error_register & p.ErrorRegister.GENERIC)
        assert generic == (fault is not p.FaultCode.NONE)


# --- decode on arbitrary input --------------------------------------------------------------

ANY_ID = st.one_of(st.sampled_from(sorted(IDS.by_id)), st.integers(-1, 0x800))
ANY_DATA = st.one_of(
    st.sampled_from(sorted({t.DLC for t in p.FRAME_TYPES})).flatmap(
        lambda n: st.binary(min_size=n, max_size=n)
    ),  # the right length often, so the field checks are reached
    st.binary(max_size=9),
    st.binary(max_size=64),
)


@given(arbitration_id=ANY_ID, data=ANY_DATA)
def test_decode_raises_only_frame_error(arbitration_id: int, data: bytes):
    try:
        frame = p.decode(arbitration_id, data, IDS)
    except FrameError:
        return
    # whatever decodes re-encodes to a frame that decodes the same (reserved bytes aside)
    again_id, again = p.encode(frame, IDS)
    assert again_id == arbitration_id
    assert p.decode(again_id, again, IDS) == frame


@given(
    arbitration_id=ANY_ID,
    data=st.binary(max_size=8),
    extended=st.booleans(),
    remote=st.booleans(),
    error=st.booleans(),
)
def test_decode_message_raises_only_frame_error(
    arbitration_id: int, data: bytes, extended: bool, remote: bool, error: bool
):
    msg = can.Message(
        arbitration_id=max(arbitration_id, 0),
        data=data,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=error,
        check=False,
    )
    with contextlib.suppress(FrameError):
        p.decode_message(msg, IDS)


# --- bus load -------------------------------------------------------------------------------


def test_frame_bits_worst_case():
    assert [p.frame_bits(n) for n in (0, 1, 3, 4, 8)] == [52, 62, 82, 92, 132]
    # with the 3-bit intermission this is Davis et al.'s 55 + 10 n for 11-bit identifiers
    assert all(p.frame_bits(n) + p.INTERMISSION_BITS == 55 + 10 * n for n in range(9))
    with pytest.raises(FrameError, match="dlc=9"):
        p.frame_bits(9)


def test_bus_load_at_1khz_on_1mbit():
    # SYNC 62 + 2 x FEEDBACK 132 + TORQUE_CMD 92 + LOAD_CMD 82 = 500 bits, + 5 x 3 intermission
    assert p.cycle_bits(intermission=False) == 500
    assert p.cycle_bits() == 515
    assert p.bus_load(1000.0, 1_000_000.0) == pytest.approx(0.515, abs=1e-12)
    assert p.bus_load(intermission=False) == pytest.approx(0.500, abs=1e-12)
    without_load = tuple(t for t in p.CYCLE_FRAMES if t is not p.LoadCommand)
    assert p.bus_load(frames=without_load) == pytest.approx(0.430, abs=1e-12)
