"""`sdc-hil replay` on a daemon's recording: its settings from the sidecar, its operator's
references from the cycle log (telemetry/runs.py, telemetry/cycle_log.py).

The capture alone holds the measurements and torques, not what the loop was asked: the period
and controller (a 2 ms run replayed at 1 ms misreads every cycle's time), the drive timing,
the calibration's model and zeros, and for a `start: disabled` daemon the operator's jogs and
sines. The sidecar beside the capture gives the first; flags override it, and without it the
scenario's settings are used, with a paced capture's SYNC spacing checked against the period.
The cycle log gives the rest: the replay steps a fresh controller on every stretch the live
loop commanded ENABLE, reset at each enable as the loop resets it, with each cycle's logged
reference and soft limits, and a fade's torques scaled as the loop scaled them.

The live run's own figures come from the cycle log too (the loop's measured angles while
enabled), so a killed daemon, which printed none, still has its metrics to compare with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sdc_hil.bus.frames import ControlWord
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import SdcError
from sdc_hil.runtime.loop import predict, ramp_torque
from sdc_hil.runtime.supervisor import Mode
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.limits import LimitOutput
from sdc_hil.schema.loop import ramp_cycles
from sdc_hil.schema.scenario import Scenario, find_scenario
from sdc_hil.telemetry.cycle_log import read_cycle_log, tracking
from sdc_hil.telemetry.runs import cycle_log_of, read_sidecar, sidecar_of

from .replay import TORQUE_LSB, CapturedRun, TorqueAgreement

FADING = (int(Mode.DISABLING), int(Mode.STOPPING))
MIN_ONE_PERIOD_GAPS = 0.4  # fewer SYNC gaps than this within 1.5 periods: the wrong period


@dataclass(frozen=True)
class ReplaySetup:
    """What the replay runs with, and where each setting came from."""

    scenario: Scenario
    controller: str
    stop_ramp_s: float
    node_id: int
    start: str | None  # the daemon's `start:` (sidecar), None without one
    zero: np.ndarray | None  # encoder zeros the live loop subtracted (calibration)
    sidecar: Path | None  # read from here; None: none found or --no-sidecar
    cycle_log: Path | None
    notes: list[str] = field(default_factory=list)


def _sidecar_scenario(doc: dict[str, Any], path: Path) -> str:
    name = doc.get("scenario")
    if not isinstance(name, str) or not name:
        raise SdcError(f"{path}: its scenario is missing")
    return name


def _period(doc: dict[str, Any], path: Path) -> float:
    ts = doc.get("period_s")
    if not isinstance(ts, (int, float)) or not math.isfinite(ts) or not 1e-5 <= ts <= 1.0:
        raise SdcError(f"{path}: period_s must be 1e-5 .. 1 s, got {ts!r}")
    return float(ts)


def _at_period(s: Scenario, ts: float) -> Scenario:
    from sdc_hil.service.daemon import at_period  # the daemon's own rule

    return s if math.isclose(ts, s.ts, rel_tol=1e-12) else at_period(s, ts)


def replay_setup(capture: Path, *, scenario: str | None = None, controller: str | None = None,
                 period_s: float | None = None, drive: str | None = None,
                 latency_s: float | None = None, stop_ramp_s: float | None = None,
                 node_id: int | None = None, use_sidecar: bool = True) -> ReplaySetup:
    """The flags given, else the sidecar's, else the scenario's (default table2_group1)."""
    side = sidecar_of(capture)
    doc: dict[str, Any] = {}
    notes = []
    if use_sidecar and side.is_file():
        doc = read_sidecar(side)
        notes.append(f"settings from {side.name} (run {doc.get('run', '?')}, "
                     f"{doc.get('state', '?')}); flags override them")
    elif use_sidecar:
        notes.append(f"no sidecar {side.name}: the settings are the scenario's and the flags'")
    s = find_scenario(scenario or (_sidecar_scenario(doc, side) if doc else "table2_group1"))
    zero = None
    cal = doc.get("calibration")
    if cal is not None:
        from sdc_hil.calibration.file import apply_calibration, load_calibration, zero_offsets

        if not isinstance(cal, str):
            raise SdcError(f"{side}: calibration must be a file name, got {cal!r}")
        c = load_calibration(cal)  # a one-line error if it is gone or bad
        s, zero = apply_calibration(s, c), zero_offsets(c)
        notes.append(f"the live run's calibration {cal}: its model and encoder zeros")
    ts = period_s if period_s is not None else _period(doc, side) if doc else s.ts
    s = _at_period(s, ts)
    d = doc.get("drive") if doc else None
    base = s.drive
    if isinstance(d, dict):
        try:
            base = DriveTiming(Application(d.get("application")), float(d.get("latency_s", 0)))
        except (ValueError, TypeError) as exc:
            raise SdcError(f"{side}: drive: {exc}") from None
    application = Application(drive) if drive is not None else base.application
    latency = (latency_s if latency_s is not None
               else 0.0 if application is Application.SYNCHRONOUS else base.latency_s)
    try:
        s = replace(s, drive=DriveTiming(application, latency))
    except ValueError as exc:
        raise SdcError(f"replay: {exc}") from None
    bounded = doc.get("limits_output") if doc else None
    if bounded is not None:  # the daemon's limits.output (the link by default), not the scenario's
        try:
            s = replace(s, limits=replace(s.limits, output=LimitOutput(bounded)))
        except ValueError:
            raise SdcError(f"{side}: limits_output: {bounded!r} is not one of "
                           f"{', '.join(o.value for o in LimitOutput)}") from None
    ramp = stop_ramp_s if stop_ramp_s is not None else doc.get("stop_ramp_s", 0.2)
    if not isinstance(ramp, (int, float)) or not math.isfinite(ramp) or not 0 <= ramp <= 60:
        raise SdcError(f"replay: stop ramp must be 0 .. 60 s, got {ramp!r}")
    ctrl = controller or doc.get("controller") or "sdc_mpc"
    node = node_id if node_id is not None else doc.get("node_id", 1)
    if not isinstance(node, int) or not 1 <= node <= 127:
        raise SdcError(f"replay: node id must be 1 .. 127, got {node!r}")
    start = doc.get("start") if doc else None
    log_path = cycle_log_of(capture)
    cycle_log = log_path if doc and log_path.is_file() else None  # the sidecar's run's
    notes.append(f"{s.name}, {ctrl}, period {s.ts * 1e3:g} ms, drive {application.value}"
                 + (f" {latency * 1e3:g} ms" if latency else "")
                 + (f", start: {start}" if start else ""))
    return ReplaySetup(s, str(ctrl), float(ramp), node, start if isinstance(start, str) else None,
                       zero, side if doc else None, cycle_log, notes)


def check_period(run: CapturedRun, s: Scenario, capture: Path) -> None:
    """Without a sidecar or --period-s: a paced capture's SYNC spacing must fit the period.

    A paced loop sends a SYNC a period after the last one unless it skipped periods, so at
    the right period most gaps are about one period even on a loaded machine (61-88 % of them
    under 1.5 periods in 2 ms runs of the test suite on a 2-core VM at load 7), while at half
    the true period (a 2 ms run read at 1 ms) few are (5-17 % in the same runs); at twice it,
    the median gap is half a period. A run that skipped most of its periods is refused too:
    --period-s then says what it was.
    """
    if not run.paced or run.cycles < 20:
        return
    gaps = np.diff(run.sync_time[np.isfinite(run.sync_time)])
    if gaps.size < 10:
        return
    spacing = float(np.median(gaps))
    one_period = float(np.mean(gaps < 1.5 * s.ts))
    if one_period < MIN_ONE_PERIOD_GAPS or spacing < 0.6 * s.ts:
        raise SdcError(f"{capture}: its SYNCs come every {spacing * 1e3:.3g} ms (median), "
                       f"{100 * one_period:.0f} % of them within 1.5 periods of "
                       f"{s.ts * 1e3:g} ms: not the period of this run (no sidecar says "
                       f"which): pass --period-s {spacing:.3g} or the run's period")


# --- a daemon's run, replayed with its cycle log --------------------------------------------


@dataclass(frozen=True)
class LoggedReplay:
    """Arrays over the cycles both the capture and the cycle log hold."""

    controller: str
    captured: CapturedRun
    log_records: int
    t: np.ndarray
    reference: np.ndarray  # what each cycle stepped with (logged)
    mode: np.ndarray  # the supervisor's mode after the cycle (logged)
    enabled: np.ndarray  # the live loop commanded ENABLE: the controller's cycles
    x: np.ndarray  # the measurement given: captured (less the zeros), predicted on a miss
    u: np.ndarray  # replayed (0 where not enabled)
    u_live: np.ndarray  # the live loop's own floats (logged)
    segments: list[tuple[int, int]]  # enabled stretches [first, end)
    solver_failures: int
    slack_steps: int
    agreement: TorqueAgreement
    live: dict[str, float | None]  # tracking while enabled, the loop's own measurements
    replayed: dict[str, float | None]  # the same from the capture's frames

    @property
    def cycles(self) -> int:
        return int(self.t.size)


def _segments(on: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist(),
                    strict=True))


def _tracking(s: Scenario, x: np.ndarray, valid: np.ndarray, mode: np.ndarray,
              reference: np.ndarray, lower: np.ndarray,
              upper: np.ndarray) -> dict[str, float | None]:
    """As the daemon reports it: measured angles of the enabled cycles with a sample."""
    use = valid & np.isfinite(x[:, 0]) & (mode == int(Mode.ENABLED))
    return tracking(x[use, 0] / s.nominal.N_m, reference[use], lower[use], upper[use])


def replay_logged(run: CapturedRun, records: np.ndarray, s: Scenario, controller: str,
                  stop_ramp_s: float, zero: np.ndarray | None = None) -> LoggedReplay:
    n = min(run.cycles, int(records.size))
    rec = records[:n]
    ctrl = scenario_controller(s, controller)
    n_ramp = ramp_cycles(stop_ramp_s, s.ts)
    xs = run.x[:n] - zero if zero is not None else run.x[:n]
    enabled = (run.control[:n] == int(ControlWord.ENABLE)) & ~run.fault[:n]
    mode = rec["mode"].astype(int)
    x, u = np.zeros((n, 4)), np.zeros(n)
    limits: tuple[float, float] | None = None
    failures = slack = 0
    x_last: np.ndarray | None = None
    u_last = u_before = 0.0
    on_before, k = False, 0
    for i in range(n):
        lim = (float(rec["lower"][i]), float(rec["upper"][i]))
        if lim != limits:  # the loop sets them at a cycle's start, enabled or not
            ctrl.set_angle_limits(*lim)
            limits = lim
        xi = xs[i] if run.valid[i] else predict(ctrl, x_last, u_last, u_before)
        ui = 0.0
        if enabled[i]:
            if not on_before:  # an enable: the loop starts the controller afresh
                failures += ctrl.counters.solver_failures
                slack += ctrl.counters.slack_steps
                ctrl.reset()
            r = float(rec["reference"][i])
            if mode[i] in FADING:
                k += 1
                ui = ramp_torque(1.0, k, n_ramp) * ctrl.step(xi, r)
                ctrl.applied(ui)
            else:
                k = 0
                ui = ctrl.step(xi, r)
        on_before = bool(enabled[i])
        x[i], u[i] = xi, ui
        x_last, u_before, u_last = xi, u_last, ui
    failures += ctrl.counters.solver_failures
    slack += ctrl.counters.slack_steps
    diff = np.abs(u - run.torque[:n])[enabled]
    agreement = TorqueAgreement(int(enabled.sum()), float(diff.max()) if diff.size else 0.0,
                                int(np.count_nonzero(diff > TORQUE_LSB)))
    lower, upper, ref = rec["lower"], rec["upper"], rec["reference"]
    live_x = rec["x"]  # the loop logged its measurement with the zeros taken off already
    return LoggedReplay(
        controller, run, int(records.size), rec["t"].copy(), ref.copy(), mode, enabled, x, u,
        rec["u"].copy(), _segments(enabled), failures, slack, agreement,
        _tracking(s, live_x, rec["valid"].astype(bool), mode, ref, lower, upper),
        _tracking(s, x, run.valid[:n], mode, ref, lower, upper))


def replay_with_log(path: Path, run: CapturedRun, setup: ReplaySetup) -> LoggedReplay:
    assert setup.cycle_log is not None
    return replay_logged(run, read_cycle_log(setup.cycle_log), setup.scenario,
                         setup.controller, setup.stop_ramp_s, setup.zero)


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def _rel(a: float | None, b: float | None) -> str:
    if a is None or b is None:
        return "-"
    if a == b:
        return "0 %"
    return f"{100 * abs(a - b) / max(abs(a), abs(b)):.3g} %"


def capture_line(run: CapturedRun) -> str:
    where = run.path if run.path is not None else "capture"
    closed = ("" if run.closed else "; never closed (its writer was killed): read to its "
              "last complete cycle")
    return (f"{where}: {run.frames} frames, {run.cycles} cycles "
            f"({'paced' if run.paced else 'lockstep'}){closed}")


def report_logged(setup: ReplaySetup, r: LoggedReplay) -> str:
    c = r.captured
    lines = [capture_line(c), *setup.notes]
    beyond = r.log_records - r.cycles
    lines.append(f"cycle log {setup.cycle_log.name if setup.cycle_log else '-'}: "
                 f"{r.log_records} cycles"
                 + (f" ({beyond} beyond the capture's last complete cycle)" if beyond > 0
                    else f" ({-beyond} fewer than the capture: replayed to the log's end)"
                    if beyond < 0 else ""))
    if not r.segments:
        lines.append(f"the drive was never enabled in these {r.cycles} cycles: nothing to "
                     "replay")
        return "\n".join(lines) + "\n"
    spans = ", ".join(f"{a}-{b - 1}" for a, b in r.segments[:6])
    more = f" and {len(r.segments) - 6} more" if len(r.segments) > 6 else ""
    lines += [
        f"replayed {r.controller} on {len(r.segments)} enabled stretch"
        f"{'es' if len(r.segments) > 1 else ''}, {int(r.enabled.sum())} cycles "
        f"(cycles {spans}{more})",
        "tracking while enabled, live (cycle log): " + ", ".join(
            f"{k} {_fmt(v)}" for k, v in r.live.items()),
        "tracking while enabled, replay (capture): " + ", ".join(
            f"{k} {_fmt(v)}" for k, v in r.replayed.items())
        + "; differences " + ", ".join(f"{k} {_rel(r.live[k], r.replayed[k])}"
                                       for k in r.live),
        f"solver failures {r.solver_failures}, slack steps {r.slack_steps}",
        f"torque agreement: max |replayed - captured| {r.agreement.max_abs_diff * 1e3:.3g} "
        f"mN m; {r.agreement.over_lsb} of {r.agreement.cycles} cycles differ by more than one "
        f"LSB ({TORQUE_LSB * 1e3:g} mN m): {100 * r.agreement.within_lsb:.2f} % agree",
    ]
    return "\n".join(lines) + "\n"


def json_logged(setup: ReplaySetup, r: LoggedReplay) -> dict[str, object]:
    c = r.captured
    return {
        "capture": str(c.path) if c.path is not None else None, "closed": c.closed,
        "sidecar": str(setup.sidecar) if setup.sidecar else None,
        "cycle_log": str(setup.cycle_log) if setup.cycle_log else None,
        "scenario": setup.scenario.name, "controller": r.controller,
        "period_s": setup.scenario.ts, "start": setup.start, "frames": c.frames,
        "cycles": r.cycles, "log_records": r.log_records,
        "segments": [list(sg) for sg in r.segments], "enabled_cycles": int(r.enabled.sum()),
        "live": r.live, "replayed": r.replayed, "solver_failures": r.solver_failures,
        "slack_steps": r.slack_steps, "agreement": r.agreement.as_dict(),
    }
