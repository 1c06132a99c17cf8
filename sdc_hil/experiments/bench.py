"""`sdc-hil bench`: time one controller step beside the bare QP solve and other QP solvers.

For each horizon N the SDC-MPC controller runs the lockstep closed loop of the Table 1
scenario (limits +-0.50 rad, reference peaking beyond them, so the CBF rows are active for
part of the run), with the true plant of firmware_sim as experiments/runner.py does. Each
`controller.step()` is timed: that is everything the loop would do per sample (observer,
vectors, PIQP update and solve, checks). The QP the controller solved at each step is
recorded (in its original units; the controller hands PIQP an exactly rescaled copy, see
mpc.solver_scaling), and the same sequence of QPs is then re-solved, each solver set up once and
only updated per step, by a bare PIQP DenseSolver set up as the controller sets up its own
(same settings and scaling), and by DAQP, OSQP and quadprog where installed.
Each solver's objective and first input are compared with PIQP's, so a fast but inaccurate
solver shows.

What a Python user would otherwise pick (do-mpc with IPOPT, cvxpy) is not installed here: their
figures are printed as references, not measured here, beside the paper's (docs/benchmark.md,
"Peer figures").
Every timing is the best of PASSES passes per step: the closed loop is deterministic (seeded
noise, deterministic solvers; checked), so each pass repeats exactly the same steps, and the
per-step minimum keeps what each step costs (its iteration count) while dropping the
preemptions and host stalls that hit a step in one pass and not another (the shared VMs take
bursts of them; docs/benchmark.md). The first pass alone, as it ran, is printed beside.
Medians of microsecond timings still vary run to run by up to 2x on the shared VMs: compare
within one run, as ratios.
"""

from __future__ import annotations

import gc
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import piqp

from sdc_hil.core.mpc import MpcController, new_solver
from sdc_hil.core.registry import scenario_controller
from sdc_hil.fileio import finite_or_null, write_json_atomic
from sdc_hil.schema.controller import ControllerSettings, Estimator
from sdc_hil.schema.scenario import Scenario, estimator, load_scenario, scenario_dir
from sdc_hil.tables import Column, Table

from .runner import drive_plant, encoders_of, plant_of

SCENARIO_FILE = "table1_limit_0.50.yaml"
CONTROLLER = "sdc_mpc"
TARGET_N = 10
TARGET_STEP_P99_US = 100.0
TARGET_RATIO = 3.0  # step p99 over bare PIQP p99
PASSES = 5  # timed passes per step; the per-step best is reported (module docstring)
PAPER_MS = {5: 3.1, 10: 6.7, 20: 14.2}  # the paper's reported time per MPC step
PEERS_SOURCE = ("docs/benchmark.md, 'Peer figures': measured once on the same VM type, "
                "not by this bench")
PEERS_N10_MS: tuple[tuple[str, float, str], ...] = (
    ("do-mpc 5.1 (CasADi + IPOPT)", 6.9, "p99 ~11 ms"),
    ("cvxpy 1.9 DPP + PIQP", 3.9, ""),
    ("cvxpy 1.9 DPP + Clarabel", 4.4, ""),
    ("cvxpy 1.9 DPP + OSQP", 4.7, "many inaccurate solves at default eps"),
)


def default_scenario() -> Path:
    """The Table 1 scenario, from the package's built-in scenarios."""
    return scenario_dir() / SCENARIO_FILE


# -- the QP sequence ---------------------------------------------------------------------------
@dataclass(frozen=True)
class QpSequence:
    """min 0.5 v'Pv + c'v  s.t.  x_l <= v <= x_u,  G v <= h_u, with c and h_u per step.

    The first `warmup` rows were solved before the timed window; solvers see them untimed so
    that warm starts begin from the same point as the controller's.
    """

    P: np.ndarray
    G: np.ndarray  # (rows, nv); rows may be 0 (no CBF)
    x_l: np.ndarray
    x_u: np.ndarray
    c: np.ndarray  # (steps, nv)
    h_u: np.ndarray  # (steps, rows)
    warmup: int
    slack: bool  # the last variable is the CBF slack
    # How the controller hands this QP to PIQP: v = var_scale * v', rows times row_scale, and
    # its solver settings (mpc.solver_scaling, mpc.new_solver); the bare PIQP run does the same.
    var_scale: np.ndarray
    row_scale: float
    settings: ControllerSettings

    @property
    def nv(self) -> int:
        return self.P.shape[0]

    @property
    def rows(self) -> int:
        return self.G.shape[0]

    @property
    def timed(self) -> int:
        return self.c.shape[0] - self.warmup

    def objective(self, v: np.ndarray) -> np.ndarray:
        """0.5 v'Pv + c'v per step, for solutions v of shape (timed, nv)."""
        c = self.c[self.warmup :]
        return 0.5 * np.einsum("ki,ij,kj->k", v, self.P, v) + np.einsum("ki,ki->k", c, v)

    def violation(self, v: np.ndarray, steps: np.ndarray) -> float:
        """Largest violation of any bound or row at the given timed steps (a boolean mask)."""
        v = v[steps]
        worst = np.maximum(self.x_l - v, v - self.x_u).max(initial=0.0)
        if self.rows:
            h_u = self.h_u[self.warmup :][steps]
            worst = max(worst, (v @ self.G.T - h_u).max(initial=0.0))
        return float(worst)


@dataclass(frozen=True)
class LoopRecord:
    step_ns: np.ndarray  # controller.step() per timed step
    solve_ns: np.ndarray  # the controller's own update + solve (info.solve_time)
    v: np.ndarray  # the controller's PIQP solution per timed step
    fallbacks: int
    slack_steps: int  # timed steps with the CBF slack active
    cbf_active: int  # timed steps where some CBF row is within 1e-6 of its bound
    qp: QpSequence


def record_loop(scenario: Scenario, warmup: int, steps: int, pace_s: float = 0.0) -> LoopRecord:
    """Lockstep closed loop; times every step and records the QP solved at it.

    With `pace_s` > 0 each step starts on a grid of that period, the thread asleep in between
    as a live loop's is (the plant still steps in lockstep): what sleeping alone costs a step.
    """
    plant, enc = plant_of(scenario), encoders_of(scenario, scenario.seed)
    ctrl = scenario_controller(scenario, CONTROLLER)
    if not isinstance(ctrl, MpcController):  # pragma: no cover - CONTROLLER is an MPC
        raise TypeError(f"{CONTROLLER} is not an MpcController")
    fixed = ctrl.snapshot()  # P, G and the bounds stay as set up
    G = fixed.G
    total = warmup + steps
    t = np.arange(total) * scenario.ts
    ref = scenario.reference(t).tolist()
    nv = fixed.P.shape[0]
    c = np.zeros((total, nv))
    h_u = np.zeros((total, G.shape[0]))
    v = np.zeros((steps, nv))
    step_ns = np.zeros(steps, dtype=np.int64)
    solve_ns = np.zeros(steps, dtype=np.int64)
    fallbacks = slack_steps = 0
    info = ctrl.info
    clock = time.perf_counter_ns
    held = 0.0  # the drive's previous command, acting until the new one lands
    tick = time.monotonic()
    with _quiet():
        for k in range(total):
            meas = np.asarray(enc.measure(plant.state))
            if pace_s > 0.0:
                tick += pace_s
                time.sleep(max(tick - time.monotonic(), 0.0))
            t0 = clock()
            torque = ctrl.step(meas, ref[k])
            t1 = clock()
            qp_k = ctrl.snapshot()
            c[k] = qp_k.c
            h_u[k] = qp_k.h_u
            if k >= warmup:
                j = k - warmup
                step_ns[j] = t1 - t0
                solve_ns[j] = round(info.solve_time * 1e9)
                v[j] = qp_k.v
                fallbacks += info.fallback
                slack_steps += info.slack > 1e-7
            held = drive_plant(plant, scenario, torque, float(t[k]), held)
    qp = QpSequence(fixed.P, G, fixed.x_l, fixed.x_u, c, h_u, warmup, fixed.slack,
                    fixed.var_scale, fixed.row_scale, ctrl.settings)
    cbf_active = 0
    if qp.rows:
        gap = qp.h_u[warmup:] - v @ G.T
        cbf_active = int((gap.min(axis=1) < 1e-6).sum())
    return LoopRecord(step_ns, solve_ns, v, fallbacks, slack_steps, cbf_active, qp)


# -- the solvers, each set up once and updated per step ----------------------------------------
# A runner, given the QPs and a wall-time budget (s) for its timed steps, returns the per-step
# time (ns) of update + solve, the solutions and the count of steps the solver reported solved.
Runner = Callable[[QpSequence, float], tuple[np.ndarray, np.ndarray, int]]


def _run_piqp(qp: QpSequence, budget_s: float) -> tuple[np.ndarray, np.ndarray, int]:
    """PIQP as the controller uses it: its settings, its scaling of the QP (undone on the
    solution), set up once, c and h_u updated per step."""
    solver = new_solver(qp.settings)
    S, r = qp.var_scale, qp.row_scale
    # The scaled data, computed up front: the timed step only copies, as the controller's does.
    c_s = qp.c * S
    h_s = qp.h_u * r
    c = c_s[0].copy()
    kwargs: dict[str, np.ndarray] = {}
    h = np.zeros(qp.rows)
    if qp.rows:
        kwargs = {"G": np.asfortranarray(r * qp.G * S), "h_u": h}
    solver.setup(P=np.asfortranarray(qp.P * np.outer(S, S)), c=c, x_l=qp.x_l / S,
                 x_u=qp.x_u / S, **kwargs)

    def step(k: int) -> tuple[np.ndarray, bool]:
        c[:] = c_s[k]
        if qp.rows:
            h[:] = h_s[k]
            solver.update(c=c, h_u=h)
        else:
            solver.update(c=c)
        ok = solver.solve() == piqp.PIQP_SOLVED
        return solver.result.x, ok

    # PIQP carries state from one solve to the next: given the controller's whole history it
    # returns bit-identical solutions, which checks that the bench solves the same QPs.
    ns, v, ok = _drive(qp, step, budget_s, full_warmup=True)
    return ns, v * S, ok  # unscaled outside the timed steps


def _run_daqp(qp: QpSequence, budget_s: float) -> tuple[np.ndarray, np.ndarray, int]:
    import daqp

    model = daqp.Model()
    upper = np.concatenate([qp.x_u, qp.h_u[0]])
    lower = np.concatenate([qp.x_l, np.full(qp.rows, -np.inf)])
    flag, _ = model.setup(qp.P, qp.c[0].copy(), qp.G, upper.copy(), lower)
    if flag < 0:
        raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
    nv = qp.nv

    def step(k: int) -> tuple[np.ndarray, bool]:
        upper[nv:] = qp.h_u[k]
        model.update(f=qp.c[k], bupper=upper)
        x, _, exitflag, _ = model.solve()
        return x, exitflag == 1

    return _drive(qp, step, budget_s)


def _osqp_runner(eps: float | None) -> Runner:
    def run(qp: QpSequence, budget_s: float) -> tuple[np.ndarray, np.ndarray, int]:
        import osqp
        from scipy import sparse

        solver = osqp.OSQP()
        A = sparse.csc_matrix(np.vstack([np.eye(qp.nv), qp.G]))
        lower = np.concatenate([qp.x_l, np.full(qp.rows, -np.inf)])
        upper = np.concatenate([qp.x_u, qp.h_u[0]])
        settings: dict[str, Any] = {"verbose": False, "warm_starting": True}
        if eps is not None:
            settings.update(eps_abs=eps, eps_rel=eps)
        solver.setup(sparse.triu(qp.P, format="csc"), qp.c[0].copy(), A, lower, upper.copy(),
                     **settings)
        solved = osqp.SolverStatus.OSQP_SOLVED
        nv = qp.nv

        def step(k: int) -> tuple[np.ndarray, bool]:
            upper[nv:] = qp.h_u[k]
            solver.update(q=qp.c[k], u=upper)
            res = solver.solve(raise_error=False)
            return res.x, res.info.status_val == solved

        return _drive(qp, step, budget_s)

    return run


def _quadprog_runner(slack_scale: float) -> Runner:
    """quadprog on v = S w, S = diag(1, .., 1, slack_scale) (1: the QP exactly as given).

    On the QP as given (slack Hessian 2e8 beside input entries of order 1e-2..1e2) the
    Goldfarb-Idnani method reports "constraints are inconsistent" at most steps where no CBF
    row is active; scaling the slack column by 1e-2 removes that (docs/benchmark.md, the
    two quadprog rows).
    """

    def run(qp: QpSequence, budget_s: float) -> tuple[np.ndarray, np.ndarray, int]:
        import quadprog

        scale = np.ones(qp.nv)
        if qp.slack:
            scale[-1] = slack_scale
        P = qp.P * np.outer(scale, scale)
        G = qp.G * scale
        x_l, x_u = qp.x_l / scale, qp.x_u / scale
        # min 0.5 w'Pw - a'w  s.t.  C'w >= b: finite bounds as +-I columns, the rows as -G'.
        eye = np.eye(qp.nv)
        lo, up = np.isfinite(x_l), np.isfinite(x_u)
        C = np.hstack([eye[:, lo], -eye[:, up], -G.T])
        b = np.concatenate([x_l[lo], -x_u[up], np.zeros(qp.rows)])
        n_bounds = int(lo.sum() + up.sum())
        a = np.zeros(qp.nv)
        failed = np.full(qp.nv, np.nan)

        def step(k: int) -> tuple[np.ndarray, bool]:
            np.multiply(qp.c[k], -scale, out=a)
            np.negative(qp.h_u[k], out=b[n_bounds:])
            try:
                w = quadprog.solve_qp(P, a, C, b)[0]
            except ValueError:  # quadprog raises on infeasible or ill-conditioned problems
                return failed, False
            return w * scale, True

        return _drive(qp, step, budget_s)

    return run


SOLVER_BUDGET_S = 4.0  # timed steps' time per solver and horizon: slow solvers cover fewer
# steps, and fewer passes (another starts only if a whole one fits)
SOLVER_WARMUP = 50  # untimed QPs before the timed ones: enough for warm starts and caches


def _drive(qp: QpSequence, step: Callable[[int], tuple[np.ndarray, bool]], budget_s: float,
           full_warmup: bool = False) -> tuple[np.ndarray, np.ndarray, int]:
    """Feed the last warm-up QPs (all with full_warmup) untimed, then time each update + solve.

    Stops early once budget_s is spent on the timed steps; the solutions of the steps
    not reached are NaN, so they are left out of the agreement, and the returned times cover
    fewer steps.
    """
    first = 0 if full_warmup else max(qp.warmup - SOLVER_WARMUP, 0)
    n = qp.timed
    ns = np.zeros(n, dtype=np.int64)
    v = np.full((n, qp.nv), np.nan)
    ok = 0
    clock = time.perf_counter_ns
    done = n
    with _quiet():  # the warm-up inside too: its gc.collect() would leave the first step cold
        for k in range(first, qp.warmup):
            step(k)
        deadline = clock() + int(budget_s * 1e9)
        for j in range(n):
            t0 = clock()
            x, solved = step(qp.warmup + j)
            t1 = clock()
            ns[j] = t1 - t0
            v[j] = x
            ok += solved
            if t1 > deadline:
                done = j + 1
                break
    return ns[:done], v, ok


@dataclass(frozen=True)
class SolverSpec:
    key: str
    label: str
    module: str  # importable module that must be present
    run: Runner


SOLVERS: tuple[SolverSpec, ...] = (
    SolverSpec("piqp", "PIQP DenseSolver, bare (as in the loop)", "piqp", _run_piqp),
    SolverSpec("daqp", "DAQP Model (warm active set)", "daqp", _run_daqp),
    SolverSpec("osqp", "OSQP warm start, default eps 1e-3", "osqp", _osqp_runner(None)),
    SolverSpec("osqp_1e-6", "OSQP warm start, eps 1e-6", "osqp", _osqp_runner(1e-6)),
    SolverSpec("quadprog", "quadprog (dense, cold)", "quadprog", _quadprog_runner(1.0)),
    SolverSpec("quadprog_scaled", "quadprog, slack column scaled 1e-2", "quadprog",
               _quadprog_runner(1e-2)),
)


# -- statistics and context --------------------------------------------------------------------
def _stats(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1e3
    return {"p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def _agreement(qp: QpSequence, v: np.ndarray, v_ref: np.ndarray) -> dict[str, float]:
    """Objective, first-input and feasibility errors against the reference solutions.

    Over every step where both returned a solution, whatever the reported status: an
    unconverged OSQP iterate is what a loop using it would apply.
    """
    good = np.isfinite(v).all(axis=1) & np.isfinite(v_ref).all(axis=1)
    if not good.any():
        return {"obj_rel_max": float("nan"), "du0_max": float("nan"),
                "violation_max": float("nan")}
    f, f_ref = qp.objective(v), qp.objective(v_ref)
    # Relative to |f_ref|, floored at 1: the objective lacks the constant term of the cost
    # and can pass through 0.
    rel = np.abs(f - f_ref)[good] / np.maximum(np.abs(f_ref[good]), 1.0)
    return {"obj_rel_max": float(rel.max()),
            "du0_max": float(np.abs(v[good, 0] - v_ref[good, 0]).max()),
            "violation_max": qp.violation(v, good)}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(module: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(module)
    except Exception:  # not installed: the caller reports it as skipped
        return None


def _loadavg() -> float | None:
    """1-minute load average: other work on the machine shows up in the tails."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _importable(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


@contextmanager
def _quiet() -> Iterator[None]:
    """No garbage collection inside a timed section."""
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


@contextmanager
def pinned(pin: bool) -> Iterator[str]:
    """Run on one core where the OS allows it; yields a note of what was done."""
    getter = getattr(os, "sched_getaffinity", None)
    setter = getattr(os, "sched_setaffinity", None)
    if not pin or getter is None or setter is None:
        yield "not pinned"
        return
    before = getter(0)
    cpu = max(before)
    try:
        setter(0, {cpu})
    except OSError as exc:
        yield f"not pinned ({exc.strerror})"
        return
    try:
        yield f"pinned to CPU {cpu}"
    finally:
        setter(0, before)


def _write_json(path: str | Path, data: dict[str, Any]) -> None:
    write_json_atomic(path, finite_or_null(data))


# -- the bench ---------------------------------------------------------------------------------
def _best(passes: Sequence[np.ndarray]) -> np.ndarray:
    """Per-step minimum over the passes that reached each step (budgets may cut a pass short)."""
    n = max(len(p) for p in passes)
    padded = np.full((len(passes), n), np.iinfo(np.int64).max, dtype=np.int64)
    for i, p in enumerate(passes):
        padded[i, : len(p)] = p
    return padded.min(axis=0)


def record_passes(scenario: Scenario, warmup: int, steps: int,
                  passes: int) -> tuple[LoopRecord, np.ndarray, np.ndarray]:
    """The closed loop `passes` times: (first pass, best step ns, best solve ns per step)."""
    recs = [record_loop(scenario, warmup, steps) for _ in range(passes)]
    first = recs[0]
    for rec in recs[1:]:
        _same_steps(rec.v, first.v, "the closed loop")
    return (first, _best([r.step_ns for r in recs]), _best([r.solve_ns for r in recs]))


def _same_steps(v: np.ndarray, first: np.ndarray, what: str) -> None:
    """The per-step best is only meaningful if every pass solved the same steps alike."""
    n = min(len(v), len(first))
    if not np.array_equal(v[:n], first[:n], equal_nan=True):
        raise RuntimeError(f"bench: {what} differed between passes (not deterministic), so "
                           f"per-step best times would mix different steps")


def _solver_passes(spec: SolverSpec, qp: QpSequence,
                   passes: int) -> tuple[np.ndarray, np.ndarray, int, int, float]:
    """Up to `passes` runs within SOLVER_BUDGET_S of timed steps: (best ns, v and solved of
    the first, passes run, wall s). A pass after the first runs only if a whole one still fits,
    so every step timed is the best of the same number of passes."""
    t0 = time.perf_counter()
    ns, v, ok = spec.run(qp, SOLVER_BUDGET_S)
    times, spent = [ns], ns.sum() / 1e9
    while (len(times) < passes and len(ns) == qp.timed
           and SOLVER_BUDGET_S - spent >= times[0].sum() / 1e9):
        ns, v_k, _ = spec.run(qp, SOLVER_BUDGET_S)  # not cut short: it fits (by its steps)
        _same_steps(v_k, v, spec.label)
        spent += ns.sum() / 1e9
        times.append(ns)
    return _best(times), v, ok, len(times), time.perf_counter() - t0


def bench_horizon(scenario: Scenario, horizon: int, warmup: int, steps: int,
                  solvers: Sequence[SolverSpec], passes: int = PASSES) -> dict[str, Any]:
    s = replace(scenario, controller=replace(scenario.controller, horizon=horizon))
    rec, step_ns, solve_ns = record_passes(s, warmup, steps, passes)
    qp = rec.qp
    results: dict[str, Any] = {}
    v_ref: np.ndarray | None = None
    for spec in solvers:
        ns, v, ok, runs, wall = _solver_passes(spec, qp, passes)
        if spec.key == "piqp":
            v_ref = v
        results[spec.key] = {"label": spec.label, **_stats(ns), "solved": ok,
                             "timed_steps": len(ns), "passes": runs, "wall_s": wall, "v": v}
    if v_ref is None:  # pragma: no cover - piqp is a dependency
        v_ref = rec.v
    for r in results.values():
        r.update(_agreement(qp, r.pop("v"), v_ref))
    step = {**_stats(step_ns), "solved": steps - rec.fallbacks, "timed_steps": steps,
            "passes": passes, **_agreement(qp, rec.v, v_ref)}
    piqp_p99 = results["piqp"]["p99_us"]
    return {
        "horizon": horizon, "nv": qp.nv, "rows": qp.rows, "steps": steps, "warmup": warmup,
        "fallbacks": rec.fallbacks, "slack_steps": rec.slack_steps,
        "cbf_active_steps": rec.cbf_active,
        "step": step, "step_first_pass": _stats(rec.step_ns), "in_loop_solve": _stats(solve_ns),
        "solvers": results, "step_p99_over_piqp_p99": step["p99_us"] / piqp_p99,
    }


def _targets(per_n: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    r = per_n.get(TARGET_N)
    if r is None:
        return []
    p99, ratio = r["step"]["p99_us"], r["step_p99_over_piqp_p99"]
    best = f"best of {r['step']['passes']} per step"
    return [
        {"name": f"N={TARGET_N} step p99 <= {TARGET_STEP_P99_US:g} us ({best})", "value": p99,
         "pass": p99 <= TARGET_STEP_P99_US,
         "first_pass_alone": r["step_first_pass"]["p99_us"]},
        {"name": f"N={TARGET_N} step p99 <= {TARGET_RATIO:g}x bare PIQP p99 ({best})",
         "value": ratio, "pass": ratio <= TARGET_RATIO},
    ]


def run_bench(
    horizons: Sequence[int] = (5, 10, 20, 40),
    steps: int = 2000,
    json_path: str | Path | None = None,
    out: IO[str] | None = None,
    *,
    warmup: int = 200,
    scenario: str | Path | None = None,
    pin_cpu: bool = True,
    passes: int = PASSES,
    estimator_: Estimator | None = None,
) -> dict[str, Any]:
    """Run the bench, print the table to `out` (default stdout), optionally write JSON.

    `estimator_` overrides the scenario's estimator (the Table 1 scenario's is the DOB): the
    Kalman filter runs on the same closed loop, from the positions alone.

    Returns the figures that go into the JSON file: context, per-horizon timings (us) and
    agreement, skipped solvers, the targets with pass flags, the paper's and peers' figures.
    """
    out = sys.stdout if out is None else out
    if steps < 1 or warmup < 0 or passes < 1:
        raise ValueError(f"steps and passes must be >= 1 and warmup >= 0, got {steps}, "
                         f"{passes}, {warmup}")
    path = Path(scenario) if scenario is not None else default_scenario()
    sc = load_scenario(path)
    if estimator_ is not None:
        sc = replace(sc, controller=replace(sc.controller, estimator=estimator_))
    available = [s for s in SOLVERS if _importable(s.module)]
    skipped = sorted({s.module for s in SOLVERS if s not in available})
    load_before = _loadavg()
    started = time.perf_counter()
    per_n: dict[int, dict[str, Any]] = {}
    with pinned(pin_cpu) as pin_note:
        for n in horizons:
            per_n[n] = bench_horizon(sc, n, warmup, steps, available, passes)
    elapsed = time.perf_counter() - started
    context = {
        "cpu": _cpu_model(), "cpus": os.cpu_count(), "affinity": pin_note,
        "python": platform.python_version(), "numpy": np.__version__,
        "piqp": _version("piqp"), "daqp": _version("daqp"), "osqp": _version("osqp"),
        "quadprog": _version("quadprog"),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "loadavg_1min": {"before": load_before, "after": _loadavg()},
        "scenario": str(path), "controller": CONTROLLER, "estimator": estimator(sc).value,
        "runtime_s": elapsed,
        "solver_budget_s": SOLVER_BUDGET_S, "passes": passes,
    }
    report = {
        "context": context,
        "horizons": {str(n): r for n, r in per_n.items()},
        "skipped_solvers": skipped,
        "targets": _targets(per_n),
        "paper_ms": {str(n): v for n, v in PAPER_MS.items()},
        "reference_not_measured": {
            "source": PEERS_SOURCE, "horizon": 10,
            "median_ms": [{"tool": t, "median_ms": ms, "note": note}
                          for t, ms, note in PEERS_N10_MS],
        },
    }
    _print(report, per_n, out)
    if json_path is not None:
        _write_json(json_path, report)
    return report


# One row per timing: the label, p50/p99/max, the passes, solved/timed and the agreement with
# bare PIQP; rows without some of these leave their cells blank.
TIMES = Table((Column("", 38, "<"), Column("p50 us", 9), Column("p99 us", 9), Column("max us", 9),
               Column("passes", 7), Column("solved", 12), Column("obj rel", 10),
               Column("|du0| Nm", 10), Column("viol", 9)), strip=True)


def _print(report: dict[str, Any], per_n: dict[int, dict[str, Any]], out: IO[str]) -> None:
    _print_context(report, out)
    for n, r in per_n.items():
        _print_horizon(n, r, out)
    _print_notes(report, per_n, out)
    _print_targets(report, out)
    out.write(f"runtime {report['context']['runtime_s']:.1f} s\n")


def _print_context(report: dict[str, Any], out: IO[str]) -> None:
    ctx = report["context"]
    w = out.write
    w(f"sdc-hil bench: {ctx['controller']} ({ctx['estimator']}) on "
      f"{Path(ctx['scenario']).name}, lockstep closed loop\n")
    w(f"CPU {ctx['cpu']} ({ctx['cpus']} cpus, {ctx['affinity']}); Python {ctx['python']}, "
      f"numpy {ctx['numpy']}, piqp {ctx['piqp']}")
    for name in ("daqp", "osqp", "quadprog"):
        if ctx[name]:
            w(f", {name} {ctx[name]}")
    w("\n")
    load = ctx["loadavg_1min"]
    if load["before"] is not None:
        w(f"1-min load average {load['before']:.2f} before, {load['after']:.2f} after "
          f"(above ~0.3 other work shares these cores: expect longer tails)\n")
    if ctx["OPENBLAS_CORETYPE"]:
        w(f"OPENBLAS_CORETYPE={ctx['OPENBLAS_CORETYPE']}\n")
    if report["skipped_solvers"]:
        w(f"not installed, skipped: {', '.join(report['skipped_solvers'])}\n")


def _print_horizon(n: int, r: dict[str, Any], out: IO[str]) -> None:
    out.write(f"\nN = {n}: {r['nv']} variables, {r['rows']} CBF rows; {r['steps']} steps after "
              f"{r['warmup']} warm-up; CBF active {r['cbf_active_steps']}, slack "
              f"{r['slack_steps']}, fallbacks {r['fallbacks']}\n")
    rows = [("controller step (whole)", r["step"]),
            ("  in-loop PIQP update+solve", {**r["in_loop_solve"], "solved": None}),
            ("  step, first pass alone", {**r["step_first_pass"], "solved": None}),
            *((s["label"], s) for s in r["solvers"].values())]
    TIMES.write(out, (_times_row(label, s) for label, s in rows))
    out.write(f"step p99 / bare PIQP p99 = {r['step_p99_over_piqp_p99']:.2f}\n")


def _times_row(label: str, s: dict[str, Any]) -> list[str]:
    solved = "" if s.get("solved") is None else f"{s['solved']}/{s['timed_steps']}"
    agree = ([f"{s['obj_rel_max']:.1e}", f"{s['du0_max']:.1e}", f"{s['violation_max']:.1e}"]
             if "obj_rel_max" in s else [])
    return [label, f"{s['p50_us']:.1f}", f"{s['p99_us']:.1f}", f"{s['max_us']:.1f}",
            f"{s['passes']:d}" if "passes" in s else "", solved, *agree]


def _print_notes(report: dict[str, Any], per_n: dict[int, dict[str, Any]], out: IO[str]) -> None:
    """What the columns mean, and the figures not measured here beside ours."""
    w = out.write
    w("\nTimes: per step the best of the passes (each pass the same steps), then p50/p99/max "
      "over the steps;\n'first pass alone' is the step time as it ran once, preemptions and "
      "host stalls included.\n")
    w("solved: steps the solver reported solved / steps timed (fewer where the "
      f"{SOLVER_BUDGET_S:g} s budget per\nsolver and horizon ran out). obj rel, |du0|, viol: "
      "worst over the steps with a returned solution,\nsolved or not, of the objective "
      "difference to bare PIQP relative to max(|f|, 1), of the first\ninput's difference "
      "(N m), and of any bound or CBF-row violation.\n")
    ref = report["reference_not_measured"]
    w(f"\nReference, not measured here (N = {ref['horizon']}, median per step; "
      f"source: {ref['source']}):\n")
    for p in ref["median_ms"]:
        note = f" ({p['note']})" if p["note"] else ""
        w(f"  {p['tool']:34s}~{p['median_ms']:.1f} ms{note}\n")
    w("Paper (reported): " + ", ".join(f"N={n}: {ms} ms" for n, ms in PAPER_MS.items()) + "\n")
    mine = [f"N={n}: {per_n[n]['step']['p50_us'] / 1e3:.3f} ms" for n in PAPER_MS if n in per_n]
    if mine:
        w("This controller (median step): " + ", ".join(mine) + "\n")


def _print_targets(report: dict[str, Any], out: IO[str]) -> None:
    out.write("\nTargets:\n")
    for t in report["targets"]:
        alone = (f"; first pass alone {t['first_pass_alone']:.2f}" if "first_pass_alone" in t
                 else "")
        out.write(f"  {'PASS' if t['pass'] else 'MISS'}  {t['name']}  (measured "
                  f"{t['value']:.2f}{alone})\n")
    if not report["targets"]:
        out.write(f"  N={TARGET_N} not in the horizons: targets not evaluated\n")
