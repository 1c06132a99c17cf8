"""Condensed predictions over the horizon, eq. (32)-(35) in state form.

Stacking x_0 .. x_N gives X = Sx x0 + Su U + Sd d_hat with the disturbance held constant over
the horizon (d_{k+1} = d_k, eq. (41)); outputs are Y = Ox x0 + Ou U + Od d_hat.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import DiscreteModel


@dataclass(frozen=True)
class Prediction:
    horizon: int
    Sx: np.ndarray  # ((N+1) n, n)
    Su: np.ndarray  # ((N+1) n, N)
    Sd: np.ndarray  # ((N+1) n, n_d)
    Ox: np.ndarray  # (N+1, n): output rows C x_k
    Ou: np.ndarray  # (N+1, N)
    Od: np.ndarray  # (N+1, n_d)


def condense(m: DiscreteModel, horizon: int) -> Prediction:
    if horizon < 1:
        raise ValueError(f"horizon N must be at least 1, got {horizon}")
    n, n_d, N = m.n, m.Bd.shape[1], horizon
    Sx = np.zeros(((N + 1) * n, n))
    Su = np.zeros(((N + 1) * n, N))
    Sd = np.zeros(((N + 1) * n, n_d))
    Ak = np.eye(n)
    powers = [Ak]
    for _ in range(N):
        Ak = m.A @ Ak
        powers.append(Ak)
    for k in range(N + 1):
        rows = slice(k * n, (k + 1) * n)
        Sx[rows] = powers[k]
        for j in range(k):
            Su[rows, j] = powers[k - 1 - j] @ m.B
        Sd[rows] = sum((powers[i] @ m.Bd for i in range(k)), np.zeros((n, n_d)))
    Cblk = np.kron(np.eye(N + 1), m.C[None, :])
    return Prediction(N, Sx, Su, Sd, Cblk @ Sx, Cblk @ Su, Cblk @ Sd)
