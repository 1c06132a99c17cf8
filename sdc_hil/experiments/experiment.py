"""`sdc-hil experiment`: run a scenario's controllers over its trials and tabulate the metrics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TextIO

from sdc_hil.core.registry import SHORT
from sdc_hil.schema.scenario import Scenario
from sdc_hil.tables import Column, Table

from .metrics import summarize
from .runner import Trace, run


@dataclass(frozen=True)
class ControllerResult:
    name: str
    summary: dict[str, object]
    traces: list[Trace]


def run_experiment(
    s: Scenario, controllers: tuple[str, ...] | None = None
) -> list[ControllerResult]:
    names = controllers or s.controllers
    results = []
    for name in names:
        traces = [run(s, name, s.seed + i) for i in range(s.trials)]
        results.append(ControllerResult(name, summarize(s, traces), traces))
    return results


def as_json(s: Scenario, results: list[ControllerResult]) -> dict[str, object]:
    return {
        "scenario": s.name,
        "description": s.description,
        "trials": s.trials,
        "discretization": s.discretization.value,
        "controllers": {r.name: r.summary for r in results},
    }


COLUMNS = (
    ("rmse", "RMSE", "rad", 1), ("mae", "MAE", "rad", 1), ("iae", "IAE", "rad s", 1),
    ("mvf", "MVF", "rad/s", 1), ("mad", "MAD", "rad", 1), ("msf", "MSF", "rad/s", 1),
    ("settling_time", "ST", "s", 1), ("max_violation", "viol", "mrad", 1e3),
    ("steady_state_error", "SSE", "mrad", 1e3), ("solver_failures", "fail", "", 1),
    ("slack_steps", "slack", "", 1),
)


def fmt(value: object, scale: float = 1.0, never: str = "-") -> str:
    if value is None:
        return never
    if isinstance(value, int):
        return str(value)
    v = float(value) * scale  # type: ignore[arg-type]
    return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.3e}"


def print_table(s: Scenario, results: list[ControllerResult], out: TextIO) -> None:
    disturbed = any(r.summary.get("mad") is not None for r in results)
    cols = [c for c in COLUMNS if disturbed or c[0] not in ("mad", "msf", "settling_time")]
    out.write(f"{s.name}: {s.description} ({s.trials} trials, {s.discretization.value})\n")
    titles = (label + (" " + unit if unit else "") for _, label, unit, _ in cols)
    table = Table((Column("controller", 20, "<"), *(Column(t, 13) for t in titles),
                   Column("step p50/p99 us", 18)))
    table.write(out, ([SHORT.get(r.name, r.name),
                       *(fmt(r.summary[key], scale, "never" if key == "settling_time" else "-")
                         for key, _, _, scale in cols),
                       _step_times(r.summary)] for r in results))
    if disturbed:
        out.write("ST 'never': the error did not stay within the settling band to the end.\n")


def _step_times(summary: dict[str, object]) -> str:
    st = summary["step_time_us"]
    assert isinstance(st, dict)
    return f"{st['p50']:>9.0f}/{st['p99']:<8.0f}"
