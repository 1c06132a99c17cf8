"""Offset-free MPC in the state form (41), condensed and solved with PIQP.

Cost over the horizon, with the steady-state target (x_bar, u_bar) of (42):

    J = sum_{k=0}^{N-1} |x_k - x_bar|_Q^2 + |u_k - u_bar|_R^2  +  |x_N - x_bar|_F^2  (+ slack)

F solves the DARE (38). Because (x_bar, u_bar) is an equilibrium of the prediction model with
the same d_hat, x_k - x_bar = A^k (x0 - x_bar) + sum A^(k-1-j) B (u_j - u_bar), so the cost
Hessian P is constant and the linear term is affine in (x0, d_hat, y_r): the QP is set up once
and each step only updates vectors (c, and h_u when the CBF rows are on).

Decision vector v = [U; s]: s >= 0 is one slack shared by all CBF rows (an l-infinity soft
constraint) with cost slack_linear * s + slack_quadratic * s^2. With slack_linear larger than
the l1 norm of the CBF multipliers the penalty is exact (Kerrigan & Maciejowski 2000): s is 0
whenever the hard problem is feasible, and the QP is always feasible.

PIQP is handed the same QP in scaled units (`solver_scaling`): v = S v' with S = 1 on the
torques and a power of two on the slack, and every CBF row times ROW_SCALE, with PIQP's own
Ruiz equilibration off. Both are exact in floating point (powers of two) and change nothing but
the conditioning: PIQP needs about a third fewer interior-point iterations than with its own
equilibration on the QP as given, at the same accuracy (docs/benchmark.md, "What got it
there").
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace

import numpy as np
import piqp

from sdc_hil.schema.controller import ControllerSettings, Margin
from sdc_hil.schema.limits import LimitOutput, Limits

from .cbf import (
    LINK_ORDER,
    AdaptiveMargin,
    CbfRows,
    chain_psi,
    fixed_margin,
    motor_psi,
    stack_rows,
)
from .controller import Controller, StepInfo
from .kalman import KalmanNoise, KalmanObserver
from .lqr import feedback_gain, input_weight, state_weight, terminal_weight
from .model import DiscreteModel, steady_state_map
from .observer import DisturbanceObserver
from .prediction import OutputPrediction, condense, link_row, output_prediction

# Solver scaling (module docstring): row scales of 10..30 gave PIQP the fewest iterations in
# every scenario and horizon; 32 is a power of two, so exact. Ruiz on top only adds iterations.
ROW_SCALE = 32.0
PRECONDITIONER_ITER = 0

# PIQP's binding interns the names of DenseSolver.update's parameters on every call. A name no
# other code holds dies again at once, and each such insert uses up a slot of CPython's table of
# interned strings until the table is rebuilt: 2.1-2.6 ms inside one cycle ~1100 cycles into
# every demo (docs/realtime.md). Holding the names makes each of those lookups a hit.
PIQP_UPDATE_NAMES = tuple(sys.intern(n) for n in ("P", "c", "A", "b", "G", "h_l", "h_u", "x_l",
                                                  "x_u"))


def _power_of_two(x: float) -> float:
    return float(2.0 ** round(np.log2(x)))


def solver_scaling(P_u: np.ndarray, settings: ControllerSettings, soft: bool,
                   with_rows: bool) -> tuple[np.ndarray, float]:
    """(S, r): PIQP solves for v' = v / S, with the CBF rows multiplied by r.

    S is 1 on the torques; on the slack it brings the slack's Hessian entry 2 slack_quadratic S^2
    to the mean diagonal of the torque Hessian P_u (or the linear cost slack_linear S to 100
    without a quadratic term). Both are powers of two, so scaling and unscaling are exact.
    """
    n_u = P_u.shape[0]
    S = np.ones(n_u + (1 if soft else 0))
    if soft:
        p_u = float(np.mean(np.diag(P_u)))
        if settings.slack_quadratic > 0:
            S[n_u] = _power_of_two(np.sqrt(p_u / (2.0 * settings.slack_quadratic)))
        elif settings.slack_linear > 0:
            S[n_u] = _power_of_two(100.0 / settings.slack_linear)
    return S, (ROW_SCALE if with_rows else 1.0)


def new_solver(settings: ControllerSettings) -> piqp.DenseSolver:
    """A PIQP DenseSolver with the controller's settings (shared with `sdc-hil bench`)."""
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    solver.settings.compute_timings = False
    solver.settings.eps_abs = settings.solver_eps
    solver.settings.eps_rel = settings.solver_eps
    solver.settings.max_iter = settings.solver_max_iter
    solver.settings.preconditioner_iter = PRECONDITIONER_ITER
    return solver


@dataclass(frozen=True)
class QpData:
    """The condensed QP and the affine maps from (x0, d_hat, y_r) to its vectors."""

    P: np.ndarray
    c_x: np.ndarray  # linear term: c = c_x x0 + c_d d_hat + c_r y_r
    c_d: np.ndarray
    c_r: np.ndarray
    x_bar_d: np.ndarray  # x_bar = x_bar_d d_hat + x_bar_r y_r
    x_bar_r: np.ndarray
    u_bar_d: np.ndarray  # u_bar = u_bar_d . d_hat + u_bar_r y_r
    u_bar_r: float
    cbf: CbfRows | None
    k_lqr: np.ndarray  # LQR gain of (Q, R, F): the unconstrained law, used as the fallback


def tracked_model(m: DiscreteModel, output: LimitOutput) -> DiscreteModel:
    """The model with the output the controller tracks: the link angle unless the limits
    bound the motor angle alone (the paper's theta / N_m, the model's own C)."""
    return m if output.tracked is LimitOutput.MOTOR else replace(m, C=link_row(m))


def cbf_rows(m: DiscreteModel, s: ControllerSettings, output: LimitOutput,
             motor_c: np.ndarray) -> CbfRows:
    """The horizon rows of every bounded angle: the motor angle motor_c x (second order) and
    the link angle q (fourth order), for the model m (whatever its own output)."""
    N = s.horizon
    pred = condense(m, N)
    blocks: list[tuple[OutputPrediction, np.ndarray, float, bool]] = []
    if output.bounds_motor:
        out = output_prediction(pred.Sx, pred.Su, pred.Sd, N, motor_c)
        blocks.append((out, motor_psi(out, N, s.gamma1, s.gamma2, m.delayed), 1.0, False))
    if output.bounds_link:
        out = output_prediction(pred.Sx, pred.Su, pred.Sd, N, link_row(m))
        blocks.append((out, chain_psi(N, link_rates(s, m.ts), s.gamma1 * s.gamma2),
                       s.link_margin_scale, True))
    return stack_rows(blocks)


def link_rates(s: ControllerSettings, ts: float) -> list[float]:
    """The link barrier's LINK_ORDER rates per step (module core/cbf.py)."""
    return [1.0 - math.exp(-s.link_rate * ts)] * LINK_ORDER


def build_qp(m: DiscreteModel, s: ControllerSettings, with_cbf: bool,
             output: LimitOutput = LimitOutput.MOTOR,
             motor_c: np.ndarray | None = None) -> QpData:
    """The QP for the model m (its C the tracked angle); motor_c: the motor angle's row when
    the motor angle is bounded but not m's output."""
    N, n = s.horizon, m.n
    pred = condense(m, N)
    Q = state_weight(m, s)
    r = input_weight(m, s)
    F = terminal_weight(m, Q, r)
    Qbar = np.kron(np.eye(N + 1), Q)
    Qbar[N * n :, N * n :] = F
    P = 2.0 * (pred.Su.T @ Qbar @ pred.Su + r * np.eye(N))
    P = 0.5 * (P + P.T)
    Gx = 2.0 * pred.Su.T @ Qbar @ pred.Sx  # gradient w.r.t. U per unit (x0 - x_bar)
    p1 = P @ np.ones(N)

    T = steady_state_map(m)
    x_bar_d = -T[:n, :n] @ m.Bd
    x_bar_r = T[:n, n]
    u_bar_d = -T[n, :n] @ m.Bd
    u_bar_r = float(T[n, n])
    # c = Gx (x0 - x_bar) - P 1 u_bar
    c_d = -Gx @ x_bar_d - np.outer(p1, u_bar_d)
    c_r = -Gx @ x_bar_r - p1 * u_bar_r
    cbf = None
    if with_cbf and N >= 2:
        cbf = cbf_rows(m, s, output, m.C if motor_c is None else motor_c)
    return QpData(P, Gx, c_d, c_r, x_bar_d, x_bar_r, u_bar_d, u_bar_r, cbf,
                  feedback_gain(m, F, r))


@dataclass(frozen=True)
class QpSnapshot:
    """The QP of one step as the controller handed it to PIQP, in original units:

        min 0.5 v'Pv + c'v  s.t.  x_l <= v <= x_u,  G v <= h_u

    v = [U; s] (s, the CBF slack, only with `slack`). PIQP is given v' = v / var_scale and the
    rows times row_scale (`solver_scaling`); the arrays here are unscaled copies, exact because
    both scales are powers of two. `v` is PIQP's last result, also when it did not solve. The
    constant arrays (P, G, the bounds, var_scale) are shared between snapshots: do not change
    them.
    """

    P: np.ndarray
    G: np.ndarray  # (rows, nv): 0 rows without the CBF
    x_l: np.ndarray
    x_u: np.ndarray
    c: np.ndarray
    h_u: np.ndarray
    v: np.ndarray
    var_scale: np.ndarray
    row_scale: float
    slack: bool


@dataclass(frozen=True)
class MpcFeatures:
    """Which parts of SDC-MPC are switched on (the baselines and Table 4 rows)."""

    dob: bool = True
    cbf: bool = True
    soft: bool = True
    margin: Margin = Margin.ADAPTIVE


class MpcController(Controller):
    """SDC-MPC and its ablations behind `step(measurement, reference) -> torque`."""

    model: DiscreteModel
    limits: Limits

    def __init__(
        self,
        name: str,
        model: DiscreteModel,
        settings: ControllerSettings,
        limits: Limits,
        features: MpcFeatures,
        kalman: KalmanNoise | None = None,
    ) -> None:
        super().__init__(name)
        motor_c = model.C  # discretize's: theta / N_m
        model = tracked_model(model, limits.output)
        self.model, self.settings, self.limits, self.features = model, settings, limits, features
        self.qp = build_qp(model, settings, features.cbf, limits.output, motor_c)
        N = settings.horizon
        self._n_u = N
        self._soft = self.qp.cbf is not None and features.soft
        self._nv = N + (1 if self._soft else 0)
        # The estimator: the DOB (with features.dob) or, given `kalman`, the Kalman filter, which
        # also filters the state; a variant without disturbance compensation then ignores its
        # d_hat (estimated into a scratch buffer, the d_hat of w stays 0).
        self.observer: DisturbanceObserver | KalmanObserver | None = (
            KalmanObserver(model, kalman) if kalman is not None
            else DisturbanceObserver(model, settings.pole, settings.pole_link) if features.dob
            else None)
        self._d_unused = None if features.dob else np.zeros(model.Bd.shape[1])
        self._margin_fn: AdaptiveMargin | None = None
        n_profile = self.qp.cbf.margin_gain.shape[0] if self.qp.cbf is not None else N + 1
        margin_fixed = np.zeros(n_profile)  # m_0..m_N for each bounded angle
        if self.qp.cbf is not None:
            if (features.margin is Margin.ADAPTIVE and features.dob
                    and self.observer is not None):
                # With a torque in flight, the increment over two samples (cbf module doc). The
                # DOB's eigenvalue per channel (pole_link), the Kalman filter's equivalent one.
                obs = self.observer
                lam = obs.eigenvalues if isinstance(obs, DisturbanceObserver) else obs.eigenvalue
                self._margin_fn = AdaptiveMargin(
                    self.qp.cbf, lam, settings.margin_scale,
                    settings.margin_cap, lag=2 if model.delayed else 1,
                )
            elif features.margin is Margin.FIXED:
                d_max = np.array([settings.robust_d1_max, settings.robust_d2_max])
                margin_fixed = np.minimum(fixed_margin(self.qp.cbf, d_max), settings.margin_cap)
        self._margin_const = float(margin_fixed[-1])  # info.margin unless adaptive
        # The QP handed to PIQP is in scaled units: v = S v', CBF rows times r (solver_scaling).
        self._S, self._row_scale = solver_scaling(self.qp.P, settings, self._soft,
                                                  self.qp.cbf is not None)
        self._slack_scale = float(self._S[-1]) if self._soft else 1.0
        self._setup_vectors(margin_fixed)
        self._setup_solver()
        self._fixed: tuple[np.ndarray, ...] | None = None  # of snapshot(), made on first use
        self.reset()

    # -- QP and per-step vectors: set up once -----------------------------------------------
    def _setup_vectors(self, margin_fixed: np.ndarray) -> None:
        """Lay out the work vector w and the matrix M with [c; h_u; y] = M w[:-1].

        w = [m_0..m_N; 1; y_r; x0; d_hat; u]. c and h_u are affine in (x0, d_hat, y_r) and, in
        h_u, in the adaptive margin profile m (the cap makes m itself nonlinear in d_hat, so it
        is computed first and enters as variables). The 1 carries the constant terms: the slack
        cost, the limits and a fixed margin. y = C x0 feeds the diagnostics. The last n + n_d + 1
        entries [x0; d_hat; u] are what the observer advances from; u is not in M's columns.
        c and h_u come out in the solver's scaled units (S c, r h_u), the scaling folded into M.
        """
        qp, N, nv, n = self.qp, self._n_u, self._nv, self.model.n
        n_d = self.model.Bd.shape[1]
        n_m = margin_fixed.size if self._margin_fn is not None else 0
        i_one, i_x, i_d = n_m, n_m + 2, n_m + 2 + n
        cbf = qp.cbf
        n_h = cbf.rows if cbf is not None else 0
        M = np.zeros((nv + n_h + (1 if cbf is not None else 0), i_d + n_d))
        M[:N, i_one + 1] = qp.c_r
        M[:N, i_x:i_d] = qp.c_x
        M[:N, i_d:] = qp.c_d
        if self._soft:
            M[N, i_one] = self.settings.slack_linear * self._slack_scale
        if cbf is not None:
            rows = slice(nv, nv + n_h)
            if n_m:
                M[rows, :n_m] = cbf.margin_map()
            M[rows, i_one] = cbf.base(self.limits.lower, self.limits.upper, margin_fixed)
            self._limit_column = (rows, i_one, margin_fixed)
            M[rows, i_x:i_d] = cbf.Hx
            M[rows, i_d:] = cbf.Hd
            M[rows] *= self._row_scale
            M[-1, i_x:i_d] = self.model.C
        self._M = M
        self._w = np.zeros(M.shape[1] + 1)
        self._w[i_one] = 1.0
        self._w_in = self._w[:-1]
        self._i_ref = i_one + 1
        self._m = self._w[:n_m]
        self._x = self._w[i_x:i_d]  # step() copies the measurement straight into w
        self._d = self._w[i_d:-1]
        self._xdu = self._w[i_x:]
        self._out = np.zeros(M.shape[0])
        # Views: after each step they hold the vectors PIQP was given (scaled: S c, r h_u).
        self._c = self._out[:nv]
        self._h_u = self._out[nv : nv + n_h]

    def _setup_solver(self) -> None:
        N, nv = self._n_u, self._nv
        P = np.zeros((nv, nv))
        P[:N, :N] = self.qp.P
        c = np.zeros(nv)
        self._x_l = np.full(nv, float(self.limits.torque_min))
        self._x_u = np.full(nv, float(self.limits.torque_max))
        k, r = self._slack_scale, self._row_scale
        if self._soft:  # in the scaled slack s' = s / k (0 <= s' like 0 <= s)
            P[N, N] = 2.0 * self.settings.slack_quadratic * k * k
            c[N] = self.settings.slack_linear * k
            # Never updated, so an infinite bound (dropped by PIQP at setup) is safe here.
            self._x_l[N], self._x_u[N] = 0.0, np.inf
        solver = new_solver(self.settings)
        kwargs: dict[str, np.ndarray] = {}
        cbf = self.qp.cbf
        if cbf is not None:
            G = np.zeros((cbf.rows, nv))
            G[:, :N] = r * cbf.Gu
            if self._soft:
                G[:, N] = -r * k
            self._G = G  # scaled, as PIQP has it
            # One-sided rows: h_l is left out. A huge finite h_l makes PIQP 0.7 report
            # PRIMAL_INFEASIBLE or stall on feasible problems (docs/controller.md, solver facts).
            kwargs = {"G": np.asfortranarray(G), "h_u": np.zeros(cbf.rows)}
        solver.setup(P=np.asfortranarray(P), c=c, x_l=self._x_l, x_u=self._x_u, **kwargs)
        self._solver = solver

    def snapshot(self) -> QpSnapshot:
        """The QP of the last step (the constant part as set up, c and h_u as last updated)."""
        if self._fixed is None:
            self._fixed = self._fixed_part()
        P, G, x_l, x_u, S = self._fixed
        r = self._row_scale
        return QpSnapshot(P=P, G=G, x_l=x_l, x_u=x_u, c=self._c / S,
                          h_u=self._h_u / r if G.shape[0] else np.zeros(0),
                          v=self._solver.result.x * S, var_scale=S, row_scale=r,
                          slack=self._soft)

    def _fixed_part(self) -> tuple[np.ndarray, ...]:
        """(P, G, x_l, x_u, S) of `snapshot`: made once, shared by every snapshot."""
        N, nv = self._n_u, self._nv
        S, r = self._S.copy(), self._row_scale
        P = np.zeros((nv, nv))
        P[:N, :N] = self.qp.P
        if self._soft:
            P[N, N] = 2.0 * self.settings.slack_quadratic
        G = self._G / r / S if self.qp.cbf is not None else np.zeros((0, nv))
        return P, G, self._x_l * S, self._x_u * S, S

    def set_angle_limits(self, lower: float, upper: float) -> None:
        super().set_angle_limits(lower, upper)
        if self.qp.cbf is not None:  # the limits enter only the constant column of M
            rows, col, margin_fixed = self._limit_column
            self._M[rows, col] = self._row_scale * self.qp.cbf.base(lower, upper, margin_fixed)

    def applied(self, u: float) -> None:
        super().applied(u)
        if self.observer is not None:
            w = self._w
            self.observer.correct_input(u - w[-1])  # w[-1]: the torque it advanced with
            w[-1] = u

    def reset(self) -> None:
        super().reset()
        if self.observer is not None:
            self.observer.reset()
        if self._margin_fn is not None:
            self._margin_fn.reset()

    # -- one control step ----------------------------------------------------------------
    def _compute(self, x: np.ndarray, reference: float, info: StepInfo) -> float:
        # x is self._x, already in place in w. Scalar clamps are written as conditionals: the
        # builtins min(max()) cost several times more on the per-step path.
        lim, w, d_hat = self.limits, self._w, self._d
        cbf = self.qp.cbf
        if cbf is not None:
            # Aim at the reference projected onto the safe set: the CBF then guards the approach
            # instead of being pushed against by a target beyond the limit (docs/controller.md,
            # "Target").
            y_min, y_max = lim.lower, lim.upper
            reference = y_min if reference < y_min else y_max if reference > y_max else reference
        w[self._i_ref] = reference
        if self.observer is not None:  # d_hat stays 0 without disturbance compensation
            self.observer.estimate(x, out=d_hat if self._d_unused is None else self._d_unused)
        if self._margin_fn is not None:
            self._margin_fn(d_hat, out=self._m)
        out = self._out
        np.dot(self._M, self._w_in, out=out)  # [c; h_u; y]
        t0 = time.perf_counter()
        if cbf is not None:
            self._solver.update(c=self._c, h_u=self._h_u)
        else:
            self._solver.update(c=self._c)
        status = self._solver.solve()
        info.solve_time = time.perf_counter() - t0
        if cbf is not None:
            info.margin = self._m.item(-1) if self._margin_fn is not None else self._margin_const
            y = out.item(-1)
            info.h_upper = lim.upper - y
            info.h_lower = y - lim.lower
        if status == piqp.PIQP_SOLVED:
            info.status = "PIQP_SOLVED"
            v = self._solver.result.x
            u = v.item(0)
            info.slack = v.item(self._n_u) * self._slack_scale if self._soft else 0.0
        else:
            info.status = status.name
            u = self._fallback(x, reference, d_hat)
            info.fallback = True
        if self.observer is not None:
            u_min, u_max = lim.torque_min, lim.torque_max
            w[-1] = u_min if u < u_min else u_max if u > u_max else u  # the torque applied
            self.observer.advance_stacked(self._xdu)
        info.d_hat = d_hat
        return u

    def _fallback(self, x: np.ndarray, reference: float, d_hat: np.ndarray) -> float:
        """The terminal LQR law on the target, saturated.

        Closed-loop on purpose: replaying a shifted previous plan open loop for many failed
        steps in a row ran the joint away (with the hard CBF under a load step).
        """
        x_bar, u_bar = self.targets(d_hat, reference)
        u = u_bar - float(self.qp.k_lqr @ (x - x_bar))
        return min(max(u, self.limits.torque_min), self.limits.torque_max)

    def targets(self, d_hat: np.ndarray, reference: float) -> tuple[np.ndarray, float]:
        """(x_bar, u_bar) of (42) for a disturbance estimate and reference."""
        qp = self.qp
        return qp.x_bar_d @ d_hat + qp.x_bar_r * reference, float(
            qp.u_bar_d @ d_hat + qp.u_bar_r * reference
        )
