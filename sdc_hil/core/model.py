"""Nominal flexible-joint model: continuous form (15) and its discretizations.

State x = [theta, theta_dot, q, q_dot] (motor angle before the gear, link angle), input u the
motor torque, disturbance d = [d1, d2] in rad/s^2 (motor and link channels, eq. (13)-(14)).

The controller only ever sees the *nominal* parameters (J_0, I_m, K_m, N_m); the true ones
belong to the plant in firmware_sim. The output is the gear-output angle y = theta / N_m, so
limits and references are joint angles whatever the gear ratio (for N_m = 1 this is the
paper's C = [1 0 0 0]). The link angle q would have relative degree 4, too high for a
second-order CBF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from sdc_hil.schema.nominal import Discretization, JointParams


@dataclass(frozen=True)
class ContinuousModel:
    Ac: np.ndarray
    Bc: np.ndarray
    Bdc: np.ndarray
    C: np.ndarray


@dataclass(frozen=True)
class DiscreteModel:
    """x(t+1) = A x + B u + Bd d,  y = C x.

    With an input delay tau > 0 the state carries the torque still in flight: x = [theta,
    theta_dot, q, q_dot, u(t-1)], so x(t+1) = Phi x + Gamma1 u(t-1) + Gamma0 u(t) + Bd d is
    again of this form (see `discretize`). `n` counts that extra state; `n_joint` does not.
    """

    A: np.ndarray
    B: np.ndarray  # shape (n,)
    Bd: np.ndarray  # shape (n, 2)
    C: np.ndarray  # shape (n,)
    ts: float
    method: Discretization
    input_delay: float = 0.0  # s, in [0, ts]: when a torque computed at t_k starts to act

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def n_joint(self) -> int:
        """The joint's own states (4): the measured part of x."""
        return N_JOINT

    @property
    def delayed(self) -> bool:
        return self.n > N_JOINT


N_JOINT = 4


def continuous(p: JointParams) -> ContinuousModel:
    """Matrices of eq. (15) with the nominal J_0 (eq. (13))."""
    J, I, K, N = p.J_0, p.I_m, p.K_m, p.N_m
    Ac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-K / (J * N**2), 0.0, K / (J * N), 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [K / (I * N), 0.0, -K / I, 0.0],
        ]
    )
    Bc = np.array([0.0, 1.0 / J, 0.0, 0.0])
    Bdc = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([1.0 / N, 0.0, 0.0, 0.0])
    return ContinuousModel(Ac, Bc, Bdc, C)


def discretize(p: JointParams, ts: float, method: Discretization | str,
               input_delay: float = 0.0) -> DiscreteModel:
    """Forward Euler as eq. (16), or the exact zero-order hold of (15).

    A torque computed from the sample at t_k acts from t_k + tau on (compute, bus, drive). For
    tau in (0, ts] the sampled system with that delay (Astrom & Wittenmark, Computer-Controlled
    Systems, sampling of systems with time delay) is

        x(k+1) = Phi x(k) + Gamma1 u(k-1) + Gamma0 u(k) + Bd d(k),
        Gamma0 = int_0^(ts-tau) e^(A s) ds B,   Gamma1 = e^(A (ts-tau)) int_0^tau e^(A s) ds B,

    returned in state form with u(k-1) as a fifth state. tau = ts (a drive that applies each
    command at the next SYNC) gives Gamma0 = 0. The disturbances act without delay. tau = 0 is
    the paper's undelayed model, unchanged.
    """
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"sample time must be finite and positive, got {ts}")
    if not (math.isfinite(input_delay) and 0.0 <= input_delay <= ts * (1 + 1e-9)):
        raise ValueError(f"input delay must lie in [0, ts = {ts}] s, got {input_delay}")
    input_delay = min(input_delay, ts)
    method = Discretization(method)
    cm = continuous(p)
    n = cm.Ac.shape[0]
    if method is Discretization.EULER:
        A = np.eye(n) + cm.Ac * ts
        gamma0 = cm.Bc * (ts - input_delay)
        gamma1 = cm.Bc * input_delay
        Bd = cm.Bdc * ts
    else:
        A, gamma_h, Bd = _zoh(cm, ts)
        if input_delay == 0.0:
            gamma0, gamma1 = gamma_h, np.zeros(n)
        else:
            phi_rest, gamma0, _ = _zoh(cm, ts - input_delay)
            _, gamma_tau, _ = _zoh(cm, input_delay)
            gamma1 = phi_rest @ gamma_tau
    if input_delay == 0.0:
        return DiscreteModel(A=A, B=gamma0, Bd=Bd, C=cm.C.copy(), ts=ts, method=method)
    Az = np.zeros((n + 1, n + 1))
    Az[:n, :n] = A
    Az[:n, n] = gamma1
    Bz = np.append(gamma0, 1.0)
    Bdz = np.vstack([Bd, np.zeros((1, Bd.shape[1]))])
    Cz = np.append(cm.C, 0.0)
    return DiscreteModel(A=Az, B=Bz, Bd=Bdz, C=Cz, ts=ts, method=method,
                         input_delay=input_delay)


def _zoh(cm: ContinuousModel, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e^(A t), int_0^t e^(A s) ds B, the same for Bd): one matrix exponential (Van Loan)."""
    n = cm.Ac.shape[0]
    inputs = np.column_stack([cm.Bc, cm.Bdc])
    m = inputs.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = cm.Ac
    big[:n, n:] = inputs
    e = expm(big * t)
    return e[:n, :n], e[:n, n], e[:n, n + 1 :]


def steady_state_map(m: DiscreteModel) -> np.ndarray:
    """Inverse of the target system (42), so [x_bar; u_bar] = T @ [-Bd d_hat; y_r].

    The 5x5 matrix [[A - I, B], [C, 0]] is invertible for this plant (no transmission zero at
    z = 1 from u to theta); raises if a model breaks that.
    """
    n = m.n
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = m.A - np.eye(n)
    M[:n, n] = m.B
    M[n, :n] = m.C
    if np.linalg.cond(M) > 1e12:
        raise ValueError("steady-state target system (42) is singular for this model")
    return np.linalg.inv(M)
