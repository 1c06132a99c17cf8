"""LQR + CBF baseline: state feedback from the DARE with a one-step CBF safety filter.

Also the LQR design itself (Q, the DARE's F and the gain K), which the MPC shares: F is its
terminal weight and K its fallback law.

The LQR tracks the target (42) computed without a disturbance estimate (no DOB), and a CBF
filter clips its torque to the interval of `cbf.one_step_bounds`. When that interval and the
torque bounds do not intersect the filter keeps the torque bound on the side of the violated
limit ("filter-dependent" feasibility, Table 4) and counts the step as relaxed. A bounded link
angle (limits.output link or both) adds the interval of its fourth-order condition with the
torque held over four samples (cbf.held_chain_bounds), and the LQR then tracks the link. Given a
Kalman filter it acts on the filtered state (its disturbance estimate unused, as without a DOB).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.linalg import solve_discrete_are

from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.limits import Limits

from .cbf import LINK_ORDER, chain_coefficients, held_chain_bounds, one_step_bounds
from .controller import Controller, StepInfo
from .kalman import KalmanNoise, KalmanObserver
from .model import DiscreteModel, steady_state_map
from .prediction import gear_ratio, link_row


def state_weight(m: DiscreteModel, s: ControllerSettings) -> np.ndarray:
    """Q = q_angle C^T C + q_velocity on both joint-side velocities theta_dot / N_m and q_dot
    (C^T C weights the tracked joint angle only): joint units, the same for any gear ratio."""
    Q = s.q_angle * np.outer(m.C, m.C)
    Q[1, 1] += s.q_velocity / gear_ratio(m) ** 2
    Q[3, 3] += s.q_velocity
    return Q


def input_weight(m: DiscreteModel, s: ControllerSettings) -> float:
    """The weight on the motor torque u for s.r (s.r_link when m's output is the link angle)
    on the joint torque N_m u."""
    r = s.r_link if m.C[2] != 0.0 else s.r
    return r * gear_ratio(m) ** 2


def terminal_weight(m: DiscreteModel, Q: np.ndarray, r: float) -> np.ndarray:
    """F of the DARE (38)."""
    return solve_discrete_are(m.A, m.B[:, None], Q, np.array([[r]]))


def feedback_gain(m: DiscreteModel, F: np.ndarray, r: float) -> np.ndarray:
    """K = (r + B'FB)^-1 B'FA: the state feedback for the cost-to-go F."""
    B = m.B[:, None]
    return np.linalg.solve(r + B.T @ F @ B, B.T @ F @ m.A).ravel()


def lqr_gain(m: DiscreteModel, s: ControllerSettings) -> np.ndarray:
    """K of u = u_bar - K (x - x_bar), the infinite-horizon law behind F (eq. (47))."""
    r = input_weight(m, s)
    return feedback_gain(m, terminal_weight(m, state_weight(m, s), r), r)


class LqrCbfController(Controller):
    model: DiscreteModel
    limits: Limits

    def __init__(
        self, name: str, model: DiscreteModel, settings: ControllerSettings, limits: Limits,
        kalman: KalmanNoise | None = None,
    ) -> None:
        super().__init__(name, model.n)
        out = limits.output
        self._motor_c = model.C if out.bounds_motor else None
        if out.bounds_link:
            model = replace(model, C=link_row(model))
            g = 1.0 - math.exp(-settings.link_rate * model.ts)
            self._link_a: np.ndarray | None = (chain_coefficients([g] * LINK_ORDER)
                                               * (settings.gamma1 * settings.gamma2
                                                  / g**LINK_ORDER))
        else:
            self._link_a = None
        self.model, self.settings, self.limits = model, settings, limits
        self.K = lqr_gain(model, settings)
        T = steady_state_map(model)
        self._x_bar_r = T[: model.n, model.n]
        self._u_bar_r = float(T[model.n, model.n])
        self.observer = KalmanObserver(model, kalman) if kalman is not None else None
        self._d_unused = np.zeros(model.Bd.shape[1])
        self._u_advanced = 0.0  # the torque the filter last advanced with

    def reset(self) -> None:
        super().reset()
        self._u_advanced = 0.0
        if self.observer is not None:
            self.observer.reset()

    def applied(self, u: float) -> None:
        super().applied(u)
        if self.observer is not None:
            self.observer.correct_input(u - self._u_advanced)
            self._u_advanced = u

    def _compute(self, x: np.ndarray, reference: float, info: StepInfo) -> float:
        m, lim = self.model, self.limits
        if self.observer is not None:
            self.observer.estimate(x, out=self._d_unused)  # x becomes the filtered state
        reference = min(max(reference, lim.lower), lim.upper)  # as MpcController with a CBF
        u_nom = self._u_bar_r * reference - float(self.K @ (x - self._x_bar_r * reference))
        info.status = "filtered"
        u = self._filtered(m, x, u_nom, info)
        if self.observer is not None:
            self._u_advanced = min(max(u, lim.torque_min), lim.torque_max)  # the torque applied
            self.observer.advance(x, self._d_unused, self._u_advanced)
        return u

    def _filtered(self, m: DiscreteModel, x: np.ndarray, u_nom: float, info: StepInfo) -> float:
        """u_nom through the CBF filters of the bounded angles."""
        lim, s = self.limits, self.settings
        u_min, u_max = lim.torque_min, lim.torque_max
        y = float(m.C @ x)
        if self._link_a is not None:
            lo, hi = held_chain_bounds(m.A, m.B, m.C, x, lim.lower, lim.upper, self._link_a)
            u_min, u_max = max(lo, u_min), min(hi, u_max)
            if u_min > u_max:  # the link's interval misses the torque bounds: brake away
                info.h_upper, info.h_lower = lim.upper - y, y - lim.lower
                info.slack = u_min - u_max
                return lim.torque_min if info.h_upper < info.h_lower else lim.torque_max
        if self._motor_c is None:
            info.h_upper, info.h_lower = lim.upper - y, y - lim.lower
            return min(max(u_nom, u_min), u_max)
        motor = m if self._link_a is None else replace(m, C=self._motor_c)
        return cbf_filter(motor, x, u_nom, lim.lower, lim.upper, u_min, u_max,
                          s.gamma1, s.gamma2, info)


def cbf_filter(m: DiscreteModel, x: np.ndarray, u_nom: float, y_min: float, y_max: float,
               u_min: float, u_max: float, gamma1: float, gamma2: float,
               info: StepInfo) -> float:
    """u_nom clipped to the one-step CBF interval within the torque bounds; where the two do
    not meet, the torque bound on the side of the nearer limit, the gap counted as slack."""
    lo, hi = one_step_bounds(m.A, m.B, m.C, x, y_min, y_max, gamma1, gamma2, m.delayed)
    lo, hi = max(lo, u_min), min(hi, u_max)
    y = float(m.C @ x)
    info.h_upper, info.h_lower = y_max - y, y - y_min
    if lo <= hi:
        return min(max(u_nom, lo), hi)
    info.slack = lo - hi
    return u_min if info.h_upper < info.h_lower else u_max
