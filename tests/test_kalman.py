"""The Kalman-filter DOB (core/kalman.py): convergence on the nominal model, with and without an
input delay; the controllers' use of it; which estimator a scenario gets."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from sdc_hil.core.kalman import KalmanNoise, KalmanObserver, augmented, kalman_gain
from sdc_hil.core.lqr import LqrCbfController
from sdc_hil.core.model import DiscreteModel, JointParams, discretize
from sdc_hil.core.mpc import MpcController
from sdc_hil.core.observer import DisturbanceObserver
from sdc_hil.core.registry import FACTORIES, make_controller, scenario_controller
from sdc_hil.errors import ConfigError
from sdc_hil.experiments.metrics import summarize
from sdc_hil.experiments.runner import run
from sdc_hil.schema.controller import ControllerSettings, Estimator
from sdc_hil.schema.encoders import EncoderParams, VelocitySource
from sdc_hil.schema.limits import Limits
from sdc_hil.schema.scenario import Scenario, estimator, find_scenario, load_scenario

NOMINAL = JointParams(J_0=0.70e-3, I_m=1.0e-3, K_m=38.5, N_m=1.0)
TS = 1e-3
RES = 2 * math.pi / 2**17
D_TRUE = np.array([150.0, -900.0])  # rad/s^2: a motor-side and a link-side load
NOISE = KalmanNoise.of(ControllerSettings(), EncoderParams(noise_counts=5.0))
DELAYS = pytest.mark.parametrize("delay", [0.0, 0.4 * TS, TS])


def simulate(m: DiscreteModel, steps: int, seed: int, sigma: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nominal model (with its torque in flight when delayed) under random torques and the
    constant D_TRUE; returns the true joint states, the torques and the measurements handed to
    the filter: positions (plus Gaussian noise sigma, rad), velocities deliberately wrong."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, steps)
    z = np.zeros(m.n)
    z[:4] = [0.1, 2.0, 0.05, -1.0]
    x = np.zeros((steps, 4))
    meas = np.zeros((steps, 4))
    for t in range(steps):
        x[t] = z[:4]
        meas[t] = [z[0] + sigma * rng.normal(), 50.0, z[2] + sigma * rng.normal(), -50.0]
        z = m.A @ z + m.B * u[t] + m.Bd @ D_TRUE  # z[4], when delayed, becomes u[t]
    return x, u, meas


def run_filter(kf: KalmanObserver, m: DiscreteModel, u: np.ndarray, meas: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The filter as a controller runs it: estimate, then advance with the torque applied."""
    xs, ds = np.zeros((len(u), 4)), np.zeros((len(u), 2))
    w = np.zeros(m.n)
    for t in range(len(u)):
        w[:4] = meas[t]
        if m.delayed:
            w[4] = u[t - 1] if t else 0.0  # the torque in flight: known, not estimated
        ds[t] = kf.estimate(w)
        xs[t] = w[:4]
        kf.advance(w, ds[t], float(u[t]))
    return xs, ds


@DELAYS
def test_converges_to_the_true_state_and_a_constant_disturbance(delay: float) -> None:
    m = discretize(NOMINAL, TS, "zoh", delay)
    assert m.delayed == (delay > 0)
    kf = KalmanObserver(m, NOISE)
    x, u, meas = simulate(m, 1500, seed=3)
    xs, ds = run_filter(kf, m, u, meas)
    # Exact positions on the exact model: the error decays to rounding, whatever the start.
    assert_allclose(xs[-200:], x[-200:], rtol=0.0, atol=1e-6)
    assert_allclose(ds[-200:], np.broadcast_to(D_TRUE, (200, 2)), rtol=0.0, atol=1e-3)
    assert np.abs(ds[0] - D_TRUE).max() > 100.0  # it did start far off


@DELAYS
def test_noisy_errors_match_the_filters_own_covariance(delay: float) -> None:
    m = discretize(NOMINAL, TS, "zoh", delay)
    kf = KalmanObserver(m, NOISE)
    sigma = math.sqrt(NOISE.motor_var)
    x, u, meas = simulate(m, 6000, seed=5, sigma=sigma)
    xs, ds = run_filter(kf, m, u, meas)
    Az, _, _, H = augmented(m)
    post = (np.eye(6) - kf.K @ H) @ kf.P  # steady-state posterior covariance
    err_v = (xs[1000:, [1, 3]] - x[1000:, [1, 3]]).std(axis=0)
    err_d = (ds[1000:] - D_TRUE).std(axis=0)
    # Without process noise in the simulation the errors are smaller than P says, not larger.
    assert np.all(err_v < 1.2 * np.sqrt(np.diag(post)[[1, 3]]))
    assert np.all(err_d < 1.2 * np.sqrt(np.diag(post)[[4, 5]]))
    assert np.all(np.abs((ds[1000:] - D_TRUE).mean(axis=0)) < 0.2 * err_d + 1.0)  # unbiased


def test_error_dynamics_are_stable_and_the_margin_eigenvalue_in_range() -> None:
    m = discretize(NOMINAL, TS, "zoh")
    K, P = kalman_gain(m, NOISE)
    Az, _, _, H = augmented(m)
    assert np.max(np.abs(np.linalg.eigvals((np.eye(6) - K @ H) @ Az))) < 1.0
    lam = KalmanObserver(m, NOISE).eigenvalue
    assert 0.0 < lam < 1.0
    # Noisier encoders: a slower filter, so a larger equivalent eigenvalue.
    quiet = KalmanNoise.of(ControllerSettings(kalman_min_noise_counts=0.0),
                           EncoderParams(noise_counts=0.0))
    assert KalmanObserver(m, quiet).eigenvalue < lam


def test_measurement_noise_from_the_encoders_and_the_setting() -> None:
    enc = EncoderParams(motor_counts_per_rev=2**17, link_counts_per_rev=2**16, noise_counts=5.0)
    n = KalmanNoise.of(ControllerSettings(), enc)
    assert_allclose(n.motor_var, (1 / 12 + 25.0) * RES**2, rtol=1e-12)
    assert_allclose(n.link_var, (1 / 12 + 25.0) * (2 * RES) ** 2, rtol=1e-12)
    assert_allclose(n.d2_var, ControllerSettings().kalman_d2_noise ** 2)
    # Finer encoders are taken as kalman_min_noise_counts (5) noisy; noisier ones as they are.
    fine = KalmanNoise.of(ControllerSettings(), EncoderParams(noise_counts=0.0))
    assert_allclose(fine.motor_var, (1 / 12 + 25.0) * RES**2, rtol=1e-12)
    coarse = KalmanNoise.of(ControllerSettings(), EncoderParams(noise_counts=8.0))
    assert_allclose(coarse.motor_var, (1 / 12 + 64.0) * RES**2, rtol=1e-12)
    bare = KalmanNoise.of(ControllerSettings(kalman_min_noise_counts=0.0),
                          EncoderParams(noise_counts=0.0))
    assert_allclose(bare.motor_var, RES**2 / 12, rtol=1e-12)  # quantization alone


def test_correct_input_equals_advancing_with_the_applied_torque() -> None:
    m = discretize(NOMINAL, TS, "zoh", 0.5 * TS)
    a, b = KalmanObserver(m, NOISE), KalmanObserver(m, NOISE)
    x = np.array([0.1, 0.0, 0.1, 0.0, 0.3])
    for kf in (a, b):
        kf.estimate(x.copy())
    a.advance(x, np.zeros(2), 1.0)
    a.correct_input(0.5)
    b.advance(x, np.zeros(2), 1.5)
    y = np.array([0.2, 0.0, 0.15, 0.0, 1.5])
    assert_allclose(a.estimate(y.copy()), b.estimate(y.copy()), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_every_controller_takes_the_filter(name: str) -> None:
    m = discretize(NOMINAL, TS, "zoh")
    c = make_controller(name, m, ControllerSettings(), Limits(), NOISE)
    assert isinstance(c.observer, KalmanObserver)  # type: ignore[attr-defined]
    # Velocities are not read: two measurements differing only there give the same torque.
    u1 = c.step(np.array([0.1, 0.0, 0.1, 0.0]), 0.2)
    c.reset()
    u2 = c.step(np.array([0.1, 99.0, 0.1, -99.0]), 0.2)
    assert math.isfinite(u1) and u1 == pytest.approx(u2, abs=1e-6)
    without = make_controller(name, m, ControllerSettings(), Limits())
    assert not isinstance(getattr(without, "observer", None), KalmanObserver)


def _scenario(**encoders: object) -> Scenario:
    return Scenario(name="t", encoders=EncoderParams(**encoders))  # type: ignore[arg-type]


def test_default_estimator_rule() -> None:
    assert estimator(_scenario()) is Estimator.DOB  # tracking velocities, half a count
    assert estimator(_scenario(noise_counts=1.0)) is Estimator.DOB
    assert estimator(_scenario(noise_counts=1.5)) is Estimator.KALMAN
    assert estimator(_scenario(velocity_source=VelocitySource.DIFFERENCE,
                               noise_counts=0.0)) is Estimator.KALMAN
    noisy = _scenario(noise_counts=5.0)
    for chosen in Estimator:  # an explicit setting wins both ways
        s = dataclasses.replace(noisy, controller=ControllerSettings(estimator=chosen))
        assert estimator(s) is chosen
    for name in ("table1_limit_0.50", "table1_limit_0.45", "table2_group1", "table2_group2",
                 "infeasible_load"):  # the paper's tables keep the DOB
        ctrl = scenario_controller(find_scenario(name), "sdc_mpc")
        assert isinstance(ctrl, MpcController) and isinstance(ctrl.observer,
                                                              DisturbanceObserver)
    s = find_scenario("table2_difference_noise")
    assert estimator(s) is Estimator.KALMAN
    assert isinstance(scenario_controller(s, "lqr_cbf"), LqrCbfController)
    assert isinstance(scenario_controller(s, "lqr_cbf").observer, KalmanObserver)  # type: ignore[attr-defined]


def test_estimator_key_in_a_scenario_file(tmp_path: Path) -> None:
    good = tmp_path / "good.yaml"
    good.write_text("name: g\ncontroller: {estimator: kalman, kalman_min_noise_counts: 2.0}\n")
    s = load_scenario(good)
    assert s.controller.estimator is Estimator.KALMAN and estimator(s) is Estimator.KALMAN
    assert s.controller.kalman_min_noise_counts == 2.0
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: b\ncontroller: {estimator: luenberger}\n")
    with pytest.raises(ConfigError, match="controller.estimator"):
        load_scenario(bad)
    for key, value in (("kalman_d1_noise", "0.0"), ("kalman_d2_noise", ".inf"),
                       ("kalman_min_noise_counts", "-1.0"), ("kalman_velocity_noise", ".nan")):
        bad.write_text(f"name: b\ncontroller: {{{key}: {value}}}\n")
        with pytest.raises(ConfigError, match=key):
            load_scenario(bad)
    with pytest.raises(ValueError, match="estimator"):
        ControllerSettings(estimator="luenberger")  # type: ignore[arg-type]


def test_noisy_difference_velocities_no_limit_cycle() -> None:
    """Issue 12's scenario, one trial: the Kalman filter keeps SDC-MPC near its noise-free run;
    the DOB on the same sensors does not (what the filter is for)."""
    noisy = dataclasses.replace(find_scenario("table2_difference_noise"), trials=1)
    clean = dataclasses.replace(find_scenario("table2_group1"), trials=1)
    ref = summarize(clean, [run(clean, "sdc_mpc", clean.seed)])
    kf = summarize(noisy, [run(noisy, "sdc_mpc", noisy.seed)])
    dob_s = dataclasses.replace(noisy, controller=ControllerSettings(estimator=Estimator.DOB))
    dob = summarize(dob_s, [run(dob_s, "sdc_mpc", noisy.seed)])
    assert kf["mvf"] < 2.0 * ref["mvf"] and kf["rmse"] < 2.0 * ref["rmse"]  # type: ignore[operator]
    assert kf["max_violation"] <= 1e-3  # type: ignore[operator]
    assert dob["mvf"] > 2.0 * ref["mvf"]  # type: ignore[operator]
