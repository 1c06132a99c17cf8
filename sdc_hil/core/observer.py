"""Disturbance observer (DOB), eq. (18)-(20).

    z(t+1) = (I - L Bd) [z(t) + L x(t)] - L [A x(t) + B u(t)]
    d_hat(t) = z(t) + L x(t)

Working (19)-(20) through gives the error dynamics e(t+1) = (I - L Bd) e(t) (the paper prints
the opposite sign). L = diag(1 - lambda_i) pinv(Bd) makes I - L Bd = diag(lambda_1, lambda_2),
lambda_i = exp(p_i Ts): the paper's one pole p for both channels unless the link channel is
given its own (docs/controller.md, "500 Hz"). The observer needs the full state x(t): positions
from the encoders, velocities from the drive's estimate.
"""

from __future__ import annotations

import numpy as np

from .model import DiscreteModel


def observer_gain(m: DiscreteModel, pole: float, pole_link: float | None = None) -> np.ndarray:
    """Gain L (2 x n) with I - L Bd = diag(exp(pole Ts), exp(pole_link Ts)); pole_link None:
    the same pole for both channels (a double eigenvalue)."""
    return (1.0 - eigenvalues(m, pole, pole_link))[:, None] * np.linalg.pinv(m.Bd)


def eigenvalues(m: DiscreteModel, pole: float, pole_link: float | None = None) -> np.ndarray:
    """The error eigenvalues (motor channel d1, link channel d2) for the continuous poles."""
    poles = np.array([pole, pole if pole_link is None else pole_link], dtype=float)
    if not np.all(poles < 0):
        raise ValueError(f"observer poles must be negative, got {pole}, {pole_link}")
    return np.exp(poles * m.ts)


class DisturbanceObserver:
    """Discrete DOB on the full measured state; one `estimate` and one `advance` per sample."""

    def __init__(self, m: DiscreteModel, pole: float, pole_link: float | None = None) -> None:
        self.L = observer_gain(m, pole, pole_link)
        self.eigenvalues = eigenvalues(m, pole, pole_link)  # (d1, d2)
        self.eigenvalue = float(self.eigenvalues[0])  # the motor channel's (the paper's one)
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
