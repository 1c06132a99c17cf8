"""The nominal model against hand-built references: eq. (16), exact ZOH, the target (42)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from sdc_hil.core.model import Discretization, JointParams, continuous, discretize, steady_state_map

# The paper's rig (J_m = 0.54e-3 is the truth; the controller's nominal J_0 differs on purpose).
J_0, I_M, K_M = 0.70e-3, 1.0e-3, 38.5

SAMPLE_TIMES = pytest.mark.parametrize("ts", [1e-4, 1e-3, 5e-3])
GEAR_RATIOS = pytest.mark.parametrize("N", [1.0, 6.0])
METHODS = pytest.mark.parametrize("method", list(Discretization))


def params(N: float) -> JointParams:
    return JointParams(J_0=J_0, I_m=I_M, K_m=K_M, N_m=N)


def hand_continuous(N: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A_c, B_c, B_dc of eq. (15), typed in from the paper with the nominal J_0 (eq. (13))."""
    J, I, K = J_0, I_M, K_M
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
    return Ac, Bc, Bdc


# --- forward Euler, eq. (16) ------------------------------------------------------------------


@SAMPLE_TIMES
@GEAR_RATIOS
def test_euler_matrices_are_eq16_entry_by_entry(ts: float, N: float) -> None:
    # Eq. (16) prints J_m; the controller's model must use the nominal J_0.
    J, I, K = J_0, I_M, K_M
    A = np.array(
        [
            [1.0, ts, 0.0, 0.0],
            [-K * ts / (J * N**2), 1.0, K * ts / (J * N), 0.0],
            [0.0, 0.0, 1.0, ts],
            [K * ts / (I * N), 0.0, -K * ts / I, 1.0],
        ]
    )
    B = np.array([0.0, ts / J, 0.0, 0.0])
    Bd = np.array([[0.0, 0.0], [ts, 0.0], [0.0, 0.0], [0.0, ts]])
    C = np.array([1.0 / N, 0.0, 0.0, 0.0])  # gear-output angle; [1 0 0 0] for N_m = 1

    m = discretize(params(N), ts, Discretization.EULER)
    assert m.method is Discretization.EULER
    assert m.ts == ts
    assert_allclose(m.A, A, rtol=1e-14, atol=0.0)
    assert_allclose(m.B, B, rtol=1e-14, atol=0.0)
    assert_allclose(m.Bd, Bd, rtol=1e-14, atol=0.0)
    assert_allclose(m.C, C, rtol=1e-14, atol=0.0)


@GEAR_RATIOS
def test_continuous_matrices_are_eq15(N: float) -> None:
    Ac, Bc, Bdc = hand_continuous(N)
    cm = continuous(params(N))
    assert_allclose(cm.Ac, Ac, rtol=1e-14, atol=0.0)
    assert_allclose(cm.Bc, Bc, rtol=1e-14, atol=0.0)
    assert_allclose(cm.Bdc, Bdc, rtol=1e-14, atol=0.0)
    assert_allclose(cm.C, [1.0 / N, 0.0, 0.0, 0.0], rtol=1e-14, atol=0.0)


# --- exact zero-order hold ---------------------------------------------------------------------


def zoh_integral(Ac: np.ndarray, inputs: np.ndarray, ts: float, nodes: int = 40) -> np.ndarray:
    """int_0^ts expm(Ac s) ds @ inputs by Gauss-Legendre quadrature (independent of Van Loan).

    The integrand is entire and |omega ts| <= 1.7 here, so 40 nodes reach machine precision.
    """
    xs, ws = np.polynomial.legendre.leggauss(nodes)
    s = 0.5 * ts * (xs + 1.0)
    total = sum(w * scipy.linalg.expm(Ac * si) for si, w in zip(s, ws, strict=True))
    return 0.5 * ts * total @ inputs


@SAMPLE_TIMES
@GEAR_RATIOS
def test_zoh_matches_matrix_exponential_and_quadrature(ts: float, N: float) -> None:
    Ac, Bc, Bdc = hand_continuous(N)
    m = discretize(params(N), ts, Discretization.ZOH)
    assert m.method is Discretization.ZOH
    assert_allclose(m.A, scipy.linalg.expm(Ac * ts), rtol=1e-12, atol=1e-13)
    B_ref = zoh_integral(Ac, Bc[:, None], ts).ravel()
    Bd_ref = zoh_integral(Ac, Bdc, ts)
    # Entries span ts^2/(2 J) .. ts, so the absolute floor scales with the smallest of them.
    assert_allclose(m.B, B_ref, rtol=1e-10, atol=1e-12 * np.abs(B_ref).max())
    assert_allclose(m.Bd, Bd_ref, rtol=1e-10, atol=1e-12 * np.abs(Bd_ref).max())
    assert_allclose(m.C, [1.0 / N, 0.0, 0.0, 0.0], rtol=1e-14, atol=0.0)


@SAMPLE_TIMES
def test_zoh_input_is_the_constant_input_response(ts: float) -> None:
    """Second, physical check: the response to a held input from rest, by a 5x5 expm of Ac."""
    Ac, Bc, _ = hand_continuous(1.0)
    M = np.zeros((5, 5))
    M[:4, :4] = Ac
    M[:4, 4] = Bc
    x_ref = scipy.linalg.expm(M * ts)[:4, 4]  # x(ts) for u = 1 from x(0) = 0
    m = discretize(params(1.0), ts, Discretization.ZOH)
    assert_allclose(m.B, x_ref, rtol=1e-12, atol=0.0)


# --- eigenvalues ---------------------------------------------------------------------------------


def split_modes(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues of A as (rigid-body pair near 1, flexible pair), the pair farthest from 1."""
    ev = np.linalg.eigvals(A)
    order = np.argsort(np.abs(ev - 1.0))
    return ev[order[:2]], ev[order[2:]]


@SAMPLE_TIMES
@GEAR_RATIOS
def test_euler_is_unstable_and_zoh_is_neutral(ts: float, N: float) -> None:
    p = params(N)
    omega = p.mode_frequency
    assert_allclose(omega, math.sqrt(K_M / (J_0 * N**2) + K_M / I_M), rtol=1e-14)
    growth = math.sqrt(1.0 + (omega * ts) ** 2)  # about 1.046 per step at 1 ms

    A_e = discretize(p, ts, "euler").A
    rigid, flexible = split_modes(A_e)
    # The flexible pair 1 +- i omega ts is simple and computed to rounding.
    assert_allclose(np.abs(flexible), growth, rtol=1e-12)
    assert growth > 1.0 + 1e-4
    # The rigid-body pair is a Jordan block at 1: eig only resolves it to ~sqrt(eps) (2e-9 seen),
    # so check it through the determinant, which is exact: det(I + Ac ts) = 1 + omega^2 ts^2.
    assert_allclose(np.abs(rigid), 1.0, rtol=0.0, atol=1e-8)
    assert_allclose(np.linalg.det(A_e), growth**2, rtol=1e-12)

    A_z = discretize(p, ts, "zoh").A
    rigid, flexible = split_modes(A_z)
    assert_allclose(np.abs(flexible), 1.0, rtol=0.0, atol=1e-9)
    assert_allclose(np.angle(flexible[np.imag(flexible) > 0]), omega * ts, rtol=1e-12)
    assert_allclose(np.abs(rigid), 1.0, rtol=0.0, atol=1e-8)
    # det expm(Ac ts) = exp(trace(Ac) ts) = 1: neutral to rounding.
    assert_allclose(np.linalg.det(A_z), 1.0, rtol=0.0, atol=1e-12)


# --- steady-state target (42) ------------------------------------------------------------------


@METHODS
@GEAR_RATIOS
@pytest.mark.parametrize("ts", [1e-3, 5e-3])
def test_steady_state_map_solves_eq42(method: Discretization, N: float, ts: float) -> None:
    m = discretize(params(N), ts, method)
    T = steady_state_map(m)
    rng = np.random.default_rng(42)
    for _ in range(20):
        d_hat = rng.normal(0.0, 200.0, 2)  # rad/s^2
        y_r = rng.uniform(-1.0, 1.0)
        sol = T @ np.concatenate([-m.Bd @ d_hat, [y_r]])
        x_bar, u_bar = sol[:4], sol[4]
        residual = (m.A - np.eye(4)) @ x_bar + m.B * u_bar + m.Bd @ d_hat
        assert_allclose(residual, 0.0, rtol=0.0, atol=1e-9)
        assert_allclose(m.C @ x_bar, y_r, rtol=0.0, atol=1e-9)
        # And it is an equilibrium: one more step of the model does not move it.
        assert_allclose(m.A @ x_bar + m.B * u_bar + m.Bd @ d_hat, x_bar, rtol=0.0, atol=1e-9)


def test_steady_state_torque_balances_the_load() -> None:
    """Physics check of (42): at rest the torque cancels d1 and the reflected d2 exactly."""
    m = discretize(params(1.0), 1e-3, "zoh")
    d = np.array([30.0, -50.0])  # rad/s^2 on the motor and link channels
    sol = steady_state_map(m) @ np.concatenate([-m.Bd @ d, [0.1]])
    # Equilibrium of (13): J_0 d1 + I_m d2 + u = 0 (sum of the two torque balances, N_m = 1).
    assert_allclose(sol[4], -(J_0 * d[0] + I_M * d[1]), rtol=1e-9)
    assert_allclose(sol[[1, 3]], 0.0, atol=1e-9)


# --- bad parameters ----------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["J_0", "I_m", "K_m", "N_m"])
@pytest.mark.parametrize("value", [0.0, -1e-3, math.nan])
def test_non_positive_parameters_raise(field: str, value: float) -> None:
    kwargs = {"J_0": J_0, "I_m": I_M, "K_m": K_M, "N_m": 1.0, field: value}
    with pytest.raises(ValueError, match=field):
        JointParams(**kwargs)


@pytest.mark.parametrize("ts", [0.0, -1e-3, math.nan])
def test_non_positive_sample_time_raises(ts: float) -> None:
    with pytest.raises(ValueError, match="sample time"):
        discretize(params(1.0), ts, "zoh")


def test_unknown_discretization_raises() -> None:
    with pytest.raises(ValueError):
        discretize(params(1.0), 1e-3, "rk4")
