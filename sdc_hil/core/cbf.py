"""Discrete high-order control barrier functions along the horizon, both limits, on the motor
angle over the gear, the link angle or both (limits.output).

Barriers h_up(x) = y_max - m - y and h_lo(x) = y - y_min - m, with m >= 0 a margin and y the
bounded angle. For the motor angle theta / N_m (relative degree 2 in the torque), following
Zeng, Zhang & Sreenath (ACC 2021) rather than the single bound (30) of the paper, the
second-order condition is imposed along the horizon on predicted outputs:

    psi_1(k) = h(k+1) - (1 - g1) h(k)
    psi_2(k) = psi_1(k+1) - (1 - g2) psi_1(k)
             = h(k+2) - (2 - g1 - g2) h(k+1) + (1 - g1)(1 - g2) h(k)  >=  -s,   k = 0..N-2
    and psi_1(0) >= -s when u_0 enters h(1) (ZOH; see psi_matrix)

The link angle q has relative degree 4 (torque -> motor -> spring -> link), so its barrier is
the fourth-order chain psi_4(k) = prod_i (z - (1 - g)) h(k) >= -s, k = 0..N-4, with one rate
g = 1 - exp(-link_rate ts) for the four factors (chain_psi): a rate per second, above the
~330 rad/s flexible mode, whose ripple would otherwise dominate the fourth difference of q and
make the rows infeasible. No lower-order psi row is imposed on q: u_0 moves q(1) by
~ts^4 K / (J I), so such rows would be fixed by the state. Each link row is scaled so that its
coefficients sum to g1 g2 like a motor row: a slack s then means the same steady violation on
either angle, and the one shared slack weighs both alike.

With Y = Ox x0 + Ou U + Od d_hat each row is affine in the stacked inputs U, so the CBF stays a
QP whatever the discretization: with ZOH, CB != 0 and u_1 enters h(1); the
stacked form keeps that term instead of dropping it. s >= 0 is the slack of the soft variant.

Disturbance-aware margin (the paper claims one but gives no formula): a first
order observer with eigenvalue lam has error e(t) = lam^t e(0), so the present error can be
estimated from the last increment of the estimate, e_hat = lam / (1 - lam) |d_hat(t) -
d_hat(t-1)|. Its effect on the predicted output k steps ahead is bounded by |Od_k| e_hat,
which tightens both barriers while the observer is still catching up with a disturbance and
vanishes once it has converged. Each bounded angle has its own profile (its own Od). With an
input delay the increment is taken over M = 2 samples, e_hat = lam^M / (1 - lam^M) |d_hat(t) -
d_hat(t-M)|, as exact for a step: the margin reaches the torque through the disturbance its own
torque changes cause (the inertia error), a loop the delay destabilizes at the one-sample gain
(docs/controller.md, "Margin and input delay").
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .prediction import OutputPrediction, Prediction


def psi_matrix(horizon: int, g1: float, g2: float, first_order_at: int | None) -> np.ndarray:
    """Rows map [h(0) .. h(N)] to psi_2(k), k = 0..N-2, after an optional psi_1(k) row at
    k = first_order_at.

    The high-order condition only keeps h >= 0 from states where psi_1 >= 0 too. Under Euler
    psi_1(0) is fixed by the measured state (CB = 0); under ZOH it depends on u_0, and without
    the psi_1(0) >= 0 row the optimizer may trade it away (docs/controller.md, "CBF"). With an
    input delay the first psi_1 that u_0 can move comes later, and that one is imposed.
    """
    if not (0 < g1 <= 1 and 0 < g2 <= 1):
        raise ValueError(f"CBF rates must lie in (0, 1], got {g1}, {g2}")
    N = horizon
    rows = []
    if first_order_at is not None:
        row = np.zeros(N + 1)
        row[first_order_at], row[first_order_at + 1] = -(1 - g1), 1.0
        rows.append(row)
    for k in range(N - 1):
        row = np.zeros(N + 1)
        row[k] = (1 - g1) * (1 - g2)
        row[k + 1] = -(2 - g1 - g2)
        row[k + 2] = 1.0
        rows.append(row)
    return np.array(rows).reshape(len(rows), N + 1)


LINK_ORDER = 4  # relative degree of the link angle q in the torque


def chain_coefficients(rates: tuple[float, ...] | list[float]) -> np.ndarray:
    """a_0..a_r with psi_r(k) = sum_i a_i h(k+i) = prod_i (z - (1 - g_i)) h(k); a_r = 1."""
    poly = np.array([1.0])
    for g in rates:
        poly = np.convolve(poly, [1.0, -(1.0 - g)])
    return poly[::-1].copy()


def chain_psi(horizon: int, rates: list[float], scale_to: float) -> np.ndarray:
    """Rows psi_r(k), k = 0..N-r, for the r = len(rates) rates per step, scaled so that each
    row's coefficients sum to `scale_to` (their sum is prod(rates) before)."""
    if not all(0 < g <= 1 for g in rates):
        raise ValueError(f"link CBF rates must lie in (0, 1] per step, got {rates}")
    N, order = horizon, len(rates)
    if order + 1 > N:
        raise ValueError(f"horizon N = {N} is too short for the link angle's order-{order} "
                         f"barrier: N >= {order + 1} needed")
    a = chain_coefficients(rates) * (scale_to / float(np.prod(rates)))
    rows = np.zeros((N - order + 1, N + 1))
    for k in range(N - order + 1):
        rows[k, k : k + order + 1] = a
    return rows


def motor_psi(out: OutputPrediction, horizon: int, g1: float, g2: float,
              delayed: bool) -> np.ndarray:
    """psi_matrix for the motor angle's prediction: the psi_1 row where u_0 first moves it."""
    # The first h(k) that u_0 moves: k = 1 under ZOH, 2 under Euler or on a synchronous drive.
    first = next((k for k in range(1, horizon + 1)
                  if np.any(np.abs(out.Ou[k]) > 1e-12)), None)
    first_order_at = None  # Euler without delay: psi_1(0) is fixed by the measured state
    if first == 1 or (delayed and first is not None):
        first_order_at = first - 1
    return psi_matrix(horizon, g1, g2, first_order_at)


@dataclass(frozen=True)
class CbfRows:
    """G_u U - s <= base(limits, margin) + Hx x0 + Hd d_hat  (upper rows, then lower rows).

    With several bounded angles (limits.output both) their rows are stacked, and Psi is block
    diagonal: each block maps that angle's [h(0) .. h(N)] to its rows, so the margin profile is
    one m_0..m_N per angle, concatenated.
    """

    Gu: np.ndarray  # (2 rows, N)
    Hx: np.ndarray  # (2 rows, n)
    Hd: np.ndarray  # (2 rows, n_d)
    Psi: np.ndarray  # (rows, B (N+1)) for B bounded angles
    margin_gain: np.ndarray  # (B (N+1), n_d): |Od|, output effect of a unit disturbance error
    # (B (N+1),): True on the entries whose margin decays with the observer instead of
    # following each step's increment (the link's: see AdaptiveMargin)
    margin_held: np.ndarray

    @property
    def rows(self) -> int:
        return self.Gu.shape[0]

    def base(self, y_min: float, y_max: float, margin: np.ndarray) -> np.ndarray:
        """Constant part of the right-hand side for the limits and margin profile m.

        Affine in the margin: base(m) = base(0) + margin_map() @ m.
        """
        g = self.Psi.sum(axis=1)  # g1 g2 on psi_2 and link rows, g1 on the psi_1 row
        pm = self.Psi @ margin
        return np.concatenate([g * y_max - pm, -g * y_min - pm])

    def margin_map(self) -> np.ndarray:
        """(rows, B (N+1)): how the margin profile enters base, -Psi on both barriers' rows."""
        return -np.vstack([self.Psi, self.Psi])


def stack_rows(blocks: list[tuple[OutputPrediction, np.ndarray, float, bool]]) -> CbfRows:
    """The rows of each (angle's prediction, its Psi, its margin's scale, whether its margin
    is held), stacked.

    With an input delay the first rows can be fixed by the torque already in flight: no
    decision changes them, so they could only make the hard QP infeasible. They are left out.
    """
    psis, po_u, po_x, po_d, gains, held = [], [], [], [], [], []
    for out, Psi, margin_scale, hold in blocks:
        PO_u = Psi @ out.Ou
        free = np.max(np.abs(PO_u), axis=1) <= 1e-12 * np.max(np.abs(PO_u))
        Psi = Psi[~free]
        psis.append(Psi)
        po_u.append(Psi @ out.Ou)
        po_x.append(Psi @ out.Ox)
        po_d.append(Psi @ out.Od)
        gains.append(margin_scale * np.abs(out.Od))
        held.append(np.full(out.Od.shape[0], hold))
    n_rows = sum(p.shape[0] for p in psis)
    Psi_all = np.zeros((n_rows, sum(p.shape[1] for p in psis)))
    r = c = 0
    for p in psis:
        Psi_all[r : r + p.shape[0], c : c + p.shape[1]] = p
        r, c = r + p.shape[0], c + p.shape[1]
    PO_u, PO_x, PO_d = np.vstack(po_u), np.vstack(po_x), np.vstack(po_d)
    return CbfRows(
        Gu=np.vstack([PO_u, -PO_u]),
        Hx=np.vstack([-PO_x, PO_x]),
        Hd=np.vstack([-PO_d, PO_d]),
        Psi=Psi_all,
        margin_gain=np.vstack(gains),
        margin_held=np.concatenate(held),
    )


def horizon_rows(pred: Prediction, g1: float, g2: float, delayed: bool = False) -> CbfRows:
    """The rows for the horizon on the prediction's own output, as a motor angle. `delayed`:
    the prediction carries an input delay, so u_0 may first reach the output at h(2) (a
    synchronous drive); the psi_1 row goes there."""
    out = OutputPrediction(pred.Ox, pred.Ou, pred.Od)
    return stack_rows([(out, motor_psi(out, pred.horizon, g1, g2, delayed), 1.0, False)])


class AdaptiveMargin:
    """Margin profile m_k = min(scale |Od_k| e_hat, cap) driven by the observer (see module doc).

    On held entries (the link's) the margin is max(that, lam m_k(t-1)): the estimation error
    decays like lam^t, so its margin need not fall faster. Following the increment alone, a
    load that rises over many steps made the link's margin jump by tens of mrad between
    cycles, and the torque with it (from bound to bound while riding the limit).

    `lag` M: e_hat from the increment over M samples, lam^M / (1 - lam^M) |d_hat(t) -
    d_hat(t-M)|, exact for a step disturbance from M samples after it on; M = 1 is the
    one-sample estimate. `eigenvalue`: the observer's, one for both channels or one per channel.
    """

    def __init__(self, rows: CbfRows, eigenvalue: float | np.ndarray, scale: float, cap: float,
                 lag: int = 1) -> None:
        if lag < 1:
            raise ValueError(f"margin lag must be at least one sample, got {lag}")
        # scale |Od_k| lam^M / (1 - lam^M), applied to |d_hat(t) - d_hat(t-M)|: one product.
        lam = eigenvalue**lag
        self._gain = rows.margin_gain * (scale * lam / (1.0 - lam))
        self._cap = cap
        self._step = np.zeros(2)  # |d_hat(t) - d_hat(t-M)| of the two channels (d1, d2)
        self._past: deque[tuple[float, float]] = deque(maxlen=lag)  # d_hat(t-M) .. d_hat(t-1)
        # Held entries decay at the slower channel's rate (one channel's error may still last).
        slow = float(np.max(eigenvalue))
        self._decay = np.where(rows.margin_held, slow, 0.0) if rows.margin_held.any() else None
        self._prev = np.zeros(rows.margin_held.size)

    def reset(self) -> None:
        self._past.clear()
        self._prev[:] = 0.0

    def __call__(self, d_hat: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The profile m_0..m_N for this step's estimate, written into `out` when given."""
        # The two channels as Python floats: a third of the cost of three ufuncs on (2,).
        d1, d2 = d_hat.tolist()
        past = self._past
        l1, l2 = past[0] if past else (d1, d2)  # none yet: zero margin; the oldest kept
        past.append((d1, d2))
        step = self._step
        step[0], step[1] = abs(d1 - l1), abs(d2 - l2)
        m = np.dot(self._gain, step, out=out)
        if self._decay is not None:
            np.maximum(m, self._decay * self._prev, out=m)
            np.minimum(m, self._cap, out=m)
            self._prev[:] = m
            return m
        return np.minimum(m, self._cap, out=m)


def fixed_margin(rows: CbfRows, d_max: np.ndarray) -> np.ndarray:
    """Worst-case tightening of a robust MPC: the output effect of |d| <= d_max at every step."""
    return rows.margin_gain @ np.abs(d_max)


def one_step_bounds(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    x: np.ndarray,
    y_min: float,
    y_max: float,
    g1: float,
    g2: float,
    delayed: bool = False,
) -> tuple[float, float]:
    """Input interval from psi_2(0) >= 0 for a filter that holds u over two samples.

    This is (28)-(31) generalized: with u(t+1) = u(t) the u(t+1) term is kept (CB != 0 under
    ZOH); under Euler CB = 0 and the bound is exactly beta_CBF of (30). Under ZOH u(t) also
    enters h(t+1), so psi_1(0) >= 0 is imposed too (as the horizon rows do). Returns (lo, hi).
    """
    c1 = 2 - g1 - g2
    c0 = (1 - g1) * (1 - g2)
    # y(j) = y_free(j) + b(j) u with u held from now on, j = 0..3
    y_free, b = [float(C @ x)], [0.0]
    xj, bj = x, np.zeros_like(B)
    for _ in range(3):
        xj, bj = A @ xj, A @ bj + B
        y_free.append(float(C @ xj))
        b.append(float(C @ bj))
    g = g1 * g2
    # psi_2(k) = (g1 g2) y_max - [y(k+2) - c1 y(k+1) + c0 y(k)] >= 0 at the first k that u can
    # change: k = 0 without delay; with a torque in flight, psi_2(0) may be fixed already.
    for k in (0, 1):
        a = b[k + 2] - c1 * b[k + 1] + c0 * b[k]
        if abs(a) > 1e-12 * max(abs(v) for v in b):
            break
    free = y_free[k + 2] - c1 * y_free[k + 1] + c0 * y_free[k]
    hi = (g * y_max - free) / a
    lo = (g * y_min - free) / a
    # psi_1(j-1) = h(j) - (1 - g1) h(j-1) >= 0 at the first j whose h(j) u moves: j = 1 under
    # ZOH (none under Euler); with a delay (`delayed`) the first j with b(j) != 0.
    j = next((i for i in (1, 2, 3) if b[i] > 1e-12), None) if delayed else 1
    if j is not None and b[j] > 1e-12:
        y0, y1 = y_free[j - 1], y_free[j]
        hi = min(hi, (g1 * y_max - y1 + (1 - g1) * y0) / b[j])
        lo = max(lo, (g1 * y_min - y1 + (1 - g1) * y0) / b[j])
    return lo, hi


def held_chain_bounds(A: np.ndarray, B: np.ndarray, c: np.ndarray, x: np.ndarray,
                      y_min: float, y_max: float, a: np.ndarray) -> tuple[float, float]:
    """Input interval from psi_r(0) = sum_i a_i h(i) >= 0 with u held over the r samples, for
    an output c x of any relative degree (the link angle's one-step filter). (-inf, inf) when
    a held torque does not move psi_r(0)."""
    r = a.size - 1
    y_free, b = [float(c @ x)], [0.0]
    xj, bj = x, np.zeros_like(B)
    for _ in range(r):
        xj, bj = A @ xj, A @ bj + B
        y_free.append(float(c @ xj))
        b.append(float(c @ bj))
    gain = float(np.dot(a, b))
    if abs(gain) <= 1e-15:
        return -np.inf, np.inf
    free, g = float(np.dot(a, y_free)), float(a.sum())
    return (g * y_min - free) / gain, (g * y_max - free) / gain
