"""Disturbance observer (DOB), eq. (18)-(20).

    z(t+1) = (I - L Bd) [z(t) + L x(t)] - L [A x(t) + B u(t)]
    d_hat(t) = z(t) + L x(t)

Working (19)-(20) through gives the error dynamics e(t+1) = (I - L Bd) e(t) (the paper prints
the opposite sign, paper-notes 4). L = (1 - lambda) pinv(Bd) places both eigenvalues of
(I - L Bd) at lambda = exp(p Ts) for the continuous pole p. The observer needs the full state
x(t) (paper-notes 5): positions from the encoders, velocities from the drive's estimate.
"""

from __future__ import annotations

import numpy as np

from .model import DiscreteModel


def observer_gain(m: DiscreteModel, pole: float) -> np.ndarray:
    """Gain L (2x4) with eig(I - L Bd) = exp(pole * Ts) (a double eigenvalue)."""
    if not pole < 0:
        raise ValueError(f"observer pole must be negative, got {pole}")
    lam = float(np.exp(pole * m.ts))
    return (1.0 - lam) * np.linalg.pinv(m.Bd)


class DisturbanceObserver:
    """Discrete DOB on the full measured state; one `update` per sample."""

    def __init__(self, m: DiscreteModel, pole: float) -> None:
        self.L = observer_gain(m, pole)
        self.eigenvalue = float(np.exp(pole * m.ts))
        n_d = m.Bd.shape[1]
        self._E = np.eye(n_d) - self.L @ m.Bd  # (I - L Bd)
        self._LA = self.L @ m.A
        self._LB = self.L @ m.B
        self.z = np.zeros(n_d)
        self._primed = False

    def reset(self) -> None:
        self.z[:] = 0.0
        self._primed = False

    def estimate(self, x: np.ndarray) -> np.ndarray:
        """d_hat(t) = z(t) + L x(t). The first call starts from d_hat = 0."""
        if not self._primed:
            self.z = -self.L @ x
            self._primed = True
        return self.z + self.L @ x

    def advance(self, x: np.ndarray, d_hat: np.ndarray, u: float) -> None:
        """z(t+1) from x(t), d_hat(t) = z(t) + L x(t) and the input u(t) actually applied."""
        self.z = self._E @ d_hat - self._LA @ x - self._LB * u
