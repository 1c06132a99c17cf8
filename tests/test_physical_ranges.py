"""Issue 13, class 5: every number from a user, a file or a socket is finite and in a physical
range, after every derivation.

The class per input: not a number (nan), infinite (inf, 1e999), finite but absurd (1e308,
-1e308), a plausible typo (90 meant as degrees) and, for speeds and bands, a value below what
the encoder can resolve (1e-300 rad/s, a band of 2e-9 rad). Each input is tried with several of
them: the argparse converters every command line shares (schema/argtypes.py), the CLI
commands themselves, the calibration file on load, the daemon's config file and the operator
behind the socket.
"""

from __future__ import annotations

import argparse
import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from sdc_hil.bus.frames import POSITION
from sdc_hil.calibration.file import (
    Calibration,
    apply_calibration,
    load_calibration,
    write_calibration,
)
from sdc_hil.calibration.identify import CalibrationError
from sdc_hil.calibration.session import COUNT, zero_from_readings
from sdc_hil.cli import main
from sdc_hil.errors import ConfigError
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.schema import argtypes, values
from sdc_hil.schema.limits import AngleLimits, Limits
from sdc_hil.schema.loop import LoopSettings
from sdc_hil.service.command.operator import CommandRefused, JogSettings, load_soft_limits
from sdc_hil.service.config import load_service_config
from tests.test_operator import run

NOT_FINITE = ["nan", "inf", "-inf", "1e999", "-1e999"]
ABSURD = ["1e308", "-1e308"]


def refused(convert, text: str) -> str:
    with pytest.raises(argparse.ArgumentTypeError) as err:
        convert(text)
    return str(err.value)


def test_the_encoder_count_is_the_position_frames_resolution() -> None:
    assert values.ENCODER_COUNT_RAD == POSITION.scale == COUNT
    assert 47.9e-6 < values.ENCODER_COUNT_RAD < 48e-6


@pytest.mark.parametrize("text", [*NOT_FINITE, *ABSURD, "90", "-7", "x"])
def test_angles_outside_one_revolution_are_refused(text: str) -> None:
    assert "\n" not in refused(argtypes.angle, text)
    assert "\n" not in refused(argtypes.non_negative_angle, text)


def test_angles_within_one_revolution_are_taken() -> None:
    assert [argtypes.angle(t) for t in ("0", "-0.5", "1.5707", "6.28")] == [0, -0.5, 1.5707, 6.28]
    assert "degrees" in refused(argtypes.angle, "90")
    assert refused(argtypes.non_negative_angle, "-0.1") == "must be a non-negative angle, got -0.1"


@pytest.mark.parametrize("text", [*NOT_FINITE, *ABSURD, "1e-300", "0", "-0.2", "4e-5", "400"])
def test_jog_speeds_outside_one_count_a_second_to_the_frames_range_are_refused(text: str) -> None:
    said = refused(argtypes.jog_speed, text)
    assert ("rad/s" in said) == math.isfinite(float(text)), said


def test_jog_speeds_in_range_are_taken() -> None:
    assert argtypes.jog_speed("0.2") == 0.2
    assert argtypes.jog_speed("5e-5") == 5e-5  # just above one count a second
    assert argtypes.jog_speed("327") == 327


@pytest.mark.parametrize("convert,bad,good", [
    (argtypes.period, ["1e-300", "0", "1e-5", "2", *NOT_FINITE, *ABSURD], ["1e-3", "2e-3"]),
    (argtypes.stop_ramp, ["-1", "61", *NOT_FINITE, *ABSURD], ["0", "0.2", "60"]),
    (argtypes.duration(60), ["0", "-1", "61", *NOT_FINITE, *ABSURD], ["1e-3", "0.5", "60"]),
], ids=["period", "stop ramp", "duration"])
def test_times_are_bounded(convert, bad: list[str], good: list[str]) -> None:
    for text in bad:
        refused(convert, text)
    assert [convert(t) for t in good] == [float(t) for t in good]


# --- the command lines ------------------------------------------------------------------------

def _usage(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `sdc-hil ARGV`; it must exit 2 with one line on stderr (argparse's or ours)."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, (argv, err)
    assert "Traceback" not in "\n".join(err)
    return err[-1]


@pytest.mark.parametrize("at", [*NOT_FINITE, *ABSURD, "90", "-45"])
def test_calibrate_zero_refuses_a_pose_that_is_not_an_angle(
        at: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.yaml"
    line = _usage(["calibrate", "zero", "--emulate", "--out", str(out), f"--at={at}"], capsys)
    assert "--at" in line
    assert not out.exists()


@pytest.mark.parametrize("at", ["0.51", "-0.6", "3"])
def test_calibrate_zero_refuses_a_pose_beyond_the_scenarios_limits(
        at: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.yaml"
    line = _usage(["calibrate", "zero", "--emulate", "--out", str(out), f"--at={at}"], capsys)
    assert line.endswith("outside table1_limit_0.50's limits [-0.5, 0.5] rad (the angle is in "
                         "rad, not degrees)"), line
    assert not out.exists()


@pytest.mark.parametrize("seconds", ["1e308", "61", "nan", "0"])
def test_calibrate_refuses_a_reading_time_that_would_size_arrays(
        seconds: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _usage(["calibrate", "zero", "--emulate", "--out", str(tmp_path / "c.yaml"),
            f"--seconds={seconds}"], capsys)


@pytest.mark.parametrize("argv", [
    ["jog", "--to", "0.1", "--speed", "1e-300"],
    ["jog", "--to", "0.1", "--speed", "1e308"],
    ["jog", "--to", "90"],
    ["jog", "--by", "nan"],
    ["limits", "set", "--lower", "0", "--upper", "2e-9"],
    ["limits", "set", "--lower", "0.1", "--upper", "0.10004"],
    ["limits", "set", "--lower", "-1e308", "--upper", "0.5"],
    ["reference", "step", "1e308"],
    ["reference", "sine", "--amplitude", "90", "--frequency", "1"],
    ["reference", "sine", "--amplitude", "0.1", "--frequency", "1", "--offset", "inf"],
], ids=lambda a: " ".join(a))
def test_operator_verbs_refuse_before_asking(argv: list[str], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 with no daemon running: refused here, not by the daemon (that would be exit 3:
    no daemon at the socket)."""
    _usage([*argv, "--socket", str(tmp_path / "none.sock")], capsys)


def test_a_band_one_count_wide_is_asked_for(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["limits", "set", "--lower", "0", "--upper", "4.8e-5",
                 "--socket", str(tmp_path / "none.sock")])
    assert code == 3  # valid: the daemon is asked (and is not there)
    capsys.readouterr()


@pytest.mark.parametrize("argv", [
    ["run", "--scenario", "table2_group1", "--period-s", "1e-300"],
    ["run", "--scenario", "table2_group1", "--stop-ramp-s", "1e308"],
    ["demo", "--seconds", "1e308"],
    ["bench", "--loop", "--seconds", "1e308"],
    ["replay", "x.blf", "--stop-ramp-s", "nan"],
], ids=lambda a: " ".join(a))
def test_other_commands_bound_their_times(argv: list[str],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    _usage(argv, capsys)


# --- bands, jogs and loops from files ---------------------------------------------------------

@pytest.mark.parametrize("lower,upper", [(0.0, 2e-9), (0.1, 0.1 + 4e-5), (-1e-6, 1e-6),
                                         (0.5, 0.5), (math.nan, 0.5)])
def test_a_band_narrower_than_one_encoder_count_is_refused_everywhere(
        lower: float, upper: float, tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        AngleLimits(lower, upper)
    with pytest.raises(ValueError):
        Limits(lower, upper)
    soft = tmp_path / "limits.yaml"
    soft.write_text(f"lower: {lower}\nupper: {upper}\n")
    with pytest.raises(ConfigError):
        load_soft_limits(soft, AngleLimits(-0.6, 0.6))


def test_bands_one_count_wide_and_infinite_ones_are_taken() -> None:
    assert AngleLimits(0.0, values.ENCODER_COUNT_RAD).upper == values.ENCODER_COUNT_RAD
    assert AngleLimits(-math.inf, math.inf).lower == -math.inf  # a loop with no limits


def _config(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "daemon.yaml"
    path.write_text("scenario: table2_group1\nstart: scenario\n" + extra)
    return path


@pytest.mark.parametrize("extra,key", [
    ("jog: {speed: 1.0e-300}\n", "jog.speed"),
    ("jog: {speed: 0}\n", "jog.speed"),
    ("jog: {max_speed: 1.0e+308}\n", "jog.max_speed"),
    ("jog: {speed: 0.5, max_speed: 0.4}\n", "jog.speed"),
    ("loop: {period_s: 1.0e-300}\n", "loop.period_s"),
    ("loop: {period_s: 10}\n", "loop.period_s"),
    ("loop: {stop_ramp_s: 1.0e+308}\n", "loop.stop_ramp_s"),
    ("loop: {startup_timeout_s: -1}\n", "loop.startup_timeout_s"),
    ("limits: {hard: {lower: 0, upper: 2.0e-9}}\n", "limits.hard"),
], ids=lambda v: v if isinstance(v, str) and "." in v and ":" not in v else None)
def test_the_daemon_config_refuses_out_of_range_numbers(extra: str, key: str,
                                                         tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_service_config(_config(tmp_path, extra))
    assert f": {key}" in str(err.value) and "\n" not in str(err.value)


def test_jog_and_loop_defaults_stay_valid() -> None:
    assert JogSettings().speed == 0.2 and LoopSettings().stop_ramp_s == 0.2


# --- calibration files, validated on load, and the zeros derived ------------------------------

@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf", "1.0e+308", "-1.0e+308", "2.0e+5"])
@pytest.mark.parametrize("key", ["motor_zero_rad", "link_zero_rad"])
def test_a_calibration_file_with_an_impossible_zero_is_refused_on_load(
        key: str, value: str, tmp_path: Path) -> None:
    s = load_named("table1_limit_0.50", None)
    path = write_calibration(Calibration.nominal_of(s), tmp_path / "cal.yaml")
    text = path.read_text().replace(f"{key}: 0.0", f"{key}: {value}")
    assert value in text
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_calibration(path)
    assert str(err.value).startswith(f"{path}: {key}: ")


@pytest.mark.parametrize("key,value", [("J_m", "-1.0"), ("K_m", ".nan"), ("N_m", "0"),
                                       ("viscous_link", "-.inf")])
def test_a_calibration_file_with_an_impossible_model_is_refused_on_load(
        key: str, value: str, tmp_path: Path) -> None:
    s = load_named("table1_limit_0.50", None)
    path = write_calibration(Calibration.nominal_of(s), tmp_path / "cal.yaml")
    lines = [f"{key}: {value}" if line.startswith(f"{key}:") else line
             for line in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=f": {key}: "):
        load_calibration(path)


@pytest.mark.parametrize("zero", [POSITION.maximum, -POSITION.maximum + 0.1])
def test_a_zero_that_puts_the_limits_beyond_the_encoder_is_refused(zero: float) -> None:
    s = load_named("table1_limit_0.50", None)
    cal = Calibration.nominal_of(s).with_steps("zero", link_zero_rad=zero)  # valid alone
    with pytest.raises(ConfigError, match="beyond the encoder's range"):
        apply_calibration(s, cal)


@pytest.mark.parametrize("motor,link,at", [
    (5e6, 0.0, 0.0),  # a motor reading beyond the frame's range (an encoder that wrapped)
    (0.0, -POSITION.maximum, 0.3),  # a link reading at the range's edge, the pose past it
    (math.nan, 0.0, 0.0),
])
def test_zeros_derived_beyond_the_encoder_are_refused_before_writing(
        motor: float, link: float, at: float) -> None:
    x = np.zeros((100, 4))
    x[:, 0], x[:, 2] = motor, link
    x[:, [0, 2]] += np.random.default_rng(1).normal(0, COUNT, (100, 2))  # an encoder at rest
    with pytest.raises(CalibrationError, match="zero must be a finite encoder reading"):
        zero_from_readings(x, np.ones(100, dtype=bool), 1.0, at)


# --- the socket's side: the operator ------------------------------------------------------------

def test_the_operator_refuses_jog_speeds_and_bands_below_the_encoders_resolution() -> None:
    pending: dict[str, asyncio.Task[str]] = {}

    def set_limits(lo: float, hi: float):
        def act(op):
            pending[f"{lo},{hi}"] = asyncio.ensure_future(op.set_limits(lo, hi))
        return act

    _, _, script, _ = run({
        10: lambda op: op.enable(),
        20: lambda op: op.jog(to=0.1, speed=1e-300),
        21: lambda op: op.jog(to=0.1, speed=4e-5),
        22: lambda op: op.jog(to=0.1, speed=-1.0),
        23: set_limits(0.0, 2e-9),
        24: set_limits(-1e-6, 1e-6),
        30: lambda op: op.jog(to=0.01, speed=5e-5),  # one count a second and a bit: taken
    }, cycles=40)
    for i in (20, 21, 22):
        assert isinstance(script.results[i], CommandRefused), i
        assert "one encoder count a second" in str(script.results[i])
    for key in ("0.0,2e-09", "-1e-06,1e-06"):
        assert "narrower than one encoder count" in str(pending[key].exception())
    assert str(script.results[30]).startswith("jog")
