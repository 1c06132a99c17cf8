"""`sdc-hil reproduce`: Tables 1-3 in the paper's layout, our figures beside the paper's,
the ablations (margin on/off, Euler vs ZOH, the Table 4 rows), the infeasible-for-hard
scenario, the plots of Figures 3-8, and beyond the paper: link-side limits, input delay.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO

from sdc_hil.core.model import Discretization
from sdc_hil.core.registry import SHORT
from sdc_hil.schema.limits import LimitOutput
from sdc_hil.schema.scenario import Scenario, load_scenario, scenario_dir
from sdc_hil.tables import Column, Table

from .delays import SCENARIOS as DELAY_SCENARIOS
from .delays import delay_table, on_synchronous_drive
from .experiment import ControllerResult, as_json, fmt, print_table, run_experiment
from .plots import plot_scenario

TABLE1 = ("table1_limit_0.50", "table1_limit_0.45")
TABLE2 = ("table2_group1", "table2_group2")
INFEASIBLE = "infeasible_load"
# Link-side limits (limits.output link), beyond the paper: riding a limit under load, and the
# link-equivalent rig at three gear ratios with the same default weights.
LINK = ("link_hold_upper", "link_hold_lower", "link_sine_load_at_peak", "link_gear1",
        "link_gear2", "link_gear50")
BASELINES = ("mpc", "lqr_cbf", "sdc_mpc")  # the paper's column order

# The paper's published figures (Tables 1-3), for the side-by-side columns.
PAPER_T1 = {"mpc": (0.055, 0.151, 0.118, 14.019), "lqr_cbf": (0.112, 0.300, 0.245, 21.177),
            "sdc_mpc": (0.019, 0.051, 0.032, 8.732)}  # RMSE, MAE, IAE, MVF (0.5 rad only)
PAPER_T2 = {"table2_group1": {"mpc": (0.165, 13.5, 0.32), "lqr_cbf": (0.300, 19.5, 0.55),
                              "sdc_mpc": (0.055, 8.5, 0.15)},
            "table2_group2": {"mpc": (0.170, 13.7, 0.33), "lqr_cbf": (0.305, 19.8, 0.56),
                              "sdc_mpc": (0.056, 8.6, 0.16)}}  # MAD, MSF, ST
PAPER_T3_N = {5: (0.035, 9.2, 3.1), 10: (0.019, 8.7, 6.7), 20: (0.018, 8.6, 14.2)}
PAPER_T3_P = {-50.0: (0.028, 5.1, 6.7), -100.0: (0.019, 8.7, 6.7), -200.0: (0.017, 15.3, 6.7)}
FIGURES = {"table1_limit_0.50": ("fig3", "fig5a"), "table1_limit_0.45": ("fig4", "fig5b"),
           "table2_group1": ("fig6", "fig8a"), "table2_group2": ("fig7", "fig8b")}
TABLE4 = ("mpc_dob", "mpc_cbf", "robust_mpc", "sdc_mpc")
# Worst-case disturbance bound of the robust-MPC row: |d1| from a 30 % inertia error at full
# torque, |d2| the 6.66 N m load step over the nominal link inertia (rad/s^2).
ROBUST_D1_MAX = 0.3 * 12.0 / 0.70e-3
ROBUST_D2_MAX = 6.66 / 1.0e-3


def load_named(name: str, trials: int | None) -> Scenario:
    s = load_scenario(scenario_dir() / f"{name}.yaml")
    return replace(s, trials=trials) if trials else s


def _pair(ours: object, paper: float | None) -> str:
    text = fmt(ours, never="never")
    return text if paper is None else f"{text} ({paper:g})"


def _summary(results: list[ControllerResult], name: str) -> dict[str, object]:
    return next(r.summary for r in results if r.name == name)


def reproduce(out: TextIO, plots: Path | None = None, trials: int | None = None) -> dict:
    """Print every table to `out` (and the figures into `plots`); returns the figures by table,
    as `sdc-hil reproduce --json` writes them."""
    out.write("== Table 1: parametric uncertainty ==\n")
    baselines = _baselines(trials, plots)
    report: dict[str, object] = {name: as_json(s, res) for name, (s, res) in baselines.items()}
    out.write("cells: ours (paper); the paper gives figures for the 0.5 rad limit only\n")
    runs = {name: res for name, (_, res) in baselines.items()}
    _table1(runs, out)
    out.write("\n== Table 2: external disturbance (6.66 N m at t = 1.6 s) ==\n")
    _table2(runs, out)
    out.write("\n== Table 3: sensitivity of SDC-MPC (table1_limit_0.50) ==\n")
    report["table3"] = _table3(trials, out)
    out.write("\n== Ablations ==\n")
    report["ablations"] = _ablations(trials, out)
    out.write("\n== Soft vs hard CBF where a hard CBF is infeasible ==\n")
    report[INFEASIBLE] = _infeasible(trials, out, plots)
    out.write("\n== Beyond the paper: link-side limits (limits.output: link) ==\n")
    report["link_limits"] = link_table(trials, out)
    out.write("\n== Beyond the paper: input delay (the torque acts d after its sample) ==\n")
    report["input_delay"] = {name: delay_table(load_named(name, trials), out)
                             for name in DELAY_SCENARIOS}
    out.write("\n== Beyond the paper: Tables 1-2 on a synchronous drive, delay-aware ==\n")
    synchronous: dict[str, object] = {}
    for name in TABLE1 + TABLE2:
        out.write("\n")
        synchronous[name] = on_synchronous_drive(load_named(name, trials), BASELINES, out)
    report["synchronous"] = synchronous
    return report


def _baselines(trials: int | None,
               plots: Path | None) -> dict[str, tuple[Scenario, list[ControllerResult]]]:
    """The paper's three methods on the Table 1 and 2 scenarios, with Figures 3-8."""
    runs = {}
    for name in TABLE1 + TABLE2:
        s = load_named(name, trials)
        res = runs[name] = s, run_experiment(s, BASELINES)
        if plots is not None:
            fig, vel = FIGURES[name]
            plot_scenario(s, res[1], plots / f"{fig}_{name}.png")
            plot_scenario(s, res[1], plots / f"{vel}_{name}_velocity.png",
                          title=f"{s.name}: velocity")
    return runs


def link_table(trials: int | None, out: TextIO) -> dict[str, object]:
    """The paper's three methods on the link scenarios, and table2_group1 with its link
    bounded (a step at the link no torque can answer in time); violations are the worst trial's."""
    table = Table((Column("method", 12, "<"), Column("RMSE rad", 10), Column("MAD rad", 10),
                   Column("viol mrad", 11), Column("link mrad", 11), Column("motor/N mrad", 14),
                   Column("slack", 7), Column("flips", 7), Column("step p99 us", 13)))
    report: dict[str, object] = {}
    scenarios = [load_named(name, trials) for name in LINK]
    t2 = load_named(TABLE2[0], trials)
    scenarios.append(replace(t2, name=f"{t2.name}@link",
                             limits=replace(t2.limits, output=LimitOutput.LINK)))
    for s in scenarios:
        out.write(f"-- {s.name}: {s.description} ({s.trials} trials) --\n")
        results = run_experiment(s, BASELINES)
        rows = []
        for r in results:
            m, st = r.summary, r.summary["step_time_us"]
            assert isinstance(st, dict)
            rows.append([SHORT[r.name], fmt(m["rmse"]), fmt(m["mad"]),
                         fmt(m["worst_max_violation"], 1e3), fmt(m["worst_link_violation"], 1e3),
                         fmt(m["worst_motor_violation"], 1e3), fmt(m["slack_steps"]),
                         fmt(m["torque_flips"]), f"{st['p99']:.0f}"])
        table.write(out, rows)
        report[s.name] = as_json(s, results)
    out.write("viol: the bounded angle's worst trial; link: q; motor/N: theta / N_m; flips: "
              "cycles whose torque jumped from bound to bound\n")
    return report


def _table1(runs: dict[str, list[ControllerResult]], out: TextIO) -> None:
    table = Table((Column("method", 12, "<"), Column("RMSE rad", 18), Column("MAE rad", 18),
                   Column("IAE rad s", 18), Column("MVF rad/s", 18), Column("viol mrad", 11)))
    for name in TABLE1:
        out.write(f"-- {name} --\n")
        rows = []
        for c in BASELINES:
            m = _summary(runs[name], c)
            paper = PAPER_T1[c] if name == TABLE1[0] else (None,) * 4
            keys = ("rmse", "mae", "iae", "mvf")
            rows.append([SHORT[c], *(_pair(m[k], p) for k, p in zip(keys, paper, strict=True)),
                         fmt(m["max_violation"], 1e3)])
        table.write(out, rows)


def _table2(runs: dict[str, list[ControllerResult]], out: TextIO) -> None:
    table = Table((Column("method", 12, "<"), Column("MAD rad", 18), Column("MSF rad/s", 18),
                   Column("ST s", 18), Column("SSE mrad", 11), Column("viol mrad", 11)))
    for name in TABLE2:
        out.write(f"-- {name}: ours (paper) --\n")
        rows = []
        for c in BASELINES:
            m = _summary(runs[name], c)
            p = PAPER_T2[name][c]
            rows.append([SHORT[c], _pair(m["mad"], p[0]), _pair(m["msf"], p[1]),
                         _pair(m["settling_time"], p[2]), fmt(m["steady_state_error"], 1e3),
                         fmt(m["max_violation"], 1e3)])
        table.write(out, rows)
        out.write("ST 'never': the error did not stay inside the settling band to the end\n")


def _table3(trials: int | None, out: TextIO) -> dict[str, object]:
    """SDC-MPC on table1_limit_0.50 over the paper's horizons and observer poles."""
    base = load_named(TABLE1[0], trials)
    settings: list[tuple[str, dict[str, Any], tuple[float, float, float]]] = [
        *((f"N = {n}", {"horizon": n}, PAPER_T3_N[n]) for n in (5, 10, 20)),
        *((f"p = {p:g}", {"pole": p}, PAPER_T3_P[p]) for p in (-50.0, -100.0, -200.0)),
    ]
    figures: dict[str, object] = {}
    rows = []
    for label, changes, pt in settings:
        s = replace(base, controller=replace(base.controller, **changes))
        m = figures[label] = run_experiment(s, ("sdc_mpc",))[0].summary
        st = m["step_time_us"]
        assert isinstance(st, dict)
        rows.append([label, _pair(m["rmse"], pt[0]), _pair(m["mvf"], pt[1]),
                     f"{st['p50']:.0f} ({pt[2]} ms)"])
    Table((Column("setting", 12, "<"), Column("RMSE rad", 18), Column("MVF rad/s", 18),
           Column("step p50 us (paper ms)", 26))).write(out, rows)
    return figures


def _ablations(trials: int | None, out: TextIO) -> dict[str, object]:
    """The Table 4 rows, SDC-MPC without the margin, and Euler against ZOH, per scenario."""
    figures: dict[str, object] = {}
    for name in TABLE1 + TABLE2:
        s = load_named(name, trials)
        s = replace(s, controller=replace(s.controller, robust_d1_max=ROBUST_D1_MAX,
                                          robust_d2_max=ROBUST_D2_MAX))
        res = run_experiment(s, TABLE4 + ("sdc_mpc_nomargin",))
        euler = replace(s, discretization=Discretization.EULER)
        res_e = [ControllerResult(r.name + "@euler", r.summary, r.traces)
                 for r in run_experiment(euler, ("sdc_mpc", "mpc"))]
        out.write("\n")
        print_table(s, res + res_e, out)
        figures[name] = as_json(s, res + res_e)
    return figures


def _infeasible(trials: int | None, out: TextIO, plots: Path | None) -> dict[str, object]:
    s = load_named(INFEASIBLE, trials)
    res = run_experiment(s, ("sdc_mpc", "sdc_mpc_hard"))
    print_table(s, res, out)
    if plots is not None:
        plot_scenario(s, res, plots / f"{INFEASIBLE}.png")
    return as_json(s, res)
