"""The emulated rig against analytic references: exact linear solution, energy, steady states."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from firmware_sim.plant import Encoders, Plant
from sdc_hil.schema.encoders import EncoderParams
from sdc_hil.schema.plant import PlantParams

J_M, I_M, K_M = 0.54e-3, 1e-3, 38.5
TS = 1e-3
GEAR_RATIOS = pytest.mark.parametrize("N", [1.0, 5.0])
# The parameters' defaults are the built-in scenarios' rig (with friction, noisy encoders); the
# analytic references here start from a rig without friction and from exact encoders.
FRICTIONLESS = {"coulomb_motor": 0.0, "viscous_motor": 0.0, "viscous_link": 0.0,
                "friction_smoothing": 1e-3}


def frictionless(N: float, **changes: Any) -> PlantParams:
    return PlantParams(J_M, I_M, K_M, N, **{**FRICTIONLESS, **changes})


def exact(**changes: Any) -> EncoderParams:
    return replace(EncoderParams.ideal(), **changes)


def continuous_model(N: float) -> tuple[np.ndarray, np.ndarray]:
    """Ac, Bc of eqs. (10)-(11) with the true parameters; input u (motor torque)."""
    Ac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-K_M / (J_M * N**2), 0.0, K_M / (J_M * N), 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [K_M / (I_M * N), 0.0, -K_M / I_M, 0.0],
        ]
    )
    Bc = np.array([0.0, 1.0 / J_M, 0.0, 0.0])
    return Ac, Bc


def exact_response(N: float, x0: np.ndarray, u: float, t: float) -> np.ndarray:
    """expm(Ac t) x0 + int_0^t expm(Ac s) ds Bc u, via the augmented matrix exponential."""
    Ac, Bc = continuous_model(N)
    M = np.zeros((5, 5))
    M[:4, :4] = Ac
    M[:4, 4] = Bc
    E = scipy.linalg.expm(M * t)
    return E[:4, :4] @ x0 + E[:4, 4] * u


def energy(x: np.ndarray, N: float) -> float:
    """T + V of eq. (2)."""
    th, thd, q, qd = x
    return 0.5 * J_M * thd**2 + 0.5 * I_M * qd**2 + 0.5 * K_M * (th / N - q) ** 2


def simulate(plant: Plant, steps: int, u: float = 0.0, load: float = 0.0) -> np.ndarray:
    out = np.empty((steps, 4))
    for k in range(steps):
        plant.step(u, load)
        out[k] = plant.state
    return out


# --- plant -------------------------------------------------------------------------------------


def rk4_error(N: float, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    x0 = np.array([0.01, 0.5, -0.02, 0.1])
    u, steps = 0.2, 200
    plant = Plant(frictionless(N, substeps=substeps), TS, x0)
    got = simulate(plant, steps, u)
    want = np.array([exact_response(N, x0, u, TS * k) for k in range(1, steps + 1)])
    return got, want


@GEAR_RATIOS
def test_frictionless_plant_matches_exact_linear_solution(N: float) -> None:
    got, want = rk4_error(N, substeps=10)
    # Each component scaled by its range: theta and q cross zero, where a pure rtol means nothing.
    scale = np.max(np.abs(want), axis=0)
    assert_allclose(got / scale, want / scale, rtol=1e-6, atol=1e-6)


@GEAR_RATIOS
def test_rk4_error_is_fourth_order(N: float) -> None:
    err10 = np.max(np.abs(np.subtract(*rk4_error(N, substeps=10))))
    err20 = np.max(np.abs(np.subtract(*rk4_error(N, substeps=20))))
    assert_allclose(err10 / err20, 16.0, rtol=0.2)


@GEAR_RATIOS
def test_energy_is_conserved_without_input_or_friction(N: float) -> None:
    x0 = np.array([0.05, 3.0, -0.01, -2.0])
    plant = Plant(frictionless(N), TS, x0)
    e0 = energy(x0, N)
    drift = [abs(energy(x, N) - e0) / e0 for x in simulate(plant, 1000)]
    assert max(drift) < 1e-6
    assert_allclose(plant.time, 1.0, rtol=1e-12)


def test_friction_only_dissipates() -> None:
    params = PlantParams(
        J_M, I_M, K_M, 2.0, coulomb_motor=0.02, viscous_motor=1e-3,
        coulomb_link=0.02, viscous_link=1e-3, friction_smoothing=1e-2,
    )  # fmt: skip
    plant = Plant(params, TS, [0.0, 4.0, 0.01, -1.0])
    e = [energy(x, 2.0) for x in simulate(plant, 1000)]
    assert np.all(np.diff(e) <= 1e-12)
    assert e[-1] < 1e-3 * e[0]


@GEAR_RATIOS
@pytest.mark.parametrize("u_offset", [0.0, 0.05])
def test_steady_state_under_load_with_viscous_damping(N: float, u_offset: float) -> None:
    # Steady motion: theta' = N q' = N v. N*(8) + (9) gives the rigid-body balance
    #   0 = N u + Gamma - (N^2 b_m + b_l) v,  and (9) alone: 0 = Gamma + tau - b_l v.
    # With u = -Gamma/N the rig is static and the spring holds the load: tau = -Gamma = N u.
    gamma, b_m, b_l = 1.5, 0.05, 0.05
    u = -gamma / N + u_offset
    params = frictionless(N, viscous_motor=b_m, viscous_link=b_l)
    plant = Plant(params, TS)
    simulate(plant, 2000, u, gamma)
    v = (N * u + gamma) / (N**2 * b_m + b_l)
    tau = b_l * v - gamma
    x = plant.state
    assert_allclose([x[1], x[3]], [N * v, v], rtol=1e-6, atol=1e-9)
    assert_allclose(plant.elastic_torque, tau, rtol=1e-6, atol=1e-9)
    if u_offset == 0.0:
        assert_allclose(plant.elastic_torque, -gamma, rtol=1e-9)
        assert_allclose(plant.elastic_torque, N * u, rtol=1e-9)


def test_coulomb_friction_stops_a_spinning_rotor() -> None:
    # Motor-side Coulomb only: N*(8) + (9) makes the spring cancel, so the momentum
    # p = N J theta' + I q' falls at exactly N F_c while theta' > 0 (tanh saturated).
    N, f_c, eps = 2.0, 0.05, 1e-2
    params = frictionless(N, coulomb_motor=f_c, friction_smoothing=eps)
    v0 = 2.0
    plant = Plant(params, TS, [0.0, N * v0, 0.0, v0])
    xs = np.vstack([plant.state, simulate(plant, 400)])
    t = TS * np.arange(len(xs))
    p = N * J_M * xs[:, 1] + I_M * xs[:, 3]
    sliding = xs[:, 1] > 20 * eps  # tanh(20) == 1 to double precision
    assert_allclose(p[sliding], p[0] - N * f_c * t[sliding], rtol=1e-9, atol=1e-12)
    both = sliding[1:] & sliding[:-1]
    assert np.all(np.diff(p)[both] < 0.0)
    t_stop = p[0] / (N * f_c)
    # After it stops, the rotor is held: the spring torque stays below F_c, so the smoothed
    # friction lets theta' creep by less than eps either way, never swing back through zero.
    held = t > t_stop + 0.01
    assert held.any()
    assert np.max(np.abs(xs[held, 1])) < eps


def test_state_is_a_copy_and_reset_restores() -> None:
    x0 = [0.1, 0.0, 0.0, 0.0]
    plant = Plant(frictionless(1.0), TS, x0)
    plant.state[0] = 99.0
    assert_allclose(plant.state, x0, rtol=0, atol=0)
    plant.step(0.3)
    assert plant.time == TS
    plant.reset()
    assert_allclose(plant.state, x0, rtol=0, atol=0)
    assert plant.time == 0.0
    plant.reset([0.0, 1.0, 0.0, 1.0])
    assert_allclose(plant.state, [0.0, 1.0, 0.0, 1.0], rtol=0, atol=0)


# --- encoders ----------------------------------------------------------------------------------


def test_quantization_step_is_one_count() -> None:
    counts = 2**12
    enc = Encoders(exact(motor_counts_per_rev=counts, link_counts_per_rev=2 * counts), TS)
    res = 2 * math.pi / counts
    assert_allclose(enc.motor_resolution, res, rtol=1e-15)
    assert_allclose(enc.link_resolution, res / 2, rtol=1e-15)
    angles = np.linspace(0.0, 10 * res, 1001)
    thetas = np.unique([enc.measure([a, 0.0, 0.0, 0.0])[0] for a in angles])
    assert_allclose(np.diff(thetas), res, rtol=1e-9)


@given(
    theta=st.floats(-100.0, 100.0, allow_nan=False),
    q=st.floats(-100.0, 100.0, allow_nan=False),
)
def test_noise_free_measurement_within_half_a_count(theta: float, q: float) -> None:
    enc = Encoders(exact(), TS)
    s = enc.sample([theta, 0.0, q, 0.0])
    assert abs(s.theta - theta) <= 0.5 * enc.motor_resolution * (1 + 1e-9)
    assert abs(s.q - q) <= 0.5 * enc.link_resolution * (1 + 1e-9)
    assert s.theta == s.motor_counts * enc.motor_resolution
    assert s.q == s.link_counts * enc.link_resolution


def noisy_sequence(seed: int | None, steps: int = 50) -> list[tuple[float, float, float, float]]:
    enc = Encoders(exact(noise_counts=2.0), TS, seed)
    return [enc.measure([1e-3 * k, 1.0, 2e-3 * k, 2.0]) for k in range(steps)]


def test_same_seed_same_sequence_different_seed_differs() -> None:
    assert noisy_sequence(7) == noisy_sequence(7)
    assert noisy_sequence(7) != noisy_sequence(8)


def test_reset_restarts_noise_and_velocity() -> None:
    enc = Encoders(exact(noise_counts=2.0), TS, seed=3)
    first = [enc.measure([1e-3 * k, 0.0, 0.0, 0.0]) for k in range(10)]
    enc.reset()
    again = [enc.measure([1e-3 * k, 0.0, 0.0, 0.0]) for k in range(10)]
    assert first == again


def test_velocity_is_the_difference_quotient() -> None:
    enc = Encoders(exact(noise_counts=1.0), TS, seed=1)
    rng = np.random.default_rng(0)
    samples = [enc.sample([*rng.normal(size=2), *rng.normal(size=2)]) for _ in range(20)]
    assert samples[0].theta_dot == 0.0 and samples[0].q_dot == 0.0
    theta = np.array([s.theta for s in samples])
    q = np.array([s.q for s in samples])
    assert_allclose([s.theta_dot for s in samples[1:]], np.diff(theta) / TS, rtol=1e-12, atol=1e-9)
    assert_allclose([s.q_dot for s in samples[1:]], np.diff(q) / TS, rtol=1e-12, atol=1e-9)


def test_velocity_filter_is_first_order() -> None:
    fc, slope = 20.0, 1.0
    enc = Encoders(exact(motor_counts_per_rev=2**22, velocity_filter_hz=fc), TS)
    v = [enc.measure([slope * TS * k, 0.0, 0.0, 0.0])[1] for k in range(200)]
    k = np.arange(200)
    # A ramp enters as a velocity step at k = 1; quantization of the difference is res/ts.
    want = slope * (1.0 - np.exp(-2 * math.pi * fc * TS * k))
    assert_allclose(v, want, rtol=0, atol=5 * enc.motor_resolution / TS)


# --- validation --------------------------------------------------------------------------------

GOOD = {"J_m": J_M, "I_m": I_M, "K_m": K_M, "N_m": 1.0}


@pytest.mark.parametrize(
    "override",
    [
        {"J_m": 0.0},
        {"I_m": -1e-3},
        {"K_m": math.nan},
        {"N_m": 0.0},
        {"coulomb_motor": -0.1},
        {"viscous_link": -1.0},
        {"friction_smoothing": 0.0},
        {"substeps": 0},
        {"substeps": 2.5},
        {"end_stops": (0.6, -0.6)},
        {"end_stops": (-math.inf, 0.6)},
        {"end_stop_stiffness": 0.0},
        {"end_stop_damping": -1.0},
    ],
)
def test_bad_plant_params_raise(override: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(override))):
        PlantParams(**{**GOOD, **override})


@pytest.mark.parametrize(
    "override",
    [
        {"motor_counts_per_rev": 0},
        {"link_counts_per_rev": 1.5},
        {"noise_counts": -1.0},
        {"velocity_filter_hz": math.inf},
    ],
)
def test_bad_encoder_params_raise(override: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(override))):
        EncoderParams(**override)


def test_bad_plant_construction_and_inputs_raise() -> None:
    params = PlantParams(**GOOD)
    with pytest.raises(ValueError, match="ts"):
        Plant(params, 0.0)
    with pytest.raises(ValueError, match="shape"):
        Plant(params, TS, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        Plant(params, TS, [0.0, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="too stiff"):
        Plant(PlantParams(**GOOD, coulomb_motor=0.1, friction_smoothing=1e-3), TS)
    with pytest.raises(ValueError, match="finite"):
        Plant(params, TS).step(math.nan)
    with pytest.raises(ValueError, match="ts"):
        Encoders(exact(), -1e-3)


# --- end stops ---------------------------------------------------------------------------------

STOPS = (-0.6, 0.6)


def _pushed(end_stops: tuple[float, float] | None, load: float, seconds: float,
            x0: tuple[float, float, float, float] = (0.55, 0.0, 0.55, 0.0)) -> np.ndarray:
    """The link angle each step with the motor unpowered and `load` N m on the link."""
    plant = Plant(frictionless(1.0, viscous_motor=1e-3, viscous_link=1e-3,
                               end_stops=end_stops), TS, x0)
    q = []
    for _ in range(int(round(seconds / TS))):
        plant.step(0.0, load)
        q.append(plant.state[2])
    return np.array(q)


def test_a_loaded_link_comes_to_rest_against_its_end_stop() -> None:
    k = frictionless(1.0).end_stop_stiffness
    q = _pushed(STOPS, 2.0, 2.0)
    assert q.max() < 0.6 + 0.02  # the impact at ~11 rad/s goes ~10 mrad in, then settles
    assert_allclose(q[-100:], 0.6 + 2.0 / k, atol=1e-4)  # resting: the stop carries the load
    free = _pushed(None, 2.0, 2.0)
    assert free[-1] > 100.0  # without the stops the same push spins it away


def test_an_end_stop_pushes_but_never_pulls() -> None:
    # Resting in the upper stop, then the load reverses: the link leaves it at once.
    q = _pushed(STOPS, -2.0, 0.05, x0=(0.6 + 2e-3, 0.0, 0.6 + 2e-3, 0.0))
    assert q[0] < 0.6 + 2e-3 and q[-1] < 0.59
    q_low = _pushed(STOPS, -2.0, 2.0, x0=(-0.55, 0.0, -0.55, 0.0))  # and the lower stop
    assert q_low.min() > -0.62 and abs(q_low[-1] + 0.6) < 3e-3


def test_end_stops_too_stiff_for_the_step_are_refused() -> None:
    with pytest.raises(ValueError, match="end stops too stiff"):
        Plant(frictionless(1.0, end_stops=STOPS, end_stop_stiffness=1e9), TS)
