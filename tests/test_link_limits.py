"""Link-side limits (limits.output link | both): the fourth-order rows on the link angle are
affine in the stacked inputs and equal the barrier chain of a simulated prediction, with and
without an input delay; a row no decision moves is left out; the bounded angle is the one the
metrics report."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from sdc_hil.core.cbf import LINK_ORDER, chain_coefficients
from sdc_hil.core.model import discretize
from sdc_hil.core.mpc import MpcController, cbf_rows
from sdc_hil.core.registry import make_controller
from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.limits import LimitOutput, Limits
from sdc_hil.schema.nominal import JointParams

NOMINAL = JointParams(J_0=0.70e-3, I_m=1.0e-3, K_m=38.5, N_m=1.0)
TS = 1e-3
DELAYS = pytest.mark.parametrize("delay", [0.0, 0.4e-3, 1e-3])


def simulate_q(m, x0, U, d):  # type: ignore[no-untyped-def]
    x, qs = x0.copy(), [x0[2]]
    for u in U:
        x = m.A @ x + m.B * u + m.Bd @ d
        qs.append(x[2])
    return np.array(qs)


@DELAYS
def test_link_rows_are_affine_and_the_chain_of_a_simulated_prediction(delay: float) -> None:
    m = discretize(NOMINAL, TS, "zoh", delay)
    s = ControllerSettings()
    rows = cbf_rows(m, s, LimitOutput.LINK, m.C)
    N, lo, hi = s.horizon, -0.5, 0.5
    g = 1.0 - math.exp(-s.link_rate * TS)
    a = chain_coefficients([g] * LINK_ORDER) * (s.gamma1 * s.gamma2 / g**LINK_ORDER)
    assert a.sum() == pytest.approx(s.gamma1 * s.gamma2, rel=1e-12)
    rng = np.random.default_rng(3)
    base = rows.base(lo, hi, np.zeros(rows.margin_gain.shape[0]))
    n_up = rows.rows // 2
    for _ in range(5):
        x0 = rng.normal(0.0, [0.2, 3.0, 0.2, 3.0, 5.0][: m.n])
        d = rng.normal(0.0, 100.0, 2)
        U = rng.uniform(-12.0, 12.0, N)
        q = simulate_q(m, x0, U, d)
        h_up, h_lo = hi - q, q - lo
        # The chain psi_4(k) >= 0 for every k that a decision moves, in the stacked form
        # G_u U <= base + Hx x0 + Hd d: the slack of each row is rhs - lhs = psi_4(k).
        psi_up = np.array([a @ h_up[k : k + LINK_ORDER + 1] for k in range(N - LINK_ORDER + 1)])
        psi_lo = np.array([a @ h_lo[k : k + LINK_ORDER + 1] for k in range(N - LINK_ORDER + 1)])
        rhs = base + rows.Hx @ x0 + rows.Hd @ d - rows.Gu @ U
        kept = slice(psi_up.size - n_up, None)  # the first rows are dropped only if fixed
        assert_allclose(rhs[:n_up], psi_up[kept], rtol=1e-9, atol=1e-9)
        assert_allclose(rhs[n_up:], psi_lo[kept], rtol=1e-9, atol=1e-9)
    # Affine: the rows' left side is linear in U (superposition, nothing hidden in U).
    U1, U2 = rng.uniform(-12, 12, (2, N))
    assert_allclose(rows.Gu @ (U1 + 2 * U2), rows.Gu @ U1 + 2 * rows.Gu @ U2, rtol=1e-12)
    # Every row kept is one a decision moves.
    assert np.all(np.abs(rows.Gu).max(axis=1) > 0)


def test_a_row_no_decision_moves_is_left_out() -> None:
    """On a synchronous drive (delay = ts) u_0 first moves q(2), so psi_4(k) rows all still
    involve a decision; a horizon just long enough keeps only rows with a nonzero gain."""
    m = discretize(NOMINAL, TS, "zoh", TS)
    s = ControllerSettings(horizon=LINK_ORDER + 1)
    rows = cbf_rows(m, s, LimitOutput.LINK, m.C)
    assert rows.rows >= 2
    assert np.all(np.abs(rows.Gu).max(axis=1) > 1e-14)


def test_both_stacks_the_motor_and_the_link_rows() -> None:
    m = discretize(NOMINAL, TS, "zoh")
    s = ControllerSettings()
    motor = cbf_rows(m, s, LimitOutput.MOTOR, m.C)
    link = cbf_rows(m, s, LimitOutput.LINK, m.C)
    both = cbf_rows(m, s, LimitOutput.BOTH, m.C)
    assert both.rows == motor.rows + link.rows
    assert both.margin_gain.shape[0] == 2 * (s.horizon + 1)


def test_a_horizon_too_short_for_the_link_barrier_is_refused() -> None:
    m = discretize(NOMINAL, TS, "zoh")
    with pytest.raises(ValueError, match="too short"):
        cbf_rows(m, ControllerSettings(horizon=4), LimitOutput.LINK, m.C)


@pytest.mark.parametrize("output", list(LimitOutput))
def test_the_controller_tracks_the_link_unless_the_motor_alone_is_bounded(
        output: LimitOutput) -> None:
    m = discretize(NOMINAL, TS, "zoh")
    c = make_controller("sdc_mpc", m, ControllerSettings(),
                        Limits(-0.5, 0.5, output=output))
    assert isinstance(c, MpcController)
    expected = m.C if output is LimitOutput.MOTOR else np.array([0.0, 0.0, 1.0, 0.0])
    assert np.array_equal(c.model.C, expected)
    assert math.isfinite(c.step(np.array([0.1, 0.0, 0.1, 0.0]), 0.6))


def test_link_rows_hold_the_nominal_link_inside_the_limit() -> None:
    """Nominal model, no mismatch: a reference beyond the limit; the link stays inside."""
    m = discretize(NOMINAL, TS, "zoh")
    c = make_controller("sdc_mpc", m, ControllerSettings(),
                        Limits(-0.5, 0.5, output=LimitOutput.LINK))
    x, q_max = np.zeros(4), 0.0
    for k in range(1500):
        ref = 0.6 * min(1.0, k / 300)
        u = c.step(x, ref)
        x = m.A @ x + m.B * u
        q_max = max(q_max, x[2])
    assert q_max <= 0.5 + 1e-4
    assert x[2] > 0.49  # and it rides the limit rather than staying away


def test_a_load_rise_ramps_the_torque() -> None:
    from sdc_hil.schema.load import LoadKind, LoadProfile

    p = LoadProfile(kind=LoadKind.STEP, time=1.0, magnitude=6.0, rise_time=0.1)
    assert [p.torque(t) for t in (0.99, 1.0, 1.05, 1.1, 2.0)] == pytest.approx(
        [0.0, 0.0, 3.0, 6.0, 6.0])
    assert LoadProfile(kind=LoadKind.STEP, time=1.0, magnitude=6.0).torque(1.0) == 6.0


@pytest.mark.parametrize("name", ["link_hold_upper", "link_hold_lower"])
def test_riding_a_link_limit_under_load_holds_it_without_chatter(name: str) -> None:
    """The emulated rig with the model mismatch and encoder noise: the load pushes the link
    into the limit it holds; the link stays within 1 mrad and the torque never jumps from
    one bound to the other between cycles."""
    from dataclasses import replace

    from sdc_hil.experiments.metrics import compute
    from sdc_hil.experiments.runner import run
    from sdc_hil.schema.scenario import find_scenario

    s = replace(find_scenario(name), trials=1)
    tr = run(s, "sdc_mpc", s.seed)
    m = compute(s, tr)
    assert m["link_violation"] <= 1e-3
    span = s.limits.torque_max - s.limits.torque_min
    assert int(np.sum(np.abs(np.diff(tr.u)) > 0.9 * span)) == 0


@pytest.mark.parametrize("target", [0.5, -0.5])
def test_a_fast_jog_to_a_link_limit_with_missed_feedback_does_not_chatter(target: float) -> None:
    """The operator's case: a jog at the maximum jog speed (1 rad/s) that ends at the soft
    limit, the link bounded, with three feedbacks in a row missed as it arrives (and every
    50th cycle besides), each replaced by the loop's stand-in (runtime.loop.predict). The link
    stays within 1 mrad and the torque never flips from bound to bound."""
    from sdc_hil.experiments.runner import drive_plant, encoders_of, plant_of
    from sdc_hil.runtime.loop import predict
    from sdc_hil.schema.scenario import find_scenario

    s = find_scenario("link_hold_upper")
    plant, enc = plant_of(s), encoders_of(s, s.seed)
    ctrl = make_controller("sdc_mpc", discretize(s.nominal, s.ts, s.discretization),
                           s.controller, s.limits)
    arrive = int(round(abs(target) / 1.0 / s.ts))  # the jog reaches the limit here
    missed = {arrive - 1, arrive, arrive + 1} | set(range(25, 1500, 50))
    x_last, u_last, held, q_peak, flips = None, 0.0, 0.0, 0.0, 0
    for k in range(1500):
        ref = math.copysign(min(abs(target), k * s.ts * 1.0), target)
        if k in missed:
            x = predict(ctrl, x_last, u_last)
        else:
            x = np.asarray(enc.measure(plant.state))
        u = ctrl.step(x, ref)
        flips += abs(u - u_last) > 0.9 * (s.limits.torque_max - s.limits.torque_min)
        x_last, u_last = x, u
        held = drive_plant(plant, s, u, k * s.ts, held)
        q_peak = max(q_peak, abs(plant.state[2]))
    assert q_peak <= 0.5 + 1e-3
    assert flips == 0
