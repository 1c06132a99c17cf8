"""Offset-free SDC-MPC: DARE, the condensed QP against an independent solver, offset-free
tracking, CBF forward invariance, the failure paths, and a gear ratio N_m != 1.

Nominal-model closed loops below simulate x(t+1) = A x + B u exactly (no mismatch, no noise),
so any violation is the controller's, not the plant's.
"""

from __future__ import annotations

import math
import re
import sys

import numpy as np
import piqp
import pytest
import quadprog
from numpy.testing import assert_allclose

from sdc_hil.core.controller import Controller
from sdc_hil.core.lqr import input_weight
from sdc_hil.core.model import DiscreteModel, Discretization, JointParams, discretize
from sdc_hil.core.mpc import PIQP_UPDATE_NAMES, MpcController, state_weight, terminal_weight
from sdc_hil.core.registry import make_controller
from sdc_hil.experiments.runner import run
from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.encoders import EncoderParams
from sdc_hil.schema.limits import Limits
from sdc_hil.schema.load import LoadChannel, LoadKind, LoadProfile
from sdc_hil.schema.plant import PlantParams
from sdc_hil.schema.scenario import (
    ReferenceKind,
    ReferenceSpec,
    Scenario,
)

NOMINAL = JointParams(J_0=0.70e-3, I_m=1.0e-3, K_m=38.5, N_m=1.0)
TS = 1e-3
LIMITS = Limits(lower=-0.5, upper=0.5, torque_min=-12.0, torque_max=12.0)
METHODS = pytest.mark.parametrize("method", list(Discretization))
MPC_NAMES = ["sdc_mpc", "mpc", "mpc_dob", "mpc_cbf", "robust_mpc", "sdc_mpc_nomargin",
             "sdc_mpc_hard"]


def model(method: Discretization | str, ts: float = TS) -> DiscreteModel:
    return discretize(NOMINAL, ts, method)


def mpc(name: str, m: DiscreteModel, settings: ControllerSettings | None = None,
        limits: Limits = LIMITS) -> MpcController:
    c = make_controller(name, m, settings or ControllerSettings(), limits)
    assert isinstance(c, MpcController)
    return c


# --- terminal weight: DARE (38) ----------------------------------------------------------------


@METHODS
@pytest.mark.parametrize("ts", [1e-4, 1e-3, 5e-3])
def test_terminal_weight_solves_the_dare(method: Discretization, ts: float) -> None:
    m = model(method, ts)
    s = ControllerSettings()
    Q = state_weight(m, s)
    F = terminal_weight(m, Q, s.r)
    A, B, R = m.A, m.B[:, None], np.array([[s.r]])
    residual = A.T @ F @ A - A.T @ F @ B @ np.linalg.solve(B.T @ F @ B + R, B.T @ F @ A) + Q - F
    assert np.linalg.norm(residual) / np.linalg.norm(F) < 1e-8
    assert_allclose(F, F.T, rtol=0.0, atol=1e-9 * np.abs(F).max())
    assert np.linalg.eigvalsh(0.5 * (F + F.T)).min() > 0.0
    # The stabilizing solution: A - B K is Schur even for Euler's unstable A
    # (docs/controller.md, item 1).
    K = np.linalg.solve(B.T @ F @ B + R, B.T @ F @ A)
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1.0


def test_state_weight_is_output_weight_plus_velocity_weights() -> None:
    m = discretize(JointParams(J_0=0.7e-3, I_m=1e-3, K_m=38.5, N_m=6.0), TS, "zoh")
    s = ControllerSettings(q_angle=1e4, q_velocity=0.5)
    Q = state_weight(m, s)
    expected = np.zeros((4, 4))
    expected[0, 0] = 1e4 / 36.0  # C = [1/N_m 0 0 0]: the weight is on the joint angle
    expected[1, 1] = 0.5 / 36.0  # joint units: on theta_dot / N_m
    expected[3, 3] = 0.5
    assert_allclose(Q, expected, rtol=1e-14, atol=0.0)
    assert input_weight(m, s) == pytest.approx(s.r * 36.0, rel=1e-12)  # on the joint torque


# --- the condensed QP ---------------------------------------------------------------------------


def cost_41(m: DiscreteModel, s: ControllerSettings, x0: np.ndarray, d: np.ndarray,
            U: np.ndarray, x_bar: np.ndarray, u_bar: float) -> float:
    """Cost (41) by simulating the prediction model, F from the DARE as the terminal weight."""
    Q = state_weight(m, s)
    F = terminal_weight(m, Q, s.r)
    x, J = x0.copy(), 0.0
    for u in U:
        dx = x - x_bar
        J += dx @ Q @ dx + s.r * (u - u_bar) ** 2
        x = m.A @ x + m.B * u + m.Bd @ d
    return J + (x - x_bar) @ F @ (x - x_bar)


@METHODS
def test_qp_is_the_cost_41_up_to_a_constant(method: Discretization) -> None:
    """0.5 U'PU + c'U differs from (41) by a term independent of U (the dropped constant)."""
    m = model(method)
    s = ControllerSettings()
    c = mpc("mpc_dob", m, s)
    qp = c.qp
    rng = np.random.default_rng(5)
    for _ in range(5):
        x0 = rng.normal(0.0, [0.2, 3.0, 0.2, 3.0])
        d = rng.normal(0.0, 100.0, 2)
        y_r = rng.uniform(-0.4, 0.4)
        x_bar, u_bar = c.targets(d, y_r)
        lin = qp.c_x @ x0 + qp.c_d @ d + qp.c_r * y_r
        U1, U2 = rng.uniform(-12.0, 12.0, (2, s.horizon))
        q1 = 0.5 * U1 @ qp.P @ U1 + lin @ U1
        q2 = 0.5 * U2 @ qp.P @ U2 + lin @ U2
        J1 = cost_41(m, s, x0, d, U1, x_bar, u_bar)
        J2 = cost_41(m, s, x0, d, U2, x_bar, u_bar)
        assert_allclose(q1 - q2, J1 - J2, rtol=1e-8, atol=1e-8 * max(abs(J1), abs(J2)))


def psi_by_simulation(m: DiscreteModel, x0: np.ndarray, d: np.ndarray, U: np.ndarray,
                      lim: Limits, g1: float, g2: float) -> tuple[np.ndarray, np.ndarray]:
    """[psi_1(0)? , psi_2(0..N-2)] of both barriers from simulated outputs (no margin)."""
    y = [float(m.C @ x0)]
    x = x0.copy()
    for u in U:
        x = m.A @ x + m.B * u + m.Bd @ d
        y.append(float(m.C @ x))
    y = np.array(y)
    out = []
    for h in (lim.upper - y, y - lim.lower):
        psi1 = h[1:] - (1.0 - g1) * h[:-1]
        psi2 = psi1[1:] - (1.0 - g2) * psi1[:-1]
        rows = [psi1[:1]] if m.method is Discretization.ZOH else []  # CB != 0 only under ZOH
        out.append(np.concatenate([*rows, psi2]))
    return out[0], out[1]


@METHODS
def test_cbf_rows_are_the_discrete_hocbf_along_the_horizon(method: Discretization) -> None:
    m = model(method)
    s = ControllerSettings(gamma1=0.3, gamma2=0.6)
    cbf = mpc("sdc_mpc_nomargin", m, s).qp.cbf
    assert cbf is not None
    rng = np.random.default_rng(9)
    for _ in range(5):
        x0 = rng.normal(0.0, [0.2, 3.0, 0.2, 3.0])
        d = rng.normal(0.0, 100.0, 2)
        U = rng.uniform(-12.0, 12.0, s.horizon)
        # Row form: Gu U <= base + Hx x0 + Hd d  <=>  psi >= 0, so the gap is psi itself.
        gap = cbf.base(LIMITS.lower, LIMITS.upper, np.zeros(s.horizon + 1)) + cbf.Hx @ x0 \
            + cbf.Hd @ d - cbf.Gu @ U
        up, lo = psi_by_simulation(m, x0, d, U, LIMITS, s.gamma1, s.gamma2)
        assert_allclose(gap, np.concatenate([up, lo]), rtol=1e-9, atol=1e-12)


def qp_problem(c: MpcController) -> tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                           np.ndarray | None, np.ndarray, np.ndarray]:
    """(P, c, G, h_u, x_l, x_u) of the QP the controller handed to PIQP at its last step.

    In original units: PIQP is given v' = v / S with the CBF rows times r (mpc.solver_scaling),
    undone here; P is rebuilt from the condensed Hessian and the settings, not read back.
    """
    N, nv = c.settings.horizon, c._nv
    S, r = c._S, c._row_scale
    P = np.zeros((nv, nv))
    P[:N, :N] = c.qp.P
    if nv > N:  # the soft variants' slack s
        P[N, N] = 2.0 * c.settings.slack_quadratic
    G = c._G / r / S if c.qp.cbf is not None else None
    h = c._h_u / r if c.qp.cbf is not None else None
    return P, c._c / S, G, h, c._x_l * S, c._x_u * S


def solve_with_quadprog(P: np.ndarray, c: np.ndarray, G: np.ndarray | None,
                        h: np.ndarray | None, x_l: np.ndarray, x_u: np.ndarray,
                        n_u: int) -> np.ndarray:
    """min 0.5 v'Pv + c'v, G v <= h, x_l <= v <= x_u by Goldfarb-Idnani (raises if infeasible).

    Only a change of variables, for quadprog's sake: the slack is scaled by 1e-3 (P has 2e8 on
    the slack against ~1e-2 on the torques; unscaled, quadprog declares feasible problems
    inconsistent) and each CBF row is normalized. Neither changes the problem.
    """
    nv = P.shape[0]
    S = np.ones(nv)
    S[n_u:] = 1e-3
    Ps, cs = P * np.outer(S, S), c * S
    rows, rhs = [], []
    if G is not None and h is not None:
        Gs = G * S
        norm = np.linalg.norm(Gs, axis=1)
        rows.append(-Gs / norm[:, None])
        rhs.append(-h / norm)
    finite = np.isfinite(x_u)
    rows += [np.eye(nv), -np.eye(nv)[finite]]
    rhs += [x_l / S, -(x_u / S)[finite]]
    w = quadprog.solve_qp(Ps, -cs, np.vstack(rows).T, np.concatenate(rhs), 0)[0]
    return w * S


def random_state(rng: np.random.Generator, band: str) -> np.ndarray:
    """far / near / beyond the limits at low speed, or "rushing" at a limit at 20-60 rad/s."""
    mag = {"far": (0.0, 0.2), "near": (0.42, 0.5), "beyond": (0.5, 0.56),
           "rushing": (0.4, 0.5)}[band]
    sign = rng.choice([-1.0, 1.0])
    y = rng.uniform(*mag) * sign
    v = sign * rng.uniform(20.0, 60.0) if band == "rushing" else rng.normal(0, 2.0)
    return np.array([y + rng.normal(0, 2e-3), v, y + rng.normal(0, 2e-3), v])


@METHODS
@pytest.mark.parametrize("name", ["sdc_mpc", "sdc_mpc_hard", "mpc_dob"])
def test_qp_solution_agrees_with_quadprog(method: Discretization, name: str) -> None:
    m = model(method)
    c = mpc(name, m)
    rng = np.random.default_rng(2024)
    compared = cbf_active = slack_active = box_active = 0
    for band in ("far", "near", "beyond", "rushing"):
        for _ in range(15):
            c.reset()
            # Two steps through an inconsistent transition: a non-zero d_hat and margin.
            x_prev = random_state(rng, band)
            u_prev = min(max(c.step(x_prev, rng.uniform(-0.8, 0.8)), -12.0), 12.0)
            d = rng.normal(0.0, 100.0, 2)
            x = m.A @ x_prev + m.B * u_prev + m.Bd @ d
            c.step(x, rng.uniform(-0.8, 0.8))
            P, lin, G, h, x_l, x_u = qp_problem(c)
            solved = c.info.status == "PIQP_SOLVED"
            try:
                v_ref = solve_with_quadprog(P, lin, G, h, x_l, x_u, c.settings.horizon)
            except ValueError:
                # Both solvers must call it infeasible; only the hard variant may be.
                assert name == "sdc_mpc_hard" and not solved, c.info.status
                continue
            assert solved, f"PIQP: {c.info.status}, quadprog solved it"
            v = c._solver.result.x * c._S  # back to original units
            f, f_ref = 0.5 * v @ P @ v + lin @ v, 0.5 * v_ref @ P @ v_ref + lin @ v_ref
            assert abs(f - f_ref) <= 1e-6 * max(abs(f_ref), 1.0), (f, f_ref)
            # PIQP's point is feasible (to its tolerance) and its first input is the torque.
            assert np.all(v >= x_l - 1e-7) and np.all(v <= x_u + 1e-7)
            if G is not None and h is not None:
                assert np.all(G @ v - h <= 1e-6)
                cbf_active += bool(np.any(G @ v_ref - h > -1e-6))
            compared += 1
            if v.size > c.settings.horizon:  # the reported slack is in original units
                assert c.info.slack == v[-1]
            slack_active += bool(v.size > c.settings.horizon and v[-1] > 1e-7)
            box_active += bool(np.any(np.abs(np.abs(v_ref[: c.settings.horizon]) - 12.0) < 1e-6))
    # Not a vacuous comparison: many solved, and constrained ones among them.
    assert compared >= 30
    assert box_active > 0
    if name != "mpc_dob":
        assert cbf_active > 0
    if name == "sdc_mpc":
        assert slack_active > 0


@pytest.mark.parametrize("name", MPC_NAMES)
def test_solver_scaling_is_exact_and_undone(name: str) -> None:
    """PIQP gets v' = v / S and the CBF rows times r: powers of two (exact), torques unscaled,
    and undoing them gives back the CBF rows [Gu, -1] built by cbf.horizon_rows."""
    c = mpc(name, model(Discretization.ZOH))
    N, S, r = c.settings.horizon, c._S, c._row_scale
    for k in [*S.tolist(), r]:
        assert k > 0 and math.frexp(k)[0] == 0.5, k
    assert np.all(S[:N] == 1.0)
    if c.qp.cbf is None:
        return
    G = c.qp.cbf.Gu if S.size == N else np.hstack([c.qp.cbf.Gu, -np.ones((c.qp.cbf.rows, 1))])
    assert np.array_equal(c._G / r / S, G)


@METHODS
def test_soft_penalty_is_exact_when_the_hard_problem_is_feasible(method: Discretization) -> None:
    """Default weights: wherever the hard QP is solvable, the soft one uses no slack."""
    m = model(method)
    soft, hard = mpc("sdc_mpc", m), mpc("sdc_mpc_hard", m)
    rng = np.random.default_rng(77)
    both = 0
    for band in ("far", "near"):
        for _ in range(20):
            x = random_state(rng, band)
            ref = rng.uniform(-0.8, 0.8)
            soft.reset()
            hard.reset()
            u_soft, u_hard = soft.step(x, ref), hard.step(x, ref)
            if hard.info.status != "PIQP_SOLVED":
                continue
            both += 1
            assert soft.info.slack <= 1e-7
            assert_allclose(u_soft, u_hard, rtol=0.0, atol=1e-4)
    assert both >= 20


# --- offset-free tracking (Theorem 1) -----------------------------------------------------------


def offset_scenario(channel: LoadChannel, method: Discretization) -> Scenario:
    """Hold 0.2 rad (limits +-0.5, CBF inactive), 2 N m step from 0.5 s, J_0 != J_m.

    The inertia mismatch makes d1 = (1/J_m - 1/J_0) u non-zero at steady state (u balances
    the load), so both DOB channels carry a constant disturbance; `channel` puts the load step
    itself on the link or on the motor. No noise, viscous friction only (no stiction offset).
    """
    return Scenario(
        name="offset_free",
        duration=2.0,
        ts=TS,
        trials=1,
        discretization=method,
        plant=PlantParams(J_m=0.54e-3, coulomb_motor=0.0, coulomb_link=0.0,
                        viscous_motor=1e-3, viscous_link=1e-3),
        nominal=JointParams(J_0=0.70e-3),
        limits=Limits(lower=-0.5, upper=0.5),
        reference=ReferenceSpec(kind=ReferenceKind.HOLD, offset=0.0, target=0.2, start=0.0,
                                rise_time=0.3),
        disturbance=LoadProfile(kind=LoadKind.STEP, time=0.5, magnitude=2.0,
                                    channel=channel),
        encoders=EncoderParams(noise_counts=0.0, velocity_noise=0.0),
    )


def steady_error(s: Scenario, name: str) -> float:
    tr = run(s, name, seed=0)
    assert tr.solver_failures == 0
    window = int(round(0.3 / s.ts))
    y = tr.x[-window:, 0] / s.plant.N_m
    return abs(float(np.mean(y - 0.2)))


@METHODS
@pytest.mark.parametrize("channel", list(LoadChannel))
@pytest.mark.parametrize("name", ["sdc_mpc", "mpc_dob"])
def test_dob_controllers_are_offset_free(name: str, channel: LoadChannel,
                                         method: Discretization) -> None:
    # 2^17-count encoders quantize to 4.8e-5 rad: the floor of what "zero" can mean here.
    assert steady_error(offset_scenario(channel, method), name) < 1e-4


@METHODS
@pytest.mark.parametrize("channel", list(LoadChannel))
def test_mpc_without_dob_keeps_an_offset(channel: LoadChannel, method: Discretization) -> None:
    # The same scenario discriminates: without the DOB the 2 N m load leaves mrad of error.
    assert steady_error(offset_scenario(channel, method), "mpc") > 1e-3


# --- CBF forward invariance on the nominal model ------------------------------------------------


def psi1_at_zero_input(m: DiscreteModel, x: np.ndarray, lim: Limits, g1: float) -> float:
    """min over both barriers of h(1) - (1 - g1) h(0) with u = 0."""
    y0, y1 = float(m.C @ x), float(m.C @ (m.A @ x))
    return min((lim.upper - y1) - (1 - g1) * (lim.upper - y0),
               (y1 - lim.lower) - (1 - g1) * (y0 - lim.lower))


def safe_initial_states(m: DiscreteModel, lim: Limits, g1: float, count: int,
                        seed: int) -> list[np.ndarray]:
    """Random states with h(0) >= 0 for both limits and psi_1(0) >= 0 at zero input."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < count:
        y = rng.uniform(lim.lower, lim.upper)
        x = np.array([y, rng.normal(0, 1.0), y + rng.normal(0, 2e-3), rng.normal(0, 1.0)])
        if psi1_at_zero_input(m, x, lim, g1) >= 0.0:
            out.append(x)
    return out


def nominal_closed_loop(c: Controller, m: DiscreteModel, x0: np.ndarray, reference: float,
                        steps: int) -> np.ndarray:
    """Outputs y(1..steps) of the exact nominal model in closed loop (torque saturated)."""
    c.reset()
    x = x0.copy()
    y = np.empty(steps)
    lim = c.limits
    for k in range(steps):
        u = min(max(c.step(x, reference), lim.torque_min), lim.torque_max)
        x = m.A @ x + m.B * u
        y[k] = m.C @ x
    return y


# gamma = 0.05: the HOCBF starts braking early enough for |u| <= 12 N m (see the xfail below);
# slack_linear = 1e8: at gamma = 0.05 the CBF multipliers reach ~1.6e6, above the default 1e6,
# and the exact penalty needs slack_linear above them (mpc.py docstring).
INVARIANT = ControllerSettings(gamma1=0.05, gamma2=0.05, slack_linear=1e8)
CBF_NAMES = ["sdc_mpc", "sdc_mpc_hard", "mpc_cbf"]


@pytest.mark.slow
@pytest.mark.parametrize("name", CBF_NAMES)
def test_cbf_keeps_the_nominal_model_inside_the_limits(name: str) -> None:
    m = model(Discretization.ZOH)
    c = mpc(name, m, INVARIANT)
    for i, x0 in enumerate(safe_initial_states(m, LIMITS, INVARIANT.gamma1, 8, seed=1)):
        reference = 0.8 if i % 2 else -0.8  # beyond the upper, then the lower limit
        y = nominal_closed_loop(c, m, x0, reference, 1000)
        assert y.max() <= LIMITS.upper + 1e-6 and y.min() >= LIMITS.lower - 1e-6, (i, x0)
        assert c.counters.solver_failures == 0
        assert c.counters.slack_steps == 0
        # The CBF was needed: the joint ends up pressed against the limit it was sent past.
        assert abs(y[-1] - math.copysign(0.5, reference)) < 5e-3


def _invariance_holds(method: Discretization, settings: ControllerSettings) -> None:
    m = model(method)
    for name in CBF_NAMES:
        c = mpc(name, m, settings)
        for reference in (0.8, -0.8):
            y = nominal_closed_loop(c, m, np.zeros(4), reference, 1000)
            assert y.max() <= LIMITS.upper + 1e-6 and y.min() >= LIMITS.lower - 1e-6, name


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "default gamma1 = gamma2 = 0.5: from rest a step reference beyond the limit drives theta "
    "to ~0.43 rad in 10 ms while the link lags; the stored spring energy then needs more than "
    "|u| <= 12 N m, the hard QP goes PRIMAL_INFEASIBLE (~20 steps) and y overshoots by "
    "0.06-0.5 rad (the soft variant relaxes by as much). The HOCBF ignores input bounds."))
def test_cbf_invariance_with_default_rates_from_rest() -> None:
    _invariance_holds(Discretization.ZOH, ControllerSettings())


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "Euler prediction model grows 4.6 %/step (docs/controller.md, item 1): with the CBF "
    "restricting the motor the MPC cannot also hold the fictitious unstable flexible mode with "
    "|u| <= 12, the QP turns infeasible after ~100 steps and the trajectory diverges (tried "
    "with gamma 0.02-0.5)."))
def test_cbf_invariance_under_euler() -> None:
    _invariance_holds(Discretization.EULER, INVARIANT)


# --- failure paths ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", MPC_NAMES)
def test_solver_failure_falls_back_to_saturated_lqr(name: str) -> None:
    m = model(Discretization.ZOH)
    c = mpc(name, m, ControllerSettings(solver_max_iter=1))  # PIQP cannot converge in 1
    reference = 0.1
    # Close to the target so the LQR law is not saturated: its value is then checkable.
    x_bar, _ = c.targets(np.zeros(2), reference)
    for k in range(1, 4):
        x = x_bar + np.array([1e-4, 0.01, -1e-4, 0.02]) * k
        u = c.step(x, reference)
        assert c.info.fallback
        assert c.info.status != "PIQP_SOLVED"
        assert c.counters.solver_failures == k
        assert c.counters.bad_measurements == 0
        assert math.isfinite(u) and LIMITS.torque_min <= u <= LIMITS.torque_max
        # The documented fallback: u_bar - K (x - x_bar) on the target of the present d_hat.
        xb, ub = c.targets(c.info.d_hat, reference)
        expected = ub - float(c.qp.k_lqr @ (x - xb))
        assert abs(expected) < LIMITS.torque_max  # unsaturated, so the value is informative
        assert_allclose(u, expected, rtol=1e-9, atol=1e-9)


def test_solver_failure_torque_is_saturated() -> None:
    c = mpc("sdc_mpc", model(Discretization.ZOH), ControllerSettings(solver_max_iter=1))
    u = c.step(np.array([-0.4, 0.0, -0.4, 0.0]), 0.4)  # far from the target: LQR saturates
    assert c.info.fallback
    assert u == LIMITS.torque_max


@pytest.mark.parametrize("name", [*MPC_NAMES, "lqr_cbf"])
def test_bad_measurement_returns_the_last_torque(name: str) -> None:
    c = make_controller(name, model(Discretization.ZOH), ControllerSettings(), LIMITS)
    good = np.array([0.1, 0.0, 0.1, 0.0])
    u0 = c.step(good, 0.3)
    assert math.isfinite(u0)
    bad = [
        (np.array([math.nan, 0.0, 0.1, 0.0]), 0.3),
        (np.array([0.1, math.inf, 0.1, 0.0]), 0.3),
        (good, math.nan),
        (good, math.inf),
        (np.zeros(3), 0.3),
    ]
    for i, (x, ref) in enumerate(bad, start=1):
        u = c.step(x, ref)
        assert u == u0
        assert c.info.fallback
        assert c.counters.bad_measurements == i
    assert c.counters.solver_failures == 0
    assert c.counters.steps == 1 + len(bad)
    # And it carries on: the next good sample gives a finite torque and a finite d_hat.
    u = c.step(good, 0.3)
    assert math.isfinite(u) and not c.info.fallback
    assert np.isfinite(c.info.d_hat).all()


def test_integer_torque_bounds_are_accepted() -> None:
    c = mpc("sdc_mpc", model(Discretization.ZOH), limits=Limits(-0.5, 0.5, -12, 12))
    assert math.isfinite(c.step(np.zeros(4), 0.3))


# --- a load the torque bound cannot hold: soft stays solvable, hard does not -------------------


def beyond_torque_scenario(method: Discretization, duration: float = 0.0) -> Scenario:
    return Scenario(
        name="beyond_torque",
        duration=1.5,
        trials=1,
        discretization=method,
        limits=Limits(lower=-0.5, upper=0.5, torque_min=-12.0, torque_max=12.0),
        reference=ReferenceSpec(kind=ReferenceKind.HOLD, offset=0.0, target=0.48, start=0.0,
                                rise_time=0.4),
        disturbance=LoadProfile(kind=LoadKind.STEP, time=0.8, magnitude=15.0,
                                    duration=duration, channel=LoadChannel.LINK),
    )


@METHODS
def test_load_beyond_torque_bound_soft_vs_hard(method: Discretization) -> None:
    s = beyond_torque_scenario(method)
    soft = run(s, "sdc_mpc", seed=1)
    assert soft.solver_failures == 0
    assert soft.slack_steps > 0
    assert np.isfinite(soft.u).all() and np.abs(soft.u).max() <= 12.0
    hard = run(s, "sdc_mpc_hard", seed=1)
    assert hard.solver_failures > 0


@METHODS
def test_soft_cbf_recovers_after_a_short_overload(method: Discretization) -> None:
    s = beyond_torque_scenario(method, duration=0.05)
    tr = run(s, "sdc_mpc", seed=1)
    y = tr.x[:, 0]
    assert tr.solver_failures == 0
    assert y.max() > 0.5  # the 15 N m pulse does push it out ...
    tail = y[-300:]
    assert tail.max() <= 0.5 + 1e-3  # ... and it comes back inside and holds the reference
    assert np.abs(tail - 0.48).max() < 5e-3


# --- gear ratio N_m != 1 ------------------------------------------------------------------------


def gear_scenario(method: Discretization, reference: ReferenceSpec) -> Scenario:
    """N_m = 6 with the motor inertias scaled by 1/N^2 (same reflected inertia as N_m = 1) and
    the torque bounds by 1/N (same link torque): limits and references in joint angles."""
    N = 6.0
    return Scenario(
        name="gear",
        duration=2.0,
        trials=1,
        discretization=method,
        plant=PlantParams(J_m=0.54e-3 / N**2, N_m=N, coulomb_motor=0.0, viscous_motor=0.0,
                        coulomb_link=0.0, viscous_link=0.0),
        nominal=JointParams(J_0=0.70e-3 / N**2, N_m=N),
        limits=Limits(lower=-0.5, upper=0.5, torque_min=-12.0 / N, torque_max=12.0 / N),
        reference=reference,
        encoders=EncoderParams(noise_counts=0.0, velocity_noise=0.0),
    )


@METHODS
def test_gear_ratio_holds_a_reference_in_joint_units(method: Discretization) -> None:
    s = gear_scenario(method, ReferenceSpec(kind=ReferenceKind.HOLD, target=0.3, rise_time=0.4))
    tr = run(s, "sdc_mpc", seed=0)
    assert tr.solver_failures == 0
    joint = tr.x[-300:, 0] / 6.0
    assert np.abs(joint - 0.3).max() < 1e-4
    assert np.abs(tr.x[-300:, 2] - 0.3).max() < 1e-3  # the link follows (no load)


@METHODS
def test_gear_ratio_respects_the_limit_in_joint_units(method: Discretization) -> None:
    sine = ReferenceSpec(kind=ReferenceKind.SINE, amplitude=0.55, frequency=1.0)
    s = gear_scenario(method, sine)
    tr = run(s, "sdc_mpc", seed=0)
    joint = tr.x[:, 0] / 6.0
    assert tr.solver_failures == 0
    assert joint.max() <= 0.5 + 1e-4 and joint.min() >= -0.5 - 1e-4
    # The limit is on theta / N_m, not on theta: it does reach 0.5 rad at the joint.
    assert joint.max() > 0.49 and joint.min() < -0.49
    # Without the CBF the same run overshoots, so the bound above is the CBF's doing.
    free = run(s, "mpc", seed=0)
    assert (free.x[:, 0] / 6.0).max() > 0.52


def test_every_name_piqp_interns_per_update_is_held() -> None:
    """DenseSolver.update interns its parameters' names on each call; a name nobody holds
    churns CPython's interned-string table into a periodic 2 ms resize inside a cycle."""
    signature = piqp.DenseSolver.update.__doc__.split("\n")[0]
    names = re.findall(r"[(,] (\w+):", signature)
    assert names[:2] == ["P", "c"]  # the signature was parsed
    held = set(PIQP_UPDATE_NAMES)
    assert [n for n in names if n not in held] == []
    # Held means interned: the table's entry is the tuple's object, whatever built the string.
    assert all(sys.intern("".join(list(n))) is n for n in PIQP_UPDATE_NAMES)
