"""The LQR + CBF baseline: the one-step bound against eq. (30), and safety on the nominal model.

Mapping the paper's rho to our gamma. The paper writes (26)-(27) as
    h1(t) = h(t+1) + rho1 h(t),   h2(t) = h(t+2) + rho2 h1(t) >= 0,
i.e. h(t+2) + rho2 h(t+1) + rho2 rho1 h(t) >= 0. Our discrete HOCBF (cbf.py, Zeng et al.) is
    psi2 = h(t+2) - (2 - g1 - g2) h(t+1) + (1 - g1)(1 - g2) h(t) >= 0,
so the two coincide for
    rho2 = -(2 - g1 - g2),   rho1 = -(1 - g1)(1 - g2) / (2 - g1 - g2)      (g1 + g2 < 2).
(The paper's rho in (0, 1] with plus signs is not a discrete CBF: it would let h fall below 0.)
one_step_bounds has no disturbance input, so (30) is taken with d_hat = 0 and a constant
limit ybar. For the lower limit, h = C x - y_min gives the same expression with ybar = y_min as
a lower bound on u.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from sdc_hil.core.cbf import one_step_bounds
from sdc_hil.core.lqr import LqrCbfController
from sdc_hil.core.model import DiscreteModel, Discretization, JointParams, discretize
from sdc_hil.core.registry import make_controller
from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.limits import Limits

LIMITS = Limits(lower=-0.5, upper=0.5, torque_min=-12.0, torque_max=12.0)
J_0 = 0.70e-3


def model(method: Discretization | str, N: float = 1.0, ts: float = 1e-3) -> DiscreteModel:
    return discretize(JointParams(J_0=J_0, I_m=1.0e-3, K_m=38.5, N_m=N), ts, method)


def rho_of_gamma(g1: float, g2: float) -> tuple[float, float]:
    rho2 = -(2.0 - g1 - g2)
    rho1 = -(1.0 - g1) * (1.0 - g2) / (2.0 - g1 - g2)
    return rho1, rho2


def beta_cbf(m: DiscreteModel, x: np.ndarray, ybar: float, rho1: float, rho2: float) -> float:
    """Eq. (30) as printed, with d_hat = 0 and ybar(t) = ybar(t+1) = ybar(t+2) = ybar."""
    C, A, B = m.C, m.A, m.B
    CAB = float(C @ A @ B)
    inner = ybar - C @ A @ A @ x + rho2 * (ybar - C @ A @ x + rho1 * (ybar - C @ x))
    return float(inner) / CAB


@pytest.mark.parametrize("N", [1.0, 6.0])
@pytest.mark.parametrize("ts", [1e-3, 5e-3])
def test_euler_relative_degree_two(N: float, ts: float) -> None:
    """CB = 0 and CAB = Ts^2 / (J_0 N_m) > 0 (the text after (29), with our C = [1/N 0 0 0])."""
    m = model(Discretization.EULER, N, ts)
    assert float(m.C @ m.B) == 0.0
    assert_allclose(float(m.C @ m.A @ m.B), ts**2 / (J_0 * N), rtol=1e-12)


@pytest.mark.parametrize("N", [1.0, 6.0])
@pytest.mark.parametrize("gammas", [(0.5, 0.5), (0.2, 0.7), (0.9, 0.05), (1.0, 0.3)])
def test_one_step_bounds_are_beta_cbf_under_euler(N: float, gammas: tuple[float, float]) -> None:
    g1, g2 = gammas
    rho1, rho2 = rho_of_gamma(g1, g2)
    m = model(Discretization.EULER, N)
    rng = np.random.default_rng(17)
    for _ in range(50):
        x = rng.normal(0.0, [0.3 * N, 5.0 * N, 0.3, 5.0])
        lo, hi = one_step_bounds(m.A, m.B, m.C, x, LIMITS.lower, LIMITS.upper, g1, g2)
        b_hi = beta_cbf(m, x, LIMITS.upper, rho1, rho2)
        b_lo = beta_cbf(m, x, LIMITS.lower, rho1, rho2)
        scale = max(1.0, abs(b_hi), abs(b_lo))
        assert_allclose(hi, b_hi, rtol=1e-9, atol=1e-9 * scale)
        assert_allclose(lo, b_lo, rtol=1e-9, atol=1e-9 * scale)
        # The interval width is gamma1 gamma2 (y_max - y_min) / CAB, whatever the state.
        assert_allclose(hi - lo, g1 * g2 * 1.0 / float(m.C @ m.A @ m.B), rtol=1e-9)


def test_one_step_bound_makes_psi2_zero_on_the_boundary() -> None:
    """Under ZOH (CB != 0) with u(t+1) = u(t): at u = hi (lo) the tighter of psi1(0) and psi2(0)
    of the upper (lower) barrier is 0 and the other is not negative."""
    m = model(Discretization.ZOH)
    g1, g2 = 0.4, 0.6
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(0.0, [0.3, 5.0, 0.3, 5.0])
        lo, hi = one_step_bounds(m.A, m.B, m.C, x, LIMITS.lower, LIMITS.upper, g1, g2)
        for u, h_of_y in ((hi, lambda y: LIMITS.upper - y), (lo, lambda y: y - LIMITS.lower)):
            x1 = m.A @ x + m.B * u
            x2 = m.A @ x1 + m.B * u
            h = [h_of_y(float(m.C @ z)) for z in (x, x1, x2)]
            psi1 = h[1] - (1 - g1) * h[0]
            psi2 = h[2] - (2 - g1 - g2) * h[1] + (1 - g1) * (1 - g2) * h[0]
            assert abs(min(psi1, psi2)) < 1e-12
            assert min(psi1, psi2) > -1e-12


def test_filter_clips_the_lqr_torque_into_the_cbf_interval() -> None:
    m = model(Discretization.EULER)
    s = ControllerSettings()
    c = make_controller("lqr_cbf", m, s, LIMITS)
    assert isinstance(c, LqrCbfController)
    rng = np.random.default_rng(8)
    inside = 0
    for _ in range(50):
        x = rng.normal(0.0, [0.3, 5.0, 0.3, 5.0])
        u = c.step(x, rng.uniform(-0.8, 0.8))
        lo, hi = one_step_bounds(m.A, m.B, m.C, x, LIMITS.lower, LIMITS.upper, s.gamma1, s.gamma2)
        lo, hi = max(lo, LIMITS.torque_min), min(hi, LIMITS.torque_max)
        if lo <= hi:
            inside += 1
            assert lo - 1e-12 <= u <= hi + 1e-12
    assert inside >= 25


def test_empty_interval_brakes_away_from_the_near_limit_and_counts() -> None:
    m = model(Discretization.EULER)
    c = make_controller("lqr_cbf", m, ControllerSettings(), LIMITS)
    # At 0.49 rad moving up at 80 rad/s: no torque in [-12, 12] satisfies psi2 >= 0.
    x = np.array([0.49, 80.0, 0.49, 80.0])
    lo, hi = one_step_bounds(m.A, m.B, m.C, x, LIMITS.lower, LIMITS.upper, 0.5, 0.5)
    assert hi < LIMITS.torque_min
    assert c.step(x, 0.0) == LIMITS.torque_min
    assert c.counters.slack_steps == 1
    assert c.step(-x, 0.0) == LIMITS.torque_max
    assert c.counters.slack_steps == 2


# --- safety on the nominal model ----------------------------------------------------------------


def safe_initial_states(m: DiscreteModel, g1: float, count: int, seed: int) -> list[np.ndarray]:
    """Rest, then random states with h >= 0 and psi_1 = h(1) - (1 - g1) h(0) >= 0 (u = 0)."""
    rng = np.random.default_rng(seed)
    out = [np.zeros(4)]
    while len(out) < count:
        y = rng.uniform(LIMITS.lower, LIMITS.upper)
        x = np.array([y, rng.normal(0, 2.0), y + rng.normal(0, 2e-3), rng.normal(0, 2.0)])
        y0, y1 = float(m.C @ x), float(m.C @ (m.A @ x))
        psi1 = min((LIMITS.upper - y1) - (1 - g1) * (LIMITS.upper - y0),
                   (y1 - LIMITS.lower) - (1 - g1) * (y0 - LIMITS.lower))
        if psi1 >= 0.0:
            out.append(x)
    return out


def worst_violation(method: Discretization) -> float:
    """Largest excursion beyond +-0.5 rad over 3 s of a 0.8 rad, 1 Hz sine (beyond both limits)."""
    m = model(method)
    s = ControllerSettings()
    c = make_controller("lqr_cbf", m, s, LIMITS)
    worst = -math.inf
    for i, x0 in enumerate(safe_initial_states(m, s.gamma1, 6, seed=3)):
        c.reset()
        x = x0.copy()
        phase = 0.0 if i % 2 == 0 else math.pi
        for k in range(3000):
            r = 0.8 * math.sin(2 * math.pi * k * m.ts + phase)
            u = min(max(c.step(x, r), LIMITS.torque_min), LIMITS.torque_max)
            x = m.A @ x + m.B * u
            y = float(m.C @ x)
            worst = max(worst, y - LIMITS.upper, LIMITS.lower - y)
        assert c.counters.slack_steps == 0  # the filter never had to relax
    return worst


@pytest.mark.slow
def test_lqr_cbf_keeps_the_nominal_euler_model_inside_the_limits() -> None:
    # Under Euler CB = 0: psi2(0) >= 0 at every step is exactly the HOCBF, so h stays >= 0.
    worst = worst_violation(Discretization.EULER)
    assert worst <= 1e-6
    assert worst > -1e-3  # and the joint was driven to the limit, not kept far from it


@pytest.mark.slow
def test_lqr_cbf_keeps_the_nominal_zoh_model_inside_the_limits() -> None:
    assert worst_violation(Discretization.ZOH) <= 1e-6
