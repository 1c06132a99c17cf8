"""Kalman-filter disturbance observer: velocities and disturbances from the two encoders alone.

The model (15) augmented with the disturbances as random walks (the paper's future work):

    z = [theta, theta_dot, q, q_dot, d1, d2],   z(t+1) = Az z(t) + Bz u(t) (+ Gamma1 u(t-1)) + w
    y = [theta, q] + v   (motor and link encoder positions, in rad)

With an input delay the torque in flight u(t-1) is a known input (the controller sent it), not a
state to estimate. The measurement noise is each encoder's quantization, one count q gives
q^2 / 12, plus its Gaussian noise in counts (encoders.noise_counts), taken as at least
controller.kalman_min_noise_counts: quantization is white only while the joint moves many
counts a sample, and at rest it is a slowly varying bias a filter trusting q^2 / 12 follows (a
filter that fast made the closed loop cross the limit under the load step: docs/controller.md,
"Estimator"). The process noise (controller.kalman_*) is a tuning.

The gain is the steady-state one, from the DARE: the model and both covariances are constant,
so the time-varying gain converges to it within tens of samples, and a constant gain keeps the
step to two small products (no covariance update on the 1 kHz path). The filter starts from the
first measured positions, at rest, with the disturbances at 0.

Same interface as observer.DisturbanceObserver (`estimate`, `advance`, `advance_stacked`,
`correct_input`, `reset`, `eigenvalue`), so every controller takes either. `estimate` also
writes the filtered joint state over the measurement it is given: the measured velocities are
never used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.encoders import EncoderParams

from .model import N_JOINT, DiscreteModel

N_D = 2  # disturbance states d1, d2


@dataclass(frozen=True)
class KalmanNoise:
    """Covariances of the filter: measurement (rad^2) and process (per sample), diagonal."""

    motor_var: float  # motor encoder position, rad^2
    link_var: float  # link encoder position, rad^2
    velocity_var: float  # both velocities, (rad/s)^2 per sample
    d1_var: float  # disturbance increments, (rad/s^2)^2 per sample
    d2_var: float

    def __post_init__(self) -> None:
        # A disturbance without process noise would never be estimated (its gain tends to 0).
        for name in ("motor_var", "link_var", "d1_var", "d2_var"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and positive, got {value}")
        if not (math.isfinite(self.velocity_var) and self.velocity_var >= 0):
            raise ValueError(f"velocity_var must be finite and non-negative, got "
                             f"{self.velocity_var}")

    @classmethod
    def of(cls, settings: ControllerSettings, encoders: EncoderParams) -> KalmanNoise:
        """From the encoders' resolution and noise and the controller's process noise."""
        noise = max(encoders.noise_counts, settings.kalman_min_noise_counts)
        counts_var = 1.0 / 12.0 + noise**2  # quantization + Gaussian, counts^2
        motor_res = 2.0 * math.pi / encoders.motor_counts_per_rev
        link_res = 2.0 * math.pi / encoders.link_counts_per_rev
        return cls(motor_var=counts_var * motor_res**2, link_var=counts_var * link_res**2,
                   velocity_var=settings.kalman_velocity_noise**2,
                   d1_var=settings.kalman_d1_noise**2, d2_var=settings.kalman_d2_noise**2)


def augmented(m: DiscreteModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Az, Bz, Gz, H): z(t+1) = Az z + Bz u(t) + Gz u(t-1), y = H z, on the 6 states."""
    n = N_JOINT
    Az = np.eye(n + N_D)
    Az[:n, :n] = m.A[:n, :n]
    Az[:n, n:] = m.Bd[:n]
    Bz = np.zeros(n + N_D)
    Bz[:n] = m.B[:n]
    Gz = np.zeros(n + N_D)
    if m.delayed:
        Gz[:n] = m.A[:n, n]
    H = np.zeros((2, n + N_D))
    H[0, 0] = H[1, 2] = 1.0
    return Az, Bz, Gz, H


def kalman_gain(m: DiscreteModel, noise: KalmanNoise) -> tuple[np.ndarray, np.ndarray]:
    """(K, P): the steady-state gain (6x2) of the filtered form and the prior covariance."""
    Az, _, _, H = augmented(m)
    W = np.diag([0.0, noise.velocity_var, 0.0, noise.velocity_var, noise.d1_var, noise.d2_var])
    V = np.diag([noise.motor_var, noise.link_var])
    P = solve_discrete_are(Az.T, H.T, W, V)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + V)
    if not np.all(np.isfinite(K)):
        raise ValueError("Kalman gain is not finite for this model and noise")
    return K, P


def equivalent_eigenvalue(m: DiscreteModel, K: np.ndarray, steps: int = 2000) -> float:
    """The first-order eigenvalue lambda with the same summed error as the filter's
    disturbance estimate after a unit step of each disturbance, the slower channel counted:
    sum_t e(t) = e(0) / (1 - lambda). The adaptive margin (cbf.AdaptiveMargin) assumes a
    first-order error; this is its stand-in for a filter whose error is not first order."""
    Az, _, _, H = augmented(m)
    E = (np.eye(Az.shape[0]) - K @ H) @ Az  # error dynamics e(t+1) = (I - K H) Az e(t)
    lam = 0.0
    for j in range(N_D):
        e = np.zeros(Az.shape[0])
        e[N_JOINT + j] = 1.0
        total = 0.0
        for _ in range(steps):
            total += abs(e[N_JOINT + j])
            e = E @ e
        lam = max(lam, 1.0 - 1.0 / total)
    return float(min(max(lam, 0.0), 1.0 - 1e-6))


class KalmanObserver:
    """Steady-state Kalman filter on the disturbance-augmented model; one `estimate` and one
    `advance` per sample, as DisturbanceObserver."""

    def __init__(self, m: DiscreteModel, noise: KalmanNoise) -> None:
        self.noise = noise
        self.K, self.P = kalman_gain(m, noise)
        self.eigenvalue = equivalent_eigenvalue(m, self.K)
        Az, Bz, Gz, H = augmented(m)
        nz = Az.shape[0]
        # Posterior z = (I - K H) z_prior + K y: one product on [z_prior; theta; q].
        self._correct = np.hstack([np.eye(nz) - self.K @ H, self.K])
        self._zy = np.zeros(nz + 2)
        self._prior = self._zy[:nz]
        # The prior of the next sample, z(t+1) = Az z + Gz u(t-1) + Bz u(t): one product on
        # [z; u(t-1); u(t)], z the posterior `estimate` wrote (self.z is a view).
        self._zu = np.zeros(nz + 2)
        self.z = self._zu[:nz]
        self._W = np.hstack([Az, Gz[:, None], Bz[:, None]])
        self._Bz = Bz
        self._in_flight = N_JOINT if m.delayed else None
        self._primed = False

    def reset(self) -> None:
        self._prior[:] = 0.0
        self._zu[:] = 0.0
        self._primed = False

    def estimate(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Correct with the measured positions x[0], x[2]; writes the filtered joint state over
        x[:4] and returns d_hat (into `out` when given). The first call starts from the measured
        positions, at rest, the disturbances at 0."""
        zy, nz = self._zy, self._prior.shape[0]
        if not self._primed:
            self._prior[:] = 0.0
            self._prior[0] = x[0]
            self._prior[2] = x[2]
            self._primed = True
        zy[nz] = x[0]
        zy[nz + 1] = x[2]
        z = np.dot(self._correct, zy, out=self.z)
        x[:N_JOINT] = z[:N_JOINT]
        d_hat = z[N_JOINT:]
        if out is None:
            return d_hat.copy()
        out[:] = d_hat
        return out

    def advance(self, x: np.ndarray, d_hat: np.ndarray, u: float) -> None:
        """The prior of the next sample from the last estimate and the torque u applied.

        The filter advances from its own posterior: of x only the torque in flight (x[4] of a
        delayed model) is read, and d_hat not at all (a controller without disturbance
        compensation passes zeros)."""
        zu = self._zu
        if self._in_flight is not None:
            zu[-2] = x[self._in_flight]
        zu[-1] = u
        np.dot(self._W, zu, out=self._prior)

    def advance_stacked(self, xdu: np.ndarray) -> None:
        """`advance` from [x(t); d_hat(t); u(t)] stacked in one vector, as the MPC keeps it."""
        zu = self._zu
        if self._in_flight is not None:
            zu[-2] = xdu[self._in_flight]
        zu[-1] = xdu[-1]
        np.dot(self._W, zu, out=self._prior)

    def correct_input(self, du: float) -> None:
        """The input applied at the last advance was du more than the one it was given."""
        self._prior += self._Bz * du
