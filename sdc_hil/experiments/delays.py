"""Beyond the paper: the controllers on a plant whose torque acts after a delay.

The paper's prediction applies u(k) from the sampling instant on; a real drive applies it
later. Each row runs a scenario with its drive set to apply the torque a fraction of the period
after the sample (on receipt, lockstep, deterministic) or at the next SYNC (synchronous, one
period), once with the controllers predicting without delay (unaware, `input_delay_s: 0`) and
once with the delay their model implies (aware).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TextIO

from sdc_hil.core.registry import SHORT
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.scenario import Scenario

from .experiment import as_json, fmt, print_table, run_experiment

SCENARIOS = ("table2_group1", "table1_limit_0.50")
CONTROLLERS = ("sdc_mpc", "mpc_dob", "lqr_cbf")
FRACTIONS = (0.0, 0.3, 0.5, 0.7, 1.0)  # of the period, on receipt


@dataclass(frozen=True)
class DelayRow:
    label: str
    drive: DriveTiming


def rows(ts: float) -> list[DelayRow]:
    out = [DelayRow(f"on receipt, {f:.1f} Ts", DriveTiming(Application.ON_RECEIPT, f * ts))
           for f in FRACTIONS]
    out.append(DelayRow("synchronous", DriveTiming(Application.SYNCHRONOUS)))
    return out


def delayed(s: Scenario, drive: DriveTiming, aware: bool) -> Scenario:
    """The scenario on that drive; unaware controllers predict with no delay."""
    return replace(s, drive=drive, controller=replace(
        s.controller, input_delay_s=None if aware else 0.0))


def delay_table(s: Scenario, out: TextIO) -> dict[str, object]:
    """Max violation (mrad) and RMSE (rad), unaware / aware, for each controller and drive."""
    out.write(f"-- {s.name}: cells unaware / aware --\n")
    out.write(f"{'':<20}" + "".join(f"{SHORT[c]:^38}" for c in CONTROLLERS) + "\n")
    out.write(f"{'drive':<20}" + f"{'viol mrad':>16}{'RMSE rad':>22}" * len(CONTROLLERS) + "\n")
    report: dict[str, object] = {}
    for row in rows(s.ts):
        cells, entry = [], {}
        results = {aware: {r.name: r.summary for r in run_experiment(
            delayed(s, row.drive, aware), CONTROLLERS)} for aware in (False, True)}
        for c in CONTROLLERS:
            un, aw = results[False][c], results[True][c]
            viol = f"{fmt(un['max_violation'], 1e3)} / {fmt(aw['max_violation'], 1e3)}"
            cells.append(f"{viol:>16}{fmt(un['rmse']) + ' / ' + fmt(aw['rmse']):>22}")
            entry[c] = {"unaware": un, "aware": aw}
        report[row.label] = entry
        out.write(f"{row.label:<20}" + "".join(cells) + "\n")
    return report


def on_synchronous_drive(s: Scenario, controllers: tuple[str, ...],
                         out: TextIO) -> dict[str, object]:
    """The scenario's table with its drive synchronous (one period of delay), every controller
    predicting with that delay."""
    sync = delayed(s, DriveTiming(Application.SYNCHRONOUS), aware=True)
    results = run_experiment(sync, controllers)
    print_table(sync, results, out)
    return as_json(sync, results)
