"""Condensed predictions over the horizon, eq. (32)-(35) in state form.

Stacking x_0 .. x_N gives X = Sx x0 + Su U + Sd d_hat with the disturbance held constant over
the horizon (d_{k+1} = d_k, eq. (41)); outputs are Y = Ox x0 + Ou U + Od d_hat, for the model's
output C or (`output_prediction`) any other row of the state, such as the link angle.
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


@dataclass(frozen=True)
class OutputPrediction:
    """Y = Ox x0 + Ou U + Od d_hat for one output row c (y_k = c x_k, k = 0..N)."""

    Ox: np.ndarray
    Ou: np.ndarray
    Od: np.ndarray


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
    out = output_prediction(Sx, Su, Sd, N, m.C)
    return Prediction(N, Sx, Su, Sd, out.Ox, out.Ou, out.Od)


def output_prediction(Sx: np.ndarray, Su: np.ndarray, Sd: np.ndarray, horizon: int,
                      c: np.ndarray) -> OutputPrediction:
    """The stacked prediction of y = c x (a Prediction's Sx, Su, Sd)."""
    Cblk = np.kron(np.eye(horizon + 1), np.asarray(c, dtype=float)[None, :])
    return OutputPrediction(Cblk @ Sx, Cblk @ Su, Cblk @ Sd)


def link_row(m: DiscreteModel) -> np.ndarray:
    """c with c x = q, the link angle (the third state; a delayed model's fifth state is u)."""
    c = np.zeros(m.n)
    c[2] = 1.0
    return c


def gear_ratio(m: DiscreteModel) -> float:
    """N_m from the model itself: its rigid-body mode (A v = v) is theta = N_m q at rest."""
    a = m.A[:4, :4] - np.eye(4)
    v = np.linalg.svd(a)[2][-1]  # the right singular vector of the zero singular value
    return float(f"{v[0] / v[2]:.12g}")  # rounding error off: N_m = 1 stays exactly 1
