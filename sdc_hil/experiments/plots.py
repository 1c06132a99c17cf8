"""PNG plots of closed-loop runs: angle with its limits and a zoom, and velocity."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display on a rig PC or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sdc_hil.core.registry import SHORT  # noqa: E402
from sdc_hil.schema.load import LoadKind  # noqa: E402
from sdc_hil.schema.scenario import Scenario  # noqa: E402

from .experiment import ControllerResult  # noqa: E402
from .metrics import tracking_reference  # noqa: E402


def _zoom_window(s: Scenario, results: list[ControllerResult]) -> tuple[float, float]:
    """Around the load step if the run reaches it, else the first peak of the reference (where
    the limit binds); the whole run if it is shorter than that."""
    tr = results[0].traces[0]
    start, end = float(tr.t[0]), float(tr.t[-1])
    if s.disturbance.kind is not LoadKind.NONE and start <= s.disturbance.time <= end:
        z0, z1 = s.disturbance.time - 0.05, s.disturbance.time + 0.4
    else:
        t = float(tr.t[int(np.argmax(tr.reference))])
        z0, z1 = t - 0.15, t + 0.15
    z0, z1 = max(z0, start), min(z1, end)
    return (z0, z1) if z1 > z0 else (start, max(end, start + s.ts))


def plot_scenario(s: Scenario, results: list[ControllerResult], path: str | Path,
                  title: str | None = None, skipped: np.ndarray | None = None) -> Path:
    """Three panels: angle (a), zoom near the limit or the disturbance (b), velocity (c).
    `skipped`: plant times of periods a real-time loop skipped, marked on each panel."""
    fig, (ax_a, ax_b, ax_c) = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True)
    tr0 = results[0].traces[0]
    r = tracking_reference(s, tr0.reference)
    z0, z1 = _zoom_window(s, results)
    for ax in (ax_a, ax_b):
        ax.plot(tr0.t, tr0.reference, color="0.6", lw=1, ls=":", label="reference")
        ax.plot(tr0.t, r, color="0.3", lw=1, ls="--", label="reference clipped")
        for lim in (s.limits.lower, s.limits.upper):
            ax.axhline(lim, color="crimson", lw=1, ls="-.")
    for res in results:
        tr = res.traces[0]
        y = tr.x[:, 0] / s.plant.N_m
        label = SHORT.get(res.name, res.name)
        ax_a.plot(tr.t, y, lw=1.2, label=label)
        ax_b.plot(tr.t, y, lw=1.2, label=label)
        ax_c.plot(tr.t, tr.x[:, 1] / s.plant.N_m, lw=1.0, label=label)
    ax_a.set_title(title or f"{s.name}: {s.description}")
    ax_a.set_ylabel("joint angle (rad)")
    ax_b.set_xlim(z0, z1)
    sel = (tr0.t >= z0) & (tr0.t <= z1)
    if not sel.any():
        sel = np.ones(len(tr0.t), dtype=bool)
    ys = [res.traces[0].x[sel, 0] / s.plant.N_m for res in results]
    lo = min(float(np.min(v)) for v in ys)
    hi = max(float(np.max(v)) for v in ys)
    pad = 0.1 * (hi - lo + 1e-3)
    ax_b.set_ylim(lo - pad, hi + pad)
    ax_b.set_ylabel("joint angle, zoom (rad)")
    ax_b.set_title("zoom (limit in red)")
    ax_c.set_ylabel("joint velocity (rad/s)")
    ax_c.set_xlabel("plant time (s)")
    if s.disturbance.kind is not LoadKind.NONE:
        for ax in (ax_a, ax_b, ax_c):
            ax.axvline(s.disturbance.time, color="k", lw=0.8, alpha=0.5)
    if skipped is not None and len(skipped):
        for ax in (ax_a, ax_b, ax_c):
            ax.plot(skipped, np.full(len(skipped), 0.0), "|", color="darkorange", ms=6,
                    transform=ax.get_xaxis_transform(), label="skipped period")
    for ax in (ax_a, ax_b, ax_c):
        ax.grid(True, alpha=0.3)
    ax_a.legend(loc="best", fontsize=8)
    return save_png(fig, path)


def save_png(fig: plt.Figure, path: str | Path) -> Path:
    """Write atomically (temp file + rename): a crash never leaves half a PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
