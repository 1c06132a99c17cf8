"""A PNG summary of a loop run: angle with reference and limits, torque, disturbance estimate,
CBF slack, and loop timing against the period with the cycles that missed their feedback."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display on a rig PC or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import ArrayLike  # noqa: E402

from sdc_hil.fileio import write_bytes_atomic  # noqa: E402

DPI = 110  # as the experiment plots


def write_summary_png(path: str | Path, t: ArrayLike, x: ArrayLike, reference: ArrayLike,
                      lower: ArrayLike, upper: ArrayLike, u: ArrayLike, d_hat: ArrayLike,
                      slack: ArrayLike, compute_us: ArrayLike, total_us: ArrayLike,
                      valid: ArrayLike, period_s: float, title: str,
                      gear_ratio: float | None = None) -> Path:
    """Per-cycle arrays (x is n x 4 [theta, theta_dot, q, q_dot], d_hat n x 2); NaN leaves a
    gap. With `gear_ratio`, the limited gear-output angle theta / N_m is drawn next to q.
    Written atomically; 0 cycles give a PNG that says so."""
    tt = np.asarray(t, dtype=float)
    if tt.size == 0:
        fig, ax = plt.subplots(figsize=(9, 3), constrained_layout=True)
        ax.set_title(title)
        ax.text(0.5, 0.5, "no cycles", ha="center", va="center", fontsize=14,
                transform=ax.transAxes)
        ax.set_axis_off()
        return _save(fig, path)

    xx = np.asarray(x, dtype=float).reshape(-1, 4)
    dd = np.asarray(d_hat, dtype=float).reshape(-1, 2)
    total = np.asarray(total_us, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    period_us = period_s * 1e6
    late = int(np.sum(total > period_us))  # NaN compares False: a cycle without a total
    missed = tt[~ok]

    fig, axes = plt.subplots(5, 1, figsize=(9, 13), sharex=True, constrained_layout=True)
    ax_q, ax_u, ax_d, ax_s, ax_t = axes
    ax_q.plot(tt, np.asarray(reference, dtype=float), color="0.6", lw=1, ls=":",
              label="reference")
    ax_q.plot(tt, np.asarray(lower, dtype=float), color="crimson", lw=1, ls="-.",
              label="limits")
    ax_q.plot(tt, np.asarray(upper, dtype=float), color="crimson", lw=1, ls="-.")
    ax_q.plot(tt, xx[:, 2], lw=1.2, label="link angle q")
    if gear_ratio is not None:
        ax_q.plot(tt, xx[:, 0] / gear_ratio, lw=1.0, ls="--", label="theta / N_m")
    ax_q.set_ylabel("angle (rad)")
    ax_q.legend(loc="best", fontsize=8)
    ax_u.plot(tt, np.asarray(u, dtype=float), lw=1.0)
    ax_u.set_ylabel("torque command (N m)")
    ax_d.plot(tt, dd[:, 0], lw=1.0, label="motor side")
    ax_d.plot(tt, dd[:, 1], lw=1.0, label="link side")
    ax_d.set_ylabel("disturbance estimate")
    ax_d.legend(loc="best", fontsize=8)
    ax_s.plot(tt, np.asarray(slack, dtype=float), lw=1.0)
    ax_s.set_ylabel("CBF slack")
    ax_t.plot(tt, total, lw=0.8, label="cycle total")
    ax_t.plot(tt, np.asarray(compute_us, dtype=float), lw=0.8, label="compute")
    ax_t.axhline(period_us, color="crimson", lw=1, ls="-.", label="period budget")
    if missed.size:  # a rug along the top of the timing panel
        ax_t.plot(missed, np.full(missed.size, 1.02), "|", color="k", ms=8,
                  transform=ax_t.get_xaxis_transform(), clip_on=False,
                  label="feedback missed")
    ax_t.set_ylabel("loop timing (us)")
    ax_t.set_xlabel("time (s)")
    ax_t.legend(loc="best", fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    ax_q.set_title(f"{title}\n{tt.size} cycles, {late} over the period "
                   f"({100 * late / tt.size:.2f} %), feedback missed in {missed.size}")
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=DPI)
    finally:
        plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())
