"""Least squares for J_m, I_m, K_m and friction from a recorded excitation run.

The two torque equations of the plant, with tau = K_m (theta / N_m - q):

    u   = J_m theta'' + K_m (theta/N_m - q) / N_m + Fc_m sgn(theta') + b_m theta'
    0   = I_m q''     - K_m (theta/N_m - q)       + Fc_l sgn(q')     + b_l q'

are linear in p = [J_m, K_m, Fc_m, b_m, I_m, Fc_l, b_l] and share K_m, which fixes the scale
of the (homogeneous) link equation. They are written per sample interval [t_k, t_{k+1}): the
torque u_k is held over it (zero-order hold), the drive's velocities are sampled, so
(v_{k+1} - v_k) / Ts is the mean acceleration over the interval, exactly, and positions and
velocities enter as the interval's trapezoid mean (error (w Ts)^2 / 12, 0.8 % at the 50 Hz mode).
Differencing amplifies the velocity noise, so every column, the torque included, goes through
the same zero-phase low-pass: a linear filter applied to all terms keeps the equations exact.
Rows are then decimated to about the filter's bandwidth, so the residuals are roughly
uncorrelated and the standard errors mean what they say. All parameters are physically
non-negative: bounded least squares (scipy's lsq_linear) rather than clipping afterwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear
from scipy.signal import butter, sosfiltfilt

from sdc_hil.errors import SdcError

NAMES = ("J_m", "K_m", "coulomb_motor", "viscous_motor", "I_m", "coulomb_link", "viscous_link")


class CalibrationError(SdcError, ValueError):
    """A calibration step refused: the joint moved, the excitation was too poor, ..."""


@dataclass(frozen=True)
class IdentifyOptions:
    cutoff_hz: float = 100.0  # zero-phase low-pass on every column; above the ~50 Hz mode
    filter_order: int = 4  # Butterworth, applied forward and backward
    # Coulomb friction flips with the velocity, and near zero a joint sticks (friction is then
    # whatever holds it): intervals with |v| below this at either end, or a sign change, are
    # left out of that side's equation. Well above the drive's 0.02 rad/s velocity noise.
    stick_velocity: float = 0.1  # rad/s
    link_friction: bool = True  # identify Fc_l, b_l as well (else taken as 0)
    edge_s: float = 0.05  # s dropped at both ends: the filter's start-up transient
    min_samples: int = 2000  # valid intervals, before decimation
    max_condition: float = 1e3  # of the column-scaled regressor
    max_rel_stderr: float = 0.02  # on J_m, I_m, K_m

    def __post_init__(self) -> None:
        if not self.cutoff_hz > 0 or not self.stick_velocity > 0 or self.edge_s < 0:
            raise ValueError("cutoff_hz and stick_velocity must be positive, edge_s >= 0")
        if self.filter_order < 1 or self.min_samples < 1:
            raise ValueError("filter_order and min_samples must be at least 1")


@dataclass(frozen=True)
class Identified:
    J_m: float
    I_m: float
    K_m: float
    coulomb_motor: float
    viscous_motor: float
    coulomb_link: float
    viscous_link: float
    stderr: dict[str, float]  # standard error of each parameter, same units
    residual_rms: float  # N m
    condition_number: float
    samples: int  # rows of the stacked regressor (both equations, after decimation)
    intervals: int  # valid intervals before filtering

    def rel_stderr(self, name: str) -> float:
        value = getattr(self, name)
        return self.stderr[name] / value if value > 0 else math.inf


def _lowpass(columns: np.ndarray, ts: float, cutoff_hz: float, order: int) -> np.ndarray:
    sos = butter(order, cutoff_hz, fs=1.0 / ts, output="sos")
    return np.asarray(sosfiltfilt(sos, columns, axis=0))


def _moving(v: np.ndarray, threshold: float) -> np.ndarray:
    """Intervals whose velocity stays on one side of zero, at least `threshold` away."""
    return (np.minimum(np.abs(v[:-1]), np.abs(v[1:])) >= threshold) & (v[:-1] * v[1:] > 0)


def identify(x: np.ndarray, u: np.ndarray, ts: float, N_m: float,
             valid: np.ndarray | None = None,
             options: IdentifyOptions | None = None, input_delay: float = 0.0) -> Identified:
    """The parameters from measured states x (n, 4) and the torques u (n,) commanded at each
    sample, held to the next one. `valid` marks the samples actually measured (a missed
    feedback is a prediction, not a measurement). A torque acts `input_delay` s after its
    sample (the drive's timing): the previous command acts until then. Raises CalibrationError
    on poor data."""
    opt = options or IdentifyOptions()
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.ndim != 2 or x.shape[1] != 4 or u.shape != (len(x),):
        raise ValueError(f"expected x of shape (n, 4) and u of shape (n,), got {x.shape}, "
                         f"{u.shape}")
    if not (math.isfinite(input_delay) and 0.0 <= input_delay <= ts):
        raise ValueError(f"input_delay must lie in [0, ts], got {input_delay}")
    if input_delay > 0.0:  # the mean torque over each interval: both commands that acted in it
        late = input_delay / ts
        u = (1.0 - late) * u + late * np.concatenate([[0.0], u[:-1]])
    ok = np.all(np.isfinite(x), axis=1) & np.isfinite(u)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    interval = ok[:-1] & ok[1:]
    intervals = int(interval.sum())
    if intervals < opt.min_samples:
        raise CalibrationError(f"too few valid samples to identify: {intervals} intervals, "
                               f"need {opt.min_samples} (a longer --seconds?)")
    x = np.where(ok[:, None], x, 0.0)
    th, w, q, r = x.T
    delta = 0.5 * (th[:-1] + th[1:]) / N_m - 0.5 * (q[:-1] + q[1:])
    w_mid, r_mid = 0.5 * (w[:-1] + w[1:]), 0.5 * (r[:-1] + r[1:])
    motor = interval & _moving(w, opt.stick_velocity)
    link = interval & (_moving(r, opt.stick_velocity) if opt.link_friction else True)
    # A left-out interval becomes the row 0 = 0 in every column, which the filter keeps exact.
    cols = np.column_stack([np.diff(w) / ts, delta / N_m, np.sign(w_mid), w_mid, u[:-1]])
    cols[~motor] = 0.0
    link_cols = np.column_stack([-delta, np.diff(r) / ts, np.sign(r_mid), r_mid])
    link_cols[~link] = 0.0
    cutoff = min(opt.cutoff_hz, 0.4 / ts)
    f = _lowpass(np.column_stack([cols, link_cols]), ts, cutoff, opt.filter_order)

    edge = int(round(opt.edge_s / ts))
    step = max(1, int(1.0 / (2.0 * cutoff * ts)))  # about one row per filter bandwidth
    rows = np.zeros(len(u) - 1, dtype=bool)
    rows[edge:len(rows) - edge:step] = True
    fm, fl = f[rows & motor, :5], f[rows & link, 5:]
    A = np.zeros((len(fm) + len(fl), 7))
    A[: len(fm), :4] = fm[:, :4]  # J_m, K_m, Fc_m, b_m
    A[len(fm):, 1] = fl[:, 0]  # K_m
    A[len(fm):, 4:] = fl[:, 1:]  # I_m, Fc_l, b_l
    b = np.concatenate([fm[:, 4], np.zeros(len(fl))])
    if not opt.link_friction:
        A = A[:, :5]
    scale = np.linalg.norm(A, axis=0)
    if np.any(scale == 0.0):
        silent = ", ".join(n for n, sc in zip(NAMES, scale, strict=False) if sc == 0.0)
        raise CalibrationError(f"excitation too poor: no signal for {silent} (did the joint "
                               f"move faster than {opt.stick_velocity:g} rad/s?)")
    As = A / scale
    condition = float(np.linalg.cond(As))
    if not condition <= opt.max_condition:
        raise CalibrationError(f"excitation too poor: condition number {condition:.3g} of the "
                               f"regressor exceeds {opt.max_condition:.3g}")
    fit = lsq_linear(As, b, bounds=(0.0, np.inf), method="bvls")
    p = fit.x / scale
    residual = b - A @ p
    dof = max(len(b) - A.shape[1], 1)
    sigma2 = float(residual @ residual) / dof
    cov = sigma2 * np.linalg.inv(As.T @ As) / np.outer(scale, scale)
    stderr = np.sqrt(np.diag(cov))
    values = dict(zip(NAMES, p.tolist(), strict=False))
    errors = dict(zip(NAMES, stderr.tolist(), strict=False))
    for name in ("coulomb_link", "viscous_link"):  # not estimated without link_friction
        values.setdefault(name, 0.0)
        errors.setdefault(name, math.nan)
    result = Identified(**values, stderr=errors, residual_rms=math.sqrt(float(np.mean(
        residual**2))), condition_number=condition, samples=len(b), intervals=intervals)
    for name in ("J_m", "I_m", "K_m"):
        rel = result.rel_stderr(name)
        if not rel <= opt.max_rel_stderr:
            raise CalibrationError(f"excitation too poor: {name} = {getattr(result, name):.4g} "
                                   f"with a relative standard error of {rel:.2g} (limit "
                                   f"{opt.max_rel_stderr:g})")
    return result
