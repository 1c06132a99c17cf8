"""The input-delay discretizations against a fine-step simulation of the continuous model."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from sdc_hil.core.cbf import AdaptiveMargin, horizon_rows
from sdc_hil.core.model import Discretization, JointParams, continuous, discretize
from sdc_hil.core.mpc import build_qp
from sdc_hil.core.observer import DisturbanceObserver
from sdc_hil.core.prediction import condense
from sdc_hil.experiments.delays import delayed
from sdc_hil.experiments.experiment import run_experiment
from sdc_hil.runtime.jitter import JitterLog, format_summary
from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.scenario import find_scenario
from sdc_hil.service.daemon import at_period

PARAMS = JointParams(J_0=0.54e-3, I_m=1.0e-3, K_m=38.5, N_m=1.0)
TS = 1e-3
FINE = 2000  # RK4 sub-steps a period: the switching instants below fall on this grid


def _rk4(Ac: np.ndarray, f: np.ndarray, x: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """x' = Ac x + f with f constant, integrated by RK4."""
    for _ in range(steps):
        k1 = Ac @ x + f
        k2 = Ac @ (x + 0.5 * dt * k1) + f
        k3 = Ac @ (x + 0.5 * dt * k2) + f
        k4 = Ac @ (x + dt * k3) + f
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _continuous_run(x0: np.ndarray, u: np.ndarray, d: np.ndarray, delay: float) -> np.ndarray:
    """States at every sample when u[k] acts from t_k + delay to t_(k+1) + delay."""
    cm = continuous(PARAMS)
    dt = TS / FINE
    first = round(delay / dt)
    x, u_prev, out = x0.copy(), 0.0, [x0.copy()]
    for k in range(len(u)):
        x = _rk4(cm.Ac, cm.Bc * u_prev + cm.Bdc @ d[k], x, dt, first)
        x = _rk4(cm.Ac, cm.Bc * u[k] + cm.Bdc @ d[k], x, dt, FINE - first)
        u_prev = float(u[k])
        out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("fraction", [0.0, 0.3, 0.5, 0.7, 1.0])
def test_delayed_zoh_model_matches_the_continuous_plant(fraction: float) -> None:
    rng = np.random.default_rng(7)
    steps = 30
    u = rng.uniform(-5.0, 5.0, steps)
    d = rng.uniform(-50.0, 50.0, (steps, 2))
    x0 = np.array([0.1, -2.0, 0.05, 1.0])
    truth = _continuous_run(x0, u, d, fraction * TS)
    m = discretize(PARAMS, TS, Discretization.ZOH, input_delay=fraction * TS)
    z = np.append(x0, 0.0) if m.delayed else x0.copy()
    for k in range(steps):
        z = m.A @ z + m.B * u[k] + m.Bd @ d[k]
        assert_allclose(z[:4], truth[k + 1], rtol=1e-9, atol=1e-11)
    assert m.delayed == (fraction > 0)


def test_undelayed_model_is_unchanged_and_the_delay_splits_the_zoh_input() -> None:
    plain = discretize(PARAMS, TS, Discretization.ZOH)
    zero = discretize(PARAMS, TS, Discretization.ZOH, input_delay=0.0)
    assert zero.n == 4 and np.array_equal(zero.A, plain.A) and np.array_equal(zero.B, plain.B)
    for fraction in (0.3, 1.0):
        m = discretize(PARAMS, TS, Discretization.ZOH, input_delay=fraction * TS)
        gamma0, gamma1 = m.B[:4], m.A[:4, 4]
        assert_allclose(gamma0 + gamma1, plain.B, rtol=1e-12, atol=1e-15)  # Gamma0 + Gamma1
        assert_allclose(m.A[:4, :4], plain.A, rtol=1e-12, atol=1e-15)
        assert m.B[4] == 1.0 and not m.A[4].any() and m.C[4] == 0.0
    sync = discretize(PARAMS, TS, Discretization.ZOH, input_delay=TS)
    assert not sync.B[:4].any()  # next-SYNC application: u(k) does not act within its period


def test_delayed_euler_splits_the_input_by_the_delay() -> None:
    m = discretize(PARAMS, TS, Discretization.EULER, input_delay=0.25 * TS)
    plain = discretize(PARAMS, TS, Discretization.EULER)
    assert_allclose(m.B[:4], 0.75 * plain.B, rtol=1e-12)
    assert_allclose(m.A[:4, 4], 0.25 * plain.B, rtol=1e-12)


@pytest.mark.parametrize("delay", [-1e-6, 1.5e-3, float("nan"), float("inf")])
def test_a_delay_outside_one_period_is_refused(delay: float) -> None:
    with pytest.raises(ValueError, match="input delay"):
        discretize(PARAMS, TS, Discretization.ZOH, input_delay=delay)


@pytest.mark.slow
@pytest.mark.parametrize("drive", [DriveTiming(Application.ON_RECEIPT, 0.5e-3),
                                   DriveTiming(Application.ON_RECEIPT, 1.0e-3),
                                   DriveTiming(Application.SYNCHRONOUS)],
                         ids=["on_receipt-0.5Ts", "on_receipt-1.0Ts", "synchronous"])
def test_delay_aware_sdc_mpc_holds_the_limit_where_the_unaware_one_crosses_it(
        drive: DriveTiming) -> None:
    """table2_group1 (the load pushes the held joint at its limit) on a delayed drive."""
    s = replace(find_scenario("table2_group1"), trials=1)
    aware = run_experiment(delayed(s, drive, aware=True), ("sdc_mpc",))[0].summary
    unaware = run_experiment(delayed(s, drive, aware=False), ("sdc_mpc",))[0].summary
    assert aware["max_violation"] <= 1e-3
    assert unaware["max_violation"] > 1e-3  # the delay is what the aware model takes care of
    assert aware["rmse"] < 0.004  # undelayed: 0.0025 rad


@pytest.mark.parametrize("lag", [1, 2])
def test_the_adaptive_margin_is_exact_for_a_step_disturbance_from_lag_samples_on(
        lag: int) -> None:
    """After a step e0 the DOB error is e0 lam^t; the estimate from the increment over `lag`
    samples equals it from t = lag on (lag 2 is what a delayed model uses)."""
    rows = horizon_rows(condense(discretize(PARAMS, TS, "zoh", TS), 10), 0.5, 0.5, True)
    lam, e0, d_old = 0.9, np.array([300.0, -40.0]), np.array([-50.0, 10.0])
    margin = AdaptiveMargin(rows, lam, scale=1.0, cap=1.0, lag=lag)
    for _ in range(3):  # converged on the old disturbance: no margin
        assert_allclose(margin(d_old.copy()), 0.0, atol=0.0)
    for t in range(8):
        m = margin(d_old + e0 * (1.0 - lam**t))  # d_hat(t) = d_new - e0 lam^t
        if t >= lag:
            assert_allclose(m, rows.margin_gain @ np.abs(e0 * lam**t), rtol=1e-9)
    with pytest.raises(ValueError, match="at least one sample"):
        AdaptiveMargin(rows, lam, 1.0, 1.0, lag=0)


@pytest.mark.slow
def test_on_a_synchronous_drive_sdc_mpc_tracks_table1_better_than_lqr_cbf() -> None:
    """Table 1's sine clipped at the limit, one period of input delay, both delay-aware. The
    one-sample margin chattered at the limit here (MVF 18 rad/s, RMSE above LQR + CBF's)."""
    s = replace(find_scenario("table1_limit_0.50"), trials=1)
    sync = delayed(s, DriveTiming(Application.SYNCHRONOUS), aware=True)
    lqr, sdc = (r.summary for r in run_experiment(sync, ("lqr_cbf", "sdc_mpc")))
    assert sdc["rmse"] < lqr["rmse"] and sdc["mae"] < lqr["mae"]
    assert sdc["mvf"] < 1.1 * lqr["mvf"]  # no chatter: the peak speed is the reference's
    assert sdc["max_violation"] <= 1e-3


def test_the_loop_counts_commands_sent_later_than_the_modelled_delay() -> None:
    log = JitterLog(capacity=8, period_us=1000.0, modelled_delay_us=500.0)
    for command_us in (120.0, 499.0, 501.0, 900.0, float("nan")):  # nan: no command this cycle
        log.record(10.0, 300.0, 60.0, 700.0, command_us)
    summary = log.summary()
    assert summary["late_commands"] == 2 and summary["modelled_delay_us"] == 500.0
    assert "2 commands reached the drive later than the modelled input delay of 500 us" in (
        format_summary(summary))
    unchecked = JitterLog(capacity=8, period_us=1000.0)  # lockstep: the plant waits
    unchecked.record(10.0, 300.0, 60.0, 700.0, 900.0)
    assert unchecked.summary()["late_commands"] == 0
    assert "later than" not in format_summary(unchecked.summary())


def test_the_demo_judges_a_run_against_its_targets() -> None:
    from sdc_hil.experiments.demo import judge

    s = find_scenario("table2_group1")  # the load step at 1.6 s
    good = {"max_violation": 0.0, "settling_time": 0.09}
    jitter = {"deadline_miss_ratio": 0.0005, "cycles": 3000, "skipped_periods": 1}
    v = judge(s, good, jitter, None, 3.0)
    assert [x.passed for x in v] == [True, True, True, True]
    assert "of 3001 periods" in v[0].text  # the denominator: the periods that elapsed
    bad = judge(s, {"max_violation": 2.5e-3, "settling_time": None},
                {"deadline_miss_ratio": 0.2, "cycles": 3000, "skipped_periods": 40},
                "no valid feedback for 50 cycles", 3.0)
    assert [x.passed for x in bad] == [False, False, False, False]
    assert "2.500 mrad" in bad[1].text and "safe stop: no valid feedback" in bad[3].text
    short = judge(s, {"max_violation": 0.0, "settling_time": None}, jitter, None, 1.0)
    assert short[2].passed and "no load step in this run" in short[2].text


def _unconstrained_loop_radius(ts: float, r: float) -> float:
    """Spectral radius of SDC-MPC without its CBF rows (the law the QP gives off the limits:
    its terminal cost makes it the LQR) with the DOB, on a synchronous drive, on the true motor
    inertia 0.54e-3 of the built-in rigs while the model has J_0 = 0.70e-3."""
    s = ControllerSettings(r=r)
    m = discretize(JointParams(), ts, Discretization.ZOH, ts)
    true = discretize(JointParams(J_0=0.54e-3), ts, Discretization.ZOH, ts)
    qp = build_qp(m, s, with_cbf=False)
    Kx, Kd = (-np.linalg.solve(qp.P, c)[0] for c in (qp.c_x, qp.c_d))  # u = Kx x + Kd d_hat
    obs = DisturbanceObserver(m, s.pole)
    L, n = obs.L, m.n
    E, LB = np.eye(2) - L @ m.Bd, L @ m.B
    Ku_x = Kx + Kd @ L  # d_hat = z + L x
    A = np.zeros((n + 2, n + 2))  # [x; z]
    A[:n, :n] = true.A + np.outer(true.B, Ku_x)
    A[:n, n:] = np.outer(true.B, Kd)
    A[n:, :n] = -L @ m.A + E @ L - np.outer(LB, Ku_x)
    A[n:, n:] = E - np.outer(LB, Kd)
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def test_at_500_hz_the_paper_input_weight_leaves_the_delayed_loop_unstable_on_the_rig() -> None:
    """docs/controller.md, "500 Hz": the weights ask for the same bandwidth at any rate; one
    period of 2 ms in flight leaves too little gain margin for the 30 % input-gain error."""
    assert _unconstrained_loop_radius(1e-3, 0.01) < 0.99  # 1 kHz: stable
    assert _unconstrained_loop_radius(2e-3, 0.01) > 1.05  # 500 Hz: the 145 Hz limit cycle
    assert _unconstrained_loop_radius(2e-3, 0.16) < 0.99  # the 500 Hz input weight


TUNED_500HZ = {"r": 0.16, "pole_link": -300.0}  # docs/controller.md, "500 Hz"


def test_at_500_hz_on_a_synchronous_drive_the_link_pole_holds_the_limit_under_the_load_step(
        ) -> None:
    """Lockstep, 2 ms, one period in flight. With the link channel of the DOB at its own faster
    pole the load step is met in time; with the paper's one pole it crosses the limit."""
    s = at_period(replace(find_scenario("table2_group1"), trials=1), 2e-3)
    sync = delayed(s, DriveTiming(Application.SYNCHRONOUS), aware=True)
    tuned = replace(sync, controller=replace(sync.controller, **TUNED_500HZ))
    held = run_experiment(tuned, ("sdc_mpc",))[0].summary
    assert held["max_violation"] <= 1e-3
    assert held["rmse"] < 0.004  # 1 kHz: 0.0028 rad
    assert held["mvf"] < 10.0  # no limit cycle (the paper's r at 500 Hz: 58 rad/s)
    one_pole = replace(tuned, controller=replace(tuned.controller, pole_link=None))
    assert run_experiment(one_pole, ("sdc_mpc",))[0].summary["max_violation"] > 5e-3


def test_a_demo_at_another_rate_says_the_weights_are_not_tuned_for_it() -> None:
    from sdc_hil.experiments.cli import _tuning_note

    note = _tuning_note("table2_group1", 1e-3, 2e-3)
    assert note.startswith("note: table2_group1's controller is tuned at 1000 Hz; at 500 Hz")
    assert note.endswith("(tuned for 500 Hz: --scenario table2_group1_500hz)")
    assert "--scenario" not in _tuning_note("table2_group1", 1e-3, 5e-4)  # no 2 kHz variant


def test_the_loops_periodic_summary_has_the_printed_figures_without_histograms() -> None:
    log = JitterLog(capacity=16, period_us=1000.0, histogram_us=1000)
    for k in range(10):
        log.record(10.0 + k, 300.0, 60.0 + k, 700.0 + 50 * k)
    full, brief = log.summary(), log.summary(histograms=False)
    assert full["cycle_total"]["histogram_us"] == {str(700 + 50 * k): 1 for k in range(6)}
    assert full["cycle_total"]["overflow"] == brief["cycle_total"]["overflow"] == 4
    assert "histogram_us" not in brief["cycle_total"]
    assert format_summary(brief) == format_summary(full)
