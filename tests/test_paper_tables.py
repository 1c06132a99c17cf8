"""Acceptance: SDC-MPC against the paper's baselines on the Table 1 and Table 2 scenarios.

Whole closed-loop runs over the scenario files as shipped (3 trials each), so these are slow.
"""

from __future__ import annotations

import math

import pytest

from sdc_hil.experiments.experiment import run_experiment
from sdc_hil.experiments.reproduce import INFEASIBLE, TABLE1, TABLE2, load_named

pytestmark = pytest.mark.slow
MAX_VIOLATION = 1e-3  # rad: the acceptance bound for SDC-MPC


def _results(name: str) -> dict[str, dict]:
    s = load_named(name, trials=None)
    return {r.name: r.summary for r in run_experiment(s, ("sdc_mpc", "mpc", "lqr_cbf"))}


def _inf(v: object) -> float:
    return math.inf if v is None else float(v)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", TABLE1)
def test_table1_sdc_mpc_wins_tracking_and_holds_limit(name: str) -> None:
    m = _results(name)
    sdc = m["sdc_mpc"]
    for base in ("mpc", "lqr_cbf"):
        for key in ("rmse", "mae", "iae"):
            assert sdc[key] < m[base][key], f"{name}: {key} sdc {sdc[key]} vs {base} {m[base][key]}"
    assert sdc["max_violation"] <= MAX_VIOLATION
    assert sdc["solver_failures"] == 0
    # The limit is there for a reason: MPC without a CBF runs through it at every peak.
    assert m["mpc"]["max_violation"] > 0.03


@pytest.mark.parametrize("name", TABLE2)
def test_table2_sdc_mpc_rejects_the_load_step(name: str) -> None:
    m = _results(name)
    sdc = m["sdc_mpc"]
    for base in ("mpc", "lqr_cbf"):
        assert sdc["mad"] < m[base]["mad"]
        assert _inf(sdc["settling_time"]) < _inf(m[base]["settling_time"])
    assert sdc["settling_time"] is not None
    assert sdc["max_violation"] <= MAX_VIOLATION
    assert sdc["steady_state_error"] < 1e-4  # offset-free under the 6.66 N m load
    assert m["mpc"]["steady_state_error"] > 5e-3  # and the baselines are not


def test_soft_cbf_stays_feasible_where_hard_cbf_fails() -> None:
    s = load_named(INFEASIBLE, trials=None)
    m = {r.name: r.summary for r in run_experiment(s, ("sdc_mpc", "sdc_mpc_hard"))}
    assert m["sdc_mpc"]["solver_failures"] == 0
    assert m["sdc_mpc"]["slack_steps"] > 0
    assert m["sdc_mpc_hard"]["solver_failures"] > 0
