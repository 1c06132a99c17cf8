"""`sdc-hil calibrate`: encoder zeros, identification on the emulated rig, the calibration file.

The emulator runs in process over a virtual bus, in lockstep and seeded, so every run here is
deterministic. The scenario is Table 1 (the true plant: J_m -23 %, I_m +50 %, K_m -12 % against
the scenario's nominal, Coulomb and viscous friction on both sides) with its nominal model made
deliberately wrong (J_0 x2, K_m x0.6): identification must recover the true rig from there, and
the controller must track better on what it found.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from firmware_sim.plant import Encoders
from firmware_sim.rig import RigConfig
from sdc_hil.bus.emulated import rig_of
from sdc_hil.calibration.cli import register
from sdc_hil.calibration.excitation import ExcitationSettings
from sdc_hil.calibration.file import (
    Calibration,
    Fit,
    apply_calibration,
    load_calibration,
    write_calibration,
    zero_offsets,
    zeroed,
)
from sdc_hil.calibration.identify import CalibrationError, IdentifyOptions, identify
from sdc_hil.calibration.session import (
    COUNT,
    IdentifyRun,
    Target,
    measure_zero,
    run_identify,
    zero_from_readings,
)
from sdc_hil.errors import ConfigError
from sdc_hil.experiments.metrics import compute
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.experiments.runner import run
from sdc_hil.runtime.foreground import Interrupted
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.encoders import EncoderParams
from sdc_hil.schema.scenario import Scenario

pytestmark = pytest.mark.timeout(240)

MOTOR_ZERO, LINK_ZERO = 3000, -1500  # counts: the emulated rig's encoder mounting offsets


def wrong_nominal() -> Scenario:
    s = load_named("table1_limit_0.50", trials=None)
    n = s.nominal
    return replace(s, trials=1, nominal=replace(n, J_0=2 * n.J_0, K_m=0.6 * n.K_m))


def rig_with_zeros(s: Scenario, seed: int = 1, **plant: Any) -> RigConfig:
    rig = rig_of(s, seed)
    return replace(rig, plant=replace(rig.plant, **plant), encoders=replace(
        rig.encoders, motor_zero_counts=MOTOR_ZERO, link_zero_counts=LINK_ZERO))


# --- encoder zero offsets of the emulated rig ----------------------------------------------


def test_encoder_offsets_shift_positions_only() -> None:
    state = [0.3, 1.5, 0.29, 1.4]
    plain = Encoders(EncoderParams(noise_counts=0.5, velocity_source="tracking",
                                   velocity_noise=0.02), 1e-3, seed=4)
    shifted = Encoders(EncoderParams(noise_counts=0.5, velocity_source="tracking",
                                     velocity_noise=0.02, motor_zero_counts=123,
                                     link_zero_counts=-45), 1e-3, seed=4)
    for _ in range(3):
        a, b = plain.sample(state), shifted.sample(state)
        assert (b.motor_counts - a.motor_counts, b.link_counts - a.link_counts) == (123, -45)
        assert (b.theta_dot, b.q_dot) == (a.theta_dot, a.q_dot)
        assert b.theta - a.theta == pytest.approx(123 * shifted.motor_resolution, abs=1e-12)


def test_difference_velocity_is_unaffected_by_the_offset() -> None:
    plain = Encoders(EncoderParams.ideal(), 1e-3)
    shifted = Encoders(replace(EncoderParams.ideal(), motor_zero_counts=-9, link_zero_counts=9),
                       1e-3)
    for x in ([0.0, 0, 0.0, 0], [0.01, 0, 0.02, 0]):
        assert plain.sample(x).theta_dot == shifted.sample(x).theta_dot


@pytest.mark.parametrize(("yaml_text", "message"), [
    ("encoders: {motor_zero_counts: 1.5}\n", "rig.yaml: encoders.motor_zero_counts: expected an "
     "integer"),
    ("encoders: {link_zero_counts: 131072}\n", "rig.yaml: encoders.link_zero_counts: "
     "link_zero_counts must be an int within one revolution"),
])
def test_bad_encoder_offsets_name_file_and_key(tmp_path: Path, yaml_text: str,
                                               message: str) -> None:
    path = tmp_path / "rig.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ConfigError) as info:
        RigConfig.from_file(path)
    assert str(info.value).removeprefix(f"{tmp_path}/").startswith(message), str(info.value)
    assert "\n" not in str(info.value)


def test_rig_file_documents_the_offsets() -> None:
    rig = RigConfig.from_file(Path(__file__).resolve().parents[1] / "config" / "rig.yaml")
    assert (rig.encoders.motor_zero_counts, rig.encoders.link_zero_counts) == (0, 0)


# --- calibrate zero --------------------------------------------------------------------------


@pytest.mark.parametrize("at", [0.0, 0.2])
def test_zero_finds_the_offsets_within_two_counts(at: float) -> None:
    s = wrong_nominal()
    z = measure_zero(Target(emulate=rig_with_zeros(s)), s, seconds=0.5, at=at)
    # The joint rests at 0 rad; `at` declares this pose to be that angle.
    assert z.motor_zero_rad / COUNT == pytest.approx(MOTOR_ZERO - at / COUNT, abs=2)
    assert z.link_zero_rad / COUNT == pytest.approx(LINK_ZERO - at / COUNT, abs=2)
    assert z.samples == 500 and max(z.scatter_counts) < 1.0  # 0.5 count noise + rounding


def test_zero_refuses_a_moving_joint() -> None:
    s = wrong_nominal()
    rig = rig_with_zeros(s, initial_state=(0.0, 0.5, 0.0, 0.5))
    with pytest.raises(CalibrationError, match="the joint is moving"):
        measure_zero(Target(emulate=rig), s)


def test_zero_refuses_noisy_readings() -> None:
    s = wrong_nominal()
    rig = rig_with_zeros(s)
    rig = replace(rig, encoders=replace(rig.encoders, noise_counts=20.0))
    with pytest.raises(CalibrationError, match="noisy"):
        measure_zero(Target(emulate=rig), s)


def test_ctrl_c_during_zero_stops_the_reading_and_is_never_lost() -> None:
    """SIGINT once the reading is under way (our handler in place): Interrupted at the next
    sample, not a reading run to its end (120 s of lockstep samples here)."""
    s = wrong_nominal()

    def interrupt_once_reading() -> None:
        deadline = time.monotonic() + 60
        while getattr(signal.getsignal(signal.SIGINT), "__name__", "") != "_sighandler_noop":
            if time.monotonic() > deadline:
                return
            time.sleep(0.01)
        time.sleep(0.1)  # some samples in
        os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=interrupt_once_reading)
    sender.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(Interrupted, match="nothing written, the drive stayed disabled"):
            measure_zero(Target(emulate=rig_with_zeros(s)), s, seconds=120.0)
    finally:
        sender.join()
    assert time.monotonic() - t0 < 60
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back


def test_zero_refuses_without_feedback() -> None:
    x = np.zeros((100, 4))
    valid = np.zeros(100, dtype=bool)
    valid[:50] = True
    with pytest.raises(CalibrationError, match="only 50 of 100 feedback samples"):
        zero_from_readings(x, valid, 1.0)


# --- the calibration file --------------------------------------------------------------------


def identified_calibration(**changes: object) -> Calibration:
    fit = Fit(residual_rms=0.004, condition_number=4.4, samples=3000, rel_stderr_J_m=7e-4,
              rel_stderr_I_m=1e-3, rel_stderr_K_m=9e-4)
    cal = Calibration(J_m=5.4e-4, I_m=1.5e-3, K_m=34.0, coulomb_motor=0.2, viscous_motor=5e-3,
                      coulomb_link=0.05, viscous_link=2e-3, motor_zero_rad=0.14,
                      link_zero_rad=-0.07, method="zero+identify", scenario="table1",
                      excitation_s=10.0, fit=fit)
    return replace(cal, **changes)  # type: ignore[arg-type]


def test_calibration_file_round_trips(tmp_path: Path) -> None:
    cal = identified_calibration()
    path = write_calibration(cal, tmp_path / "sub" / "cal.yaml")
    assert load_calibration(path) == cal
    zero_only = Calibration(J_m=7e-4, I_m=1e-3, K_m=38.5, method="zero", motor_zero_rad=0.1)
    assert load_calibration(write_calibration(zero_only, path)) == zero_only


def test_calibration_file_is_written_atomically(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_calibration(identified_calibration(), tmp_path / "cal.yaml")
    before = path.read_text()

    def crash(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        write_calibration(identified_calibration(K_m=1.0), path)
    assert path.read_text() == before  # the old file, whole
    assert os.listdir(tmp_path) == ["cal.yaml"]  # and no temporary left behind


@pytest.mark.parametrize(("text", "message"), [
    ("I_m: 1.0e-3\nK_m: 38.5\n", "cal.yaml: J_m: required key is missing"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: -3\n", "cal.yaml: K_m: K_m must be finite and positive"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: 38.5\nJ_0: 1\n", "cal.yaml: J_0: unknown key"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: 38.5\ncoulomb_motor: -0.1\n",
     "cal.yaml: coulomb_motor: coulomb_motor must be finite and >= 0"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: 38.5\ncreated: yesterday\n",
     "cal.yaml: created: created must be an ISO 8601 time"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: 38.5\nmethod: identify\n",
     "cal.yaml: fit: fit must be given exactly when the method includes identify"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: 38.5\nmethod: guess\n", "cal.yaml: method: method must be"),
    ("J_m: 7e-4\nI_m: 1e-3\nK_m: 38.5\nmotor_zero_rad: .nan\n",
     "cal.yaml: motor_zero_rad: expected a finite number"),
    ("J_m: [1\n", "cal.yaml: malformed YAML"),
])
def test_bad_calibration_files_give_one_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "cal.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_calibration(path)
    got = str(info.value).removeprefix(f"{tmp_path}/")
    assert got.startswith(message), got
    assert "\n" not in got


def test_missing_calibration_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="missing.yaml: file not found"):
        load_calibration(tmp_path / "missing.yaml")


def test_apply_calibration_replaces_the_nominal_model_only() -> None:
    s = wrong_nominal()
    cal = identified_calibration()
    t = apply_calibration(s, cal)
    assert (t.nominal.J_0, t.nominal.I_m, t.nominal.K_m) == (cal.J_m, cal.I_m, cal.K_m)
    assert replace(t, nominal=s.nominal) == s
    with pytest.raises(ConfigError, match="nominal.N_m: gear ratio 1 differs"):
        apply_calibration(s, identified_calibration(N_m=50.0))


def test_zeroed_subtracts_in_place() -> None:
    cal = identified_calibration()
    x = np.array([1.0, 2.0, 3.0, 4.0])
    assert zeroed(x, cal) is x
    assert_allclose(x, [1.0 - 0.14, 2.0, 3.0 + 0.07, 4.0], rtol=0, atol=1e-15)
    assert_allclose(zero_offsets(cal), [0.14, 0.0, -0.07, 0.0], rtol=0, atol=0)


# --- identification --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def calibrated() -> IdentifyRun:
    """zero, then a 10 s identification run, on the rig with offsets (about 8 s)."""
    s = wrong_nominal()
    target = Target(emulate=rig_with_zeros(s))
    z = measure_zero(target, s)
    base = Calibration.nominal_of(s).with_steps("zero", motor_zero_rad=z.motor_zero_rad,
                                                link_zero_rad=z.link_zero_rad)
    return run_identify(target, s, base, seconds=10.0)


@pytest.mark.slow
def test_identify_recovers_the_true_rig_within_5_percent(calibrated: IdentifyRun) -> None:
    cal, p = calibrated.calibration, wrong_nominal().plant
    # The bias is the trapezoid rule over a sample (observed errors: docs/operations.md).
    assert_allclose([cal.J_m, cal.I_m, cal.K_m], [p.J_m, p.I_m, p.K_m], rtol=0.05)
    # Friction: looser, the viscous terms are small against the inertia.
    assert_allclose([cal.coulomb_motor, cal.coulomb_link], [p.coulomb_motor, p.coulomb_link],
                    rtol=0.1)
    assert_allclose([cal.viscous_motor, cal.viscous_link], [p.viscous_motor, p.viscous_link],
                    rtol=0.3)
    assert cal.method == "zero+identify" and cal.excitation_s == pytest.approx(10.0)
    assert cal.motor_zero_rad / COUNT == pytest.approx(MOTOR_ZERO, abs=2)
    assert cal.fit is not None and cal.fit.condition_number < 20
    assert max(cal.fit.rel_stderr_J_m, cal.fit.rel_stderr_I_m, cal.fit.rel_stderr_K_m) < 0.01


@pytest.mark.slow
def test_identify_on_a_synchronous_drive_regresses_on_the_torque_that_acted() -> None:
    """A drive that applies each torque at the next SYNC: the excitation predicts with that
    delay, and the regression pairs each interval with the command that acted in it."""
    s = replace(wrong_nominal(), drive=DriveTiming(Application.SYNCHRONOUS))
    target = Target(emulate=rig_of(s, 1))
    run = run_identify(target, s, Calibration.nominal_of(s), seconds=10.0)
    cal, p = run.calibration, s.plant
    assert_allclose([cal.J_m, cal.I_m, cal.K_m], [p.J_m, p.I_m, p.K_m], rtol=0.05)
    # The same record taken as if each torque acted at once: the inertias come out wrong.
    rec, n = run.loop.record, run.loop.cycles
    naive = identify(rec.x[:n], rec.u[:n], s.ts, 1.0, rec.valid[:n])
    assert abs(naive.J_m / p.J_m - 1) > 0.05 or abs(naive.K_m / p.K_m - 1) > 0.05


@pytest.mark.slow
def test_identify_without_link_friction(calibrated: IdentifyRun) -> None:
    rec, n = calibrated.loop.record, calibrated.loop.cycles
    x = rec.x[:n] - zero_offsets(calibrated.calibration)
    found = identify(x, rec.u[:n], 1e-3, 1.0, rec.valid[:n], IdentifyOptions(link_friction=False))
    assert (found.coulomb_link, found.viscous_link) == (0.0, 0.0)
    assert math.isnan(found.stderr["coulomb_link"])
    p = wrong_nominal().plant
    # The unmodelled link friction biases all three (by a few %: docs/operations.md).
    assert_allclose([found.J_m, found.I_m, found.K_m], [p.J_m, p.I_m, p.K_m], rtol=0.1)


@pytest.mark.slow
def test_excitation_stays_inside_the_limits(calibrated: IdentifyRun) -> None:
    s = wrong_nominal()
    x = calibrated.true_x
    assert x is not None
    margin = ExcitationSettings().margin_fraction * (s.limits.upper - s.limits.lower)
    for angle in (x[:, 0] / s.plant.N_m, x[:, 2]):
        assert s.limits.lower + margin <= angle.min() and angle.max() <= s.limits.upper - margin
    assert np.max(np.abs(calibrated.loop.record.u)) <= 0.5 * s.limits.torque_max + 1e-9


@pytest.mark.slow
def test_excitation_stays_inside_the_limits_with_50_percent_more_inertia() -> None:
    s = load_named("table1_limit_0.50", trials=None)
    n = s.nominal
    rig = rig_with_zeros(s, seed=2, J_m=1.5 * n.J_0, I_m=1.5 * n.I_m)
    base = Calibration.nominal_of(s).with_steps(
        "zero", motor_zero_rad=MOTOR_ZERO * COUNT, link_zero_rad=LINK_ZERO * COUNT)
    r = run_identify(Target(emulate=rig), s, base, seconds=6.0)
    assert r.true_x is not None
    margin = ExcitationSettings().margin_fraction * (s.limits.upper - s.limits.lower)
    for angle in (r.true_x[:, 0], r.true_x[:, 2]):
        assert s.limits.lower + margin <= angle.min() and angle.max() <= s.limits.upper - margin
    assert_allclose([r.calibration.J_m, r.calibration.I_m], [1.5 * n.J_0, 1.5 * n.I_m],
                    rtol=0.05)


@pytest.mark.slow
def test_identified_model_tracks_better_than_the_wrong_one(calibrated: IdentifyRun) -> None:
    s = wrong_nominal()
    fixed = apply_calibration(s, calibrated.calibration)
    for name, ratio in (("sdc_mpc", 0.5), ("lqr_cbf", 0.8)):
        wrong = compute(s, run(s, name, s.seed))["rmse"]
        good = compute(fixed, run(fixed, name, s.seed))["rmse"]
        # Observed RMSE, wrong -> identified model: docs/operations.md (Calibration).
        assert wrong is not None and good is not None
        assert good < ratio * wrong, (name, good, wrong)


def test_identify_refuses_too_few_samples() -> None:
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(5000, 4)), rng.normal(size=5000)
    with pytest.raises(CalibrationError, match="too few valid samples to identify: 1499 intervals"):
        identify(x[:1500], u[:1500], 1e-3, 1.0)
    valid = np.ones(5000, dtype=bool)
    valid[::2] = False  # every other feedback missed: no interval has both ends measured
    with pytest.raises(CalibrationError, match="too few valid samples to identify: 0 intervals"):
        identify(x, u, 1e-3, 1.0, valid)


def test_identify_refuses_a_joint_at_rest() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 1e-4, (5000, 4))  # encoder and velocity noise, nothing moving
    with pytest.raises(CalibrationError, match="excitation too poor: no signal for J_m, K_m"):
        identify(x, np.zeros(5000), 1e-3, 1.0)


@pytest.mark.slow
def test_identify_refuses_a_slow_single_sine() -> None:
    s = load_named("table1_limit_0.50", trials=None)
    poor = ExcitationSettings(dither_fraction=0.0, frequencies_hz=(0.5,))
    with pytest.raises(CalibrationError, match="excitation too poor"):
        run_identify(Target(emulate=rig_of(s, 1)), s, Calibration.nominal_of(s), 5.0, poor)


# --- the command line ------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sdc-hil")
    register(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_zero_writes_the_file_and_keeps_the_model(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from sdc_hil.bus.emulated import write_rig

    s = wrong_nominal()
    rig_file = write_rig(rig_with_zeros(s), tmp_path / "rig.yaml")
    out = tmp_path / "cal.yaml"
    write_calibration(identified_calibration(method="identify", motor_zero_rad=0.0,
                                             link_zero_rad=0.0), out)
    args = parser().parse_args(["calibrate", "zero", "--scenario", "table1_limit_0.50",
                                "--emulate", "--emulate-rig", str(rig_file), "--out", str(out),
                                "--at", "0.1"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert f"wrote {out}" in text and "+3000.0 counts" not in text  # --at shifts them
    cal = load_calibration(out)
    assert cal.method == "zero+identify" and cal.K_m == 34.0  # the model is kept
    assert cal.link_zero_rad == pytest.approx(LINK_ZERO * COUNT - 0.1, abs=2 * COUNT)


def test_cli_bad_scenario_is_a_config_error(tmp_path: Path) -> None:
    args = parser().parse_args(["calibrate", "identify", "--scenario", str(tmp_path / "no.yaml"),
                                "--emulate", "--out", str(tmp_path / "cal.yaml")])
    with pytest.raises(ConfigError, match="no.yaml: file not found"):
        args.func(args)
    assert not (tmp_path / "cal.yaml").exists()


@pytest.mark.slow
def test_cli_identify_prints_the_table(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.yaml"
    args = parser().parse_args(["calibrate", "identify", "--scenario", "table1_limit_0.50",
                                "--emulate", "--seconds", "4", "--out", str(out)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    for word in ("identified", "std err", "before", "change", "J_m", "K_m", "condition number",
                 f"wrote {out}"):
        assert word in text
    cal = load_calibration(out)
    assert cal.method == "identify" and math.isclose(cal.excitation_s, 4.0)
    assert cal.K_m == pytest.approx(34.0, rel=0.05)


def test_the_daemon_runs_on_a_calibration_file(tmp_path: Path) -> None:
    """`sdc-hil run --calibration FILE` (or `calibration:` in its config): the controller's
    nominal model is the calibrated one and the loop subtracts the encoder zeros."""
    from sdc_hil.service.config import ServiceConfig, Start
    from sdc_hil.service.daemon import plan

    cal = Calibration(J_m=6.1e-4, I_m=1.4e-3, K_m=30.5, motor_zero_rad=0.01,
                      link_zero_rad=-0.02, method="zero")
    path = write_calibration(cal, tmp_path / "calibration.yaml")
    p = plan(ServiceConfig(scenario="table1_limit_0.50", start=Start.SCENARIO,
                           calibration=str(path)), emulate=False)
    n = p.scenario.nominal
    assert (n.J_0, n.I_m, n.K_m) == (6.1e-4, 1.4e-3, 30.5)
    np.testing.assert_array_equal(p.zero, [0.01, 0.0, -0.02, 0.0])
    bad = tmp_path / "bad.yaml"
    bad.write_text("J_m: -1\nI_m: 1.0e-3\nK_m: 38.5\n")
    with pytest.raises(ConfigError, match="bad.yaml: J_m"):
        plan(ServiceConfig(scenario="table1_limit_0.50", start=Start.SCENARIO,
                           calibration=str(bad)), emulate=False)
