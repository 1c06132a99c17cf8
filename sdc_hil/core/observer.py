"""Disturbance observer (DOB), eq. (18)-(20).

    z(t+1) = (I - L Bd) [z(t) + L x(t)] - L [A x(t) + B u(t)]
    d_hat(t) = z(t) + L x(t)

Working (19)-(20) through gives the error dynamics e(t+1) = (I - L Bd) e(t) (the paper prints
the opposite sign). L = (1 - lambda) pinv(Bd) places both eigenvalues of
(I - L Bd) at lambda = exp(p Ts) for the continuous pole p. The observer needs the full state
x(t): positions from the encoders, velocities from the drive's estimate.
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
    """Discrete DOB on the full measured state; one `estimate` and one `advance` per sample."""

    def __init__(self, m: DiscreteModel, pole: float) -> None:
        self.L = observer_gain(m, pole)
        self.eigenvalue = float(np.exp(pole * m.ts))
        n_d = m.Bd.shape[1]
        E = np.eye(n_d) - self.L @ m.Bd  # (I - L Bd)
        # z(t+1) = E d_hat(t) - L A x(t) - L B u(t) = W [x(t); d_hat(t); u(t)]: one product.
        self._LB = self.L @ m.B
        self._W = np.hstack([-self.L @ m.A, E, -self._LB[:, None]])
        self._stacked = np.zeros(self._W.shape[1])
        self.z = np.zeros(n_d)
        self._primed = False

    def reset(self) -> None:
        self.z[:] = 0.0
        self._primed = False

    def estimate(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """d_hat(t) = z(t) + L x(t), into `out` when given. The first call starts from d_hat = 0."""
        d_hat = np.dot(self.L, x, out=out)
        if not self._primed:
            np.negative(d_hat, out=self.z)  # z(0) = -L x(0)
            self._primed = True
        d_hat += self.z
        return d_hat

    def advance(self, x: np.ndarray, d_hat: np.ndarray, u: float) -> None:
        """z(t+1) from x(t), d_hat(t) = z(t) + L x(t) and the input u(t) actually applied."""
        s, n = self._stacked, x.shape[0]
        s[:n] = x
        s[n:-1] = d_hat
        s[-1] = u
        self.advance_stacked(s)

    def advance_stacked(self, xdu: np.ndarray) -> None:
        """`advance` from [x(t); d_hat(t); u(t)] already stacked in one vector (no copies)."""
        np.dot(self._W, xdu, out=self.z)

    def correct_input(self, du: float) -> None:
        """The input applied at the last advance was du more than the one it was given."""
        self.z -= self._LB * du
