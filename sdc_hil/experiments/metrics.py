"""Metrics of a closed-loop run (SI units; defined in docs/controller.md, "Metrics").

y is the true tracked joint angle (the motor angle over the gear theta / N_m when the limits
bound it alone, as in the paper; else the link angle q), e = y - r_c with r_c the reference
clipped to the limits (or the raw reference, per scenario). MVF and MSF are peak joint speeds
max |y_dot| (the paper: "the lowest peak velocity", "the peak speed after the disturbance").
max_violation is the largest excursion past the limits of the bounded angle(s); link_violation
and motor_violation are those of q and theta / N_m, whichever is bounded. torque_flips counts
the cycles whose torque jumped from near one bound to near the other (chatter).
"""

from __future__ import annotations

import numpy as np

from sdc_hil.schema.limits import LimitOutput
from sdc_hil.schema.load import LoadKind
from sdc_hil.schema.scenario import ErrorReference, Scenario

from .runner import Trace

METRICS = ("rmse", "mae", "iae", "mvf", "mad", "msf", "settling_time", "max_violation",
           "link_violation", "motor_violation", "steady_state_error", "solver_failures",
           "slack_steps", "torque_flips")
# A torque jump between two cycles of more than this share of the torque span counts as a
# flip from bound to bound (chatter: a defect wherever it happens).
FLIP_SHARE = 0.9
# Worst trial, not the mean: the acceptance of a safety function is per trial.
WORST = ("max_violation", "link_violation", "motor_violation")


def tracking_reference(s: Scenario, reference: np.ndarray) -> np.ndarray:
    if s.metrics.error_against is ErrorReference.RAW:
        return reference
    return np.clip(reference, s.limits.lower, s.limits.upper)


def compute(s: Scenario, tr: Trace) -> dict[str, float | None]:
    ts = s.ts
    motor, link = tr.x[:, 0] / s.plant.N_m, tr.x[:, 2]
    out_kind = s.limits.output
    if out_kind.tracked is LimitOutput.MOTOR:
        y, y_dot = motor, tr.x[:, 1] / s.plant.N_m
    else:
        y, y_dot = link, tr.x[:, 3]
    link_v, motor_v = violation(s, link), violation(s, motor)
    r = tracking_reference(s, tr.reference)
    e = y - r
    v = y_dot
    window = max(1, int(round(s.metrics.steady_window / ts)))
    e_ss = float(np.mean(e[-window:]))
    out: dict[str, float | None] = {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mae": float(np.max(np.abs(e))),
        "iae": float(np.sum(np.abs(e)) * ts),
        "mvf": float(np.max(np.abs(v))),
        "mad": None,
        "msf": None,
        "settling_time": None,
        "max_violation": max(link_v if out_kind.bounds_link else 0.0,
                             motor_v if out_kind.bounds_motor else 0.0),
        "link_violation": link_v,
        "motor_violation": motor_v,
        "steady_state_error": abs(e_ss),
        "solver_failures": float(tr.solver_failures),
        "slack_steps": float(tr.slack_steps),
        "torque_flips": float(np.sum(np.abs(np.diff(tr.u)) > FLIP_SHARE * (
            s.limits.torque_max - s.limits.torque_min))),
    }
    d = s.disturbance
    if d.kind is not LoadKind.NONE and d.time < tr.t[-1]:
        after = tr.t >= d.time
        out["mad"] = float(np.max(np.abs(e[after])))
        out["msf"] = float(np.max(np.abs(v[after])))
        out["settling_time"] = settling_time(tr.t, e, d.time, s.metrics.settle_band)
    return out


def violation(s: Scenario, y: np.ndarray) -> float:
    """Largest excursion of the angle y past either limit, rad (0 inside)."""
    return float(max(0.0, np.max(y - s.limits.upper), np.max(s.limits.lower - y)))


def settling_time(t: np.ndarray, e: np.ndarray, t0: float, band: float) -> float | None:
    """Time from t0 until |e| stays within band to the end; None if it never does.

    Against the reference, not the controller's own final value: a controller that recovers to
    a steady offset larger than the band has not recovered.
    """
    after = t >= t0
    outside = np.nonzero(after & (np.abs(e) > band))[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last + 1 >= t.size:
        return None
    return float(t[last + 1] - t0)


def step_time_us(traces: list[Trace]) -> dict[str, float]:
    st = np.concatenate([tr.step_time for tr in traces]) * 1e6
    return {"p50": float(np.percentile(st, 50)), "p99": float(np.percentile(st, 99))}


def summarize(s: Scenario, traces: list[Trace]) -> dict[str, object]:
    """Mean over trials of each metric (None stays None), the worst trial's violations
    (`worst_*`: a safety bound holds per trial), and pooled step-time percentiles."""
    per_trial = [compute(s, tr) for tr in traces]
    out: dict[str, object] = {}
    for key in METRICS:
        vals = [m[key] for m in per_trial]
        if any(v is None for v in vals):
            out[key] = None
        else:
            out[key] = float(np.mean([float(v) for v in vals]))  # type: ignore[arg-type]
    for key in ("solver_failures", "slack_steps", "torque_flips"):
        if out[key] is not None:
            out[key] = int(round(sum(m[key] for m in per_trial)))  # type: ignore[misc]
    for key in WORST:
        out[f"worst_{key}"] = float(max(float(m[key]) for m in per_trial))  # type: ignore[arg-type]
    out["step_time_us"] = step_time_us(traces)
    out["trials"] = len(traces)
    return out
