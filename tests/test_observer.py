"""The disturbance observer (18)-(20): eigenvalue placement, convergence, the literal form (20)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from sdc_hil.core.model import DiscreteModel, Discretization, JointParams, discretize
from sdc_hil.core.observer import DisturbanceObserver, observer_gain

NOMINAL = JointParams(J_0=0.70e-3, I_m=1.0e-3, K_m=38.5, N_m=1.0)
TS = 1e-3
METHODS = pytest.mark.parametrize("method", list(Discretization))
POLES = pytest.mark.parametrize("pole", [-50.0, -100.0, -200.0])


def model(method: Discretization, ts: float = TS) -> DiscreteModel:
    return discretize(NOMINAL, ts, method)


def simulate_nominal(
    m: DiscreteModel, d: np.ndarray, steps: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """x(t+1) = A x + B u + Bd d with arbitrary bounded inputs; returns x(0..steps-1), u."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-2.0, 2.0, steps)
    x = np.zeros((steps, 4))
    x[0] = rng.normal(0.0, [0.1, 1.0, 0.1, 1.0])
    for t in range(steps - 1):
        x[t + 1] = m.A @ x[t] + m.B * u[t] + m.Bd @ d
    return x, u


def run_observer(obs: DisturbanceObserver, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    d_hat = np.zeros((len(u), 2))
    for t in range(len(u)):
        d_hat[t] = obs.estimate(x[t])
        obs.advance(x[t], d_hat[t], float(u[t]))
    return d_hat


@METHODS
@POLES
def test_error_dynamics_eigenvalues_are_exp_p_ts(method: Discretization, pole: float) -> None:
    m = model(method)
    L = observer_gain(m, pole)
    assert L.shape == (2, 4)
    E = np.eye(2) - L @ m.Bd  # e(t+1) = (I - L Bd) e(t), docs/controller.md item 4
    lam = math.exp(pole * TS)
    assert_allclose(np.linalg.eigvals(E), [lam, lam], rtol=0.0, atol=1e-12)
    obs = DisturbanceObserver(m, pole)
    assert_allclose(obs.eigenvalue, lam, rtol=1e-15)


@pytest.mark.parametrize("pole", [0.0, 1.0])
def test_unstable_pole_is_rejected(pole: float) -> None:
    with pytest.raises(ValueError, match="pole"):
        observer_gain(model(Discretization.ZOH), pole)


@METHODS
@POLES
@pytest.mark.parametrize("d", [(40.0, -25.0), (-300.0, 120.0)])
def test_estimate_converges_to_a_constant_disturbance(
    method: Discretization, pole: float, d: tuple[float, float]
) -> None:
    m = model(method)
    d_true = np.array(d)
    # Euler's model grows ~5 %/step (docs/controller.md, item 1): 150 steps keep |x| moderate.
    steps = 150
    x, u = simulate_nominal(m, d_true, steps, seed=3)
    obs = DisturbanceObserver(m, pole)
    d_hat = run_observer(obs, x, u)

    lam = obs.eigenvalue
    err = np.linalg.norm(d_hat - d_true, axis=1)
    assert_allclose(d_hat[0], 0.0, atol=1e-12)  # starts from d_hat = 0
    e0 = err[0]
    # Rounding floor: d_hat = z + L x cancels terms of size |L| |x|.
    floor = 1e-13 * np.linalg.norm(obs.L, 2) * np.abs(x).max()
    bound = lam ** np.arange(steps) * e0 * (1.0 + 1e-9) + floor
    assert np.all(err <= bound), np.max(err - bound)
    # And it actually converges (not just bounded): after 150 steps at p = -50 lam^150 = 5e-4.
    assert err[-1] <= 1e-3 * e0


@METHODS
def test_estimate_is_exact_after_convergence_with_varying_input(method: Discretization) -> None:
    """The DOB does not confuse the input with a disturbance: u enters through B exactly."""
    m = model(method)
    d_true = np.array([15.0, -8.0])
    x, u = simulate_nominal(m, d_true, 150, seed=11)
    d_hat = run_observer(DisturbanceObserver(m, -200.0), x, 5.0 * np.sign(u))
    # Feeding a wrong input record must spoil the estimate, or the check above proves nothing.
    assert np.linalg.norm(d_hat[-1] - d_true) > 1.0
    d_hat = run_observer(DisturbanceObserver(m, -200.0), x, u)
    assert_allclose(d_hat[-1], d_true, rtol=1e-8, atol=1e-8)


def literal_eq20(
    m: DiscreteModel, L: np.ndarray, x: np.ndarray, u: np.ndarray, z0: np.ndarray
) -> np.ndarray:
    """Eq. (20) as printed: z(t+1) = (I - L Bd)[z(t) + L x(t)] - L[A x(t) + B u(t)]."""
    I2 = np.eye(2)
    z = z0.copy()
    out = np.zeros((len(u), 2))
    for t in range(len(u)):
        out[t] = z + L @ x[t]
        z = (I2 - L @ m.Bd) @ (z + L @ x[t]) - L @ (m.A @ x[t] + m.B * u[t])
    return out


@METHODS
@POLES
def test_implementation_is_literal_eq20(method: Discretization, pole: float) -> None:
    m = model(method)
    rng = np.random.default_rng(7)
    # Any state sequence, not only the model's: (20) is a filter on (x, u).
    steps = 200
    x = rng.normal(0.0, [0.2, 5.0, 0.2, 5.0], (steps, 4))
    u = rng.uniform(-12.0, 12.0, steps)
    obs = DisturbanceObserver(m, pole)
    got = run_observer(obs, x, u)
    # The class starts from d_hat(0) = 0, i.e. z(0) = -L x(0).
    want = literal_eq20(m, obs.L, x, u, -obs.L @ x[0])
    scale = np.abs(want).max()
    assert_allclose(got, want, rtol=0.0, atol=1e-9 * max(1.0, scale))


def test_reset_restarts_from_zero() -> None:
    m = model(Discretization.ZOH)
    x, u = simulate_nominal(m, np.array([50.0, 10.0]), 50, seed=5)
    obs = DisturbanceObserver(m, -100.0)
    first = run_observer(obs, x, u)
    assert np.abs(first[-1]).max() > 1.0
    obs.reset()
    again = run_observer(obs, x, u)
    assert_allclose(again, first, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("delay", [0.0, 2e-3])
def test_the_link_channel_can_have_its_own_pole(delay: float) -> None:
    """pole_link places the d2 eigenvalue apart from d1's; left out, the gain is the paper's."""
    ts = 2e-3
    m = discretize(NOMINAL, ts, Discretization.ZOH, delay)
    E = np.eye(2) - observer_gain(m, -100.0, -300.0) @ m.Bd
    assert_allclose(E, np.diag([math.exp(-100.0 * ts), math.exp(-300.0 * ts)]), atol=1e-12)
    assert np.array_equal(observer_gain(m, -100.0, None), observer_gain(m, -100.0))
    assert np.array_equal(observer_gain(m, -100.0), observer_gain(m, -100.0, -100.0))
    obs = DisturbanceObserver(m, -100.0, -300.0)
    assert_allclose(obs.eigenvalues, np.diag(E), rtol=1e-12)
    with pytest.raises(ValueError, match="negative"):
        observer_gain(m, -100.0, 0.0)


def test_each_channel_converges_at_its_own_rate() -> None:
    m = model(Discretization.ZOH)
    d_true = np.array([40.0, -300.0])
    x, u = simulate_nominal(m, d_true, 60, seed=5)
    obs = DisturbanceObserver(m, -100.0, -400.0)
    err = run_observer(obs, x, u) - d_true
    t = np.arange(60)
    assert_allclose(err, -d_true * obs.eigenvalues**t[:, None], rtol=1e-6, atol=1e-6)
