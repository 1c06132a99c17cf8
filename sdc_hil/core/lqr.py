"""LQR + CBF baseline: state feedback from the DARE with a one-step CBF safety filter.

Also the LQR design itself (Q, the DARE's F and the gain K), which the MPC shares: F is its
terminal weight and K its fallback law.

The LQR tracks the target (42) computed without a disturbance estimate (no DOB), and a CBF
filter clips its torque to the interval of `cbf.one_step_bounds`. When that interval and the
torque bounds do not intersect the filter keeps the torque bound on the side of the violated
limit ("filter-dependent" feasibility, Table 4) and counts the step as relaxed. Given a Kalman
filter it acts on the filtered state (its disturbance estimate unused, as without a DOB).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.limits import Limits

from .cbf import one_step_bounds
from .controller import Controller, StepInfo
from .kalman import KalmanNoise, KalmanObserver
from .model import DiscreteModel, steady_state_map


def state_weight(m: DiscreteModel, s: ControllerSettings) -> np.ndarray:
    """Q = q_angle C^T C + q_velocity on both velocities (C^T C weights the joint angle only)."""
    Q = s.q_angle * np.outer(m.C, m.C)
    Q[1, 1] += s.q_velocity
    Q[3, 3] += s.q_velocity
    return Q


def terminal_weight(m: DiscreteModel, Q: np.ndarray, r: float) -> np.ndarray:
    """F of the DARE (38)."""
    return solve_discrete_are(m.A, m.B[:, None], Q, np.array([[r]]))


def feedback_gain(m: DiscreteModel, F: np.ndarray, r: float) -> np.ndarray:
    """K = (r + B'FB)^-1 B'FA: the state feedback for the cost-to-go F."""
    B = m.B[:, None]
    return np.linalg.solve(r + B.T @ F @ B, B.T @ F @ m.A).ravel()


def lqr_gain(m: DiscreteModel, s: ControllerSettings) -> np.ndarray:
    """K of u = u_bar - K (x - x_bar), the infinite-horizon law behind F (eq. (47))."""
    return feedback_gain(m, terminal_weight(m, state_weight(m, s), s.r), s.r)


class LqrCbfController(Controller):
    model: DiscreteModel
    limits: Limits

    def __init__(
        self, name: str, model: DiscreteModel, settings: ControllerSettings, limits: Limits,
        kalman: KalmanNoise | None = None,
    ) -> None:
        super().__init__(name, model.n)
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
        m, lim, s = self.model, self.limits, self.settings
        if self.observer is not None:
            self.observer.estimate(x, out=self._d_unused)  # x becomes the filtered state
        reference = min(max(reference, lim.lower), lim.upper)  # as MpcController with a CBF
        u_nom = self._u_bar_r * reference - float(self.K @ (x - self._x_bar_r * reference))
        info.status = "filtered"
        u = cbf_filter(m, x, u_nom, lim.lower, lim.upper, lim.torque_min, lim.torque_max,
                       s.gamma1, s.gamma2, info)
        if self.observer is not None:
            self._u_advanced = min(max(u, lim.torque_min), lim.torque_max)  # the torque applied
            self.observer.advance(x, self._d_unused, self._u_advanced)
        return u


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
