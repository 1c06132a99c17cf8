"""`sdc-hil experiment | reproduce | bench | demo | replay`: the offline and emulated runs.

Building the parsers imports nothing of the controller stack; each handler imports what it runs.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from sdc_hil.cli_args import capture_path, controller, controllers
from sdc_hil.errors import SdcError
from sdc_hil.schema.argtypes import (
    duration,
    float_in,
    int_in,
    node_id,
    non_negative_float,
    output_path,
    period,
    positive_int,
    stop_ramp,
)
from sdc_hil.schema.controller import Estimator

MAX_RECORDED_S = 3600.0  # demo and bench --loop keep every cycle: an hour at 1 kHz is 3.6e6

if TYPE_CHECKING:
    from sdc_hil.bus.site import EmulatorSite
    from sdc_hil.schema.scenario import Scenario


def cmd_experiment(args: argparse.Namespace) -> int:
    from sdc_hil.fileio import write_json_atomic
    from sdc_hil.schema.scenario import find_scenario

    from .experiment import as_json, print_table, run_experiment

    s = find_scenario(args.scenario)
    if args.trials:
        s = replace(s, trials=args.trials)
    results = run_experiment(s, args.controllers)
    print_table(s, results, sys.stdout)
    if args.json:
        write_json_atomic(args.json, as_json(s, results))
        print(f"wrote {args.json}")
    if args.plot:
        from .plots import plot_scenario

        print(f"wrote {plot_scenario(s, results, args.plot)}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from sdc_hil.fileio import write_json_atomic

    from .reproduce import reproduce

    plots = Path(args.plots) if args.plots else None
    report = reproduce(sys.stdout, plots=plots, trials=args.trials)
    if args.json:
        write_json_atomic(args.json, report)
        print(f"wrote {args.json}")
    if plots is not None:
        print(f"wrote plots to {plots}/")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.loop and args.passes is not None:
        raise SdcError("bench: --passes is for the solver bench, not --loop (one real-time run)")
    if args.loop and args.estimator is not None:
        raise SdcError("bench: --estimator is for the solver bench, not --loop")
    if args.cli:
        if args.loop or args.passes is not None:
            raise SdcError("bench: --cli times the command line alone, without --loop or "
                           "--passes")
        from .cli_bench import RUNS, run_cli_bench

        run_cli_bench(runs=args.runs or RUNS, json_path=args.json, out=sys.stdout)
        return 0
    if args.loop:
        from .loop_bench import run_loop_bench

        site, realtime = _live_host(args.virtual)
        run_loop_bench(sys.stdout, site, realtime, seconds=args.seconds,
                       rates=tuple(args.rates),
                       json_path=Path(args.json) if args.json else None)
        return 0
    from .bench import PASSES, run_bench

    scenario = None
    if args.scenario is not None:  # a file, or a built-in scenario's name
        path = Path(args.scenario)
        from sdc_hil.schema.scenario import scenario_dir

        scenario = path if path.exists() else scenario_dir() / f"{args.scenario}.yaml"
    run_bench(horizons=tuple(args.horizons), json_path=args.json, out=sys.stdout,
              passes=args.passes or PASSES, scenario=scenario,
              estimator_=Estimator(args.estimator) if args.estimator else None)
    return 0


# SCHED_FIFO for the live runs, as the daemon's unit gives a rig's loop; below the daemon's 80.
LIVE_FIFO_PRIORITY = 50


def _live_host(in_process_only: bool) -> tuple[EmulatorSite, str]:
    """Where the emulator runs, and the real-time scheduling, for a live run (demo, bench
    --loop). Both are per thread: taken here, before any thread or the emulator starts, so
    those inherit them."""
    from sdc_hil.bus.site import place_emulator
    from sdc_hil.runtime.realtime import RealtimeSettings, apply

    site = place_emulator(in_process_only=in_process_only)
    return site, apply(RealtimeSettings(fifo_priority=LIVE_FIFO_PRIORITY)).summary()


def cmd_demo(args: argparse.Namespace) -> int:
    from firmware_sim.emulator import Clock
    from sdc_hil.schema.scenario import find_scenario

    from .demo import DEMO_WATCHDOG_CYCLES, run_demo

    s = _with_drive(find_scenario(args.scenario), args, "demo")
    note = None
    if args.period_s is not None:
        tuned_ts = s.ts
        try:
            s = replace(s, ts=args.period_s)
        except ValueError as exc:
            raise SdcError(f"demo: --period-s: {exc}") from None
        if not math.isclose(s.ts, tuned_ts):
            note = _tuning_note(s.name, tuned_ts, s.ts)
    if args.clock == "realtime" and s.drive.latency_s > 0:
        raise SdcError("demo: --latency-s places a command in a lockstep period; under "
                       "--clock realtime the command lands when it arrives")
    seconds = args.seconds if args.seconds is not None else s.duration
    site, realtime = _live_host(args.virtual)
    return run_demo(s, args.controller, seconds, sys.stdout,
                    Path(args.plot) if args.plot else None,
                    Path(args.json) if args.json else None,
                    site=site, realtime=realtime,
                    clock=Clock(args.clock), capture=args.capture,
                    watchdog_cycles=args.watchdog_cycles or DEMO_WATCHDOG_CYCLES, note=note)


def _tuning_note(name: str, tuned_ts: float, ts: float) -> str:
    """A scenario's weights are tuned for its own period: said when --period-s changes it (the
    paper's tuning, one period late at 2 ms, limit-cycles: docs/controller.md, item 15)."""
    from sdc_hil.schema.scenario import scenario_dir

    rate = f"{1 / ts:g}"
    note = (f"note: {name}'s controller is tuned at {1 / tuned_ts:g} Hz; at {rate} Hz the same "
            "weights make another controller")
    variant = scenario_dir() / f"{name}_{rate}hz.yaml"
    if variant.exists():
        note += f" (tuned for {rate} Hz: --scenario {variant.stem})"
    return note


def _with_drive(s: Scenario, args: argparse.Namespace, command: str) -> Scenario:
    """The scenario with --drive / --latency-s in place of its `drive:` keys, where given."""
    from sdc_hil.schema.drive import Application, DriveTiming

    application = Application(args.drive) if args.drive is not None else s.drive.application
    latency = (args.latency_s if args.latency_s is not None
               else 0.0 if application is Application.SYNCHRONOUS else s.drive.latency_s)
    try:  # a latency with a synchronous drive, or beyond the period
        return replace(s, drive=DriveTiming(application, latency))
    except ValueError as exc:
        raise SdcError(f"{command}: {exc}") from None


def add_drive_flags(p: argparse.ArgumentParser, default: str | None = None) -> None:
    p.add_argument("--drive", choices=("on_receipt", "synchronous"), default=default,
                   help="when the drive applies a torque: when it arrives, or at the next "
                   "SYNC, one period late (CiA 402 cyclic synchronous torque); the controller "
                   "predicts with that delay (default: "
                   + (default or "the scenario's drive, on_receipt") + ")")
    p.add_argument("--latency-s", type=non_negative_float, default=None, metavar="S",
                   help="on_receipt under the lockstep clock: where in the period the torque "
                   "lands (default: the scenario's, 0)")


def cmd_replay(args: argparse.Namespace) -> int:
    import numpy as np

    from sdc_hil.bus.frames import ControlWord, FrameIds
    from sdc_hil.fileio import write_json_atomic

    from .replay import Timing, as_json, read_capture, replay, replay_metrics, report
    from .replay_run import (
        capture_line,
        check_period,
        json_logged,
        replay_setup,
        replay_with_log,
        report_logged,
    )

    setup = replay_setup(args.capture, scenario=args.scenario, controller=args.controller,
                         period_s=args.period_s, drive=args.drive, latency_s=args.latency_s,
                         stop_ramp_s=args.stop_ramp_s, node_id=args.node,
                         use_sidecar=not args.no_sidecar)
    run = read_capture(args.capture, FrameIds(setup.node_id))
    out: dict[str, object]
    if setup.cycle_log is not None:  # a daemon's run: its references and modes logged
        logged = replay_with_log(args.capture, run, setup)
        sys.stdout.write(report_logged(setup, logged))
        out = json_logged(setup, logged)
    else:
        if setup.sidecar is None and args.period_s is None:
            check_period(run, setup.scenario, args.capture)
        s = setup.scenario
        r = replay(run, s, setup.controller, Timing(args.timing), setup.stop_ramp_s)
        if r.steps == 0:
            enabled = int(np.count_nonzero(run.control == int(ControlWord.ENABLE)))
            if enabled == 0:  # a start: disabled daemon nobody enabled
                sys.stdout.write(capture_line(run) + "\n" + "\n".join(setup.notes) + "\n"
                                 f"the drive was never enabled in these {run.cycles} cycles: "
                                 "nothing to replay\n")
                return 0
            raise SdcError(f"{args.capture}: the drive was disabled at first and enabled "
                           f"later (an operator's run): the references it followed are in "
                           f"the cycle log beside the capture "
                           f"({args.capture.with_suffix('.cycles').name}), which is missing")
        metrics = replay_metrics(s, r)
        sys.stdout.write("\n".join(setup.notes) + "\n" + report(s, r, metrics))
        if not run.closed:
            sys.stdout.write("the capture was never closed (its writer was killed): replayed "
                             "to its last complete cycle\n")
        out = as_json(s, r, metrics)
    if args.json:
        write_json_atomic(args.json, out)
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add experiment, reproduce, bench, demo and replay to the `sdc-hil` subcommands."""
    e = sub.add_parser("experiment", help="run a scenario file and print its metrics")
    e.add_argument("scenario", help="scenario file, or a built-in name (table2_group1, ...)")
    e.add_argument("--controllers", type=controllers, default=None,
                   help="comma-separated names (default: the scenario's list)")
    e.add_argument("--trials", type=positive_int, default=None, help="override the trial count")
    e.add_argument("--json", type=output_path, metavar="OUT", help="write the metrics as JSON")
    e.add_argument("--plot", type=output_path, metavar="OUT.png",
                   help="write angle/zoom/velocity plot")
    e.set_defaults(func=cmd_experiment)

    r = sub.add_parser("reproduce", help="Tables 1-3 of the paper, ablations and Figures 3-8")
    r.add_argument("--json", type=output_path, metavar="OUT", help="write every figure as JSON")
    r.add_argument("--plots", metavar="DIR", help="write the PNG figures into DIR")
    r.add_argument("--trials", type=positive_int, default=None,
                   help="override the trial count (the paper averages 3)")
    r.set_defaults(func=cmd_reproduce)

    b = sub.add_parser("bench", help="controller step time against bare solvers")
    b.add_argument("--json", type=output_path, metavar="OUT", help="write the figures as JSON")
    b.add_argument("--horizons", type=positive_int, nargs="+", default=[5, 10, 20, 40],
                   metavar="N", help="horizons to measure (default 5 10 20 40)")
    b.add_argument("--passes", type=positive_int, default=None, metavar="K",
                   help="timed passes over the same steps; each step's best is kept (default 5)")
    b.add_argument("--scenario", metavar="FILE|NAME", default=None,
                   help="the closed loop to time (default table1_limit_0.50; link_gear1 "
                        "for the link-side rows)")
    b.add_argument("--estimator", choices=[e.value for e in Estimator], default=None,
                   help="the benched SDC-MPC's estimator: dob (the Table 1 scenario's) or "
                        "kalman (positions only)")
    b.add_argument("--loop", action="store_true",
                   help="instead: the loop in real time against the emulator (1 and 2 kHz)")
    b.add_argument("--seconds", type=duration(MAX_RECORDED_S), default=10.0,
                   help="with --loop: how long at each rate (default 10 s)")
    b.add_argument("--rates", type=float_in(1.0, 1e4, "Hz"), nargs="+", default=[1000.0, 2000.0],
                   metavar="HZ", help="with --loop: loop rates (default 1000 2000)")
    b.add_argument("--virtual", action="store_true",
                   help="with --loop: the emulator in this process, even where it could run "
                   "in its own")
    b.add_argument("--cli", action="store_true",
                   help="instead: each operator verb's start-to-exit time, no daemon running")
    b.add_argument("--runs", type=int_in(1, 1000, "runs"), default=None, metavar="N",
                   help="with --cli: runs of each verb (default 10)")
    b.set_defaults(func=cmd_bench)

    d = sub.add_parser("demo", help="emulator + controller loop, Table 2 scenario at 1 kHz")
    d.add_argument("--scenario", default="table2_group1", help="file or built-in name")
    d.add_argument("--controller", type=controller, default="sdc_mpc")
    d.add_argument("--seconds", type=duration(MAX_RECORDED_S), default=None,
                   help="run time (default: the scenario's duration)")
    d.add_argument("--period-s", type=period, default=None, metavar="S",
                   help="sampling period (default: the scenario's ts, 0.001)")
    d.add_argument("--plot", type=output_path, metavar="OUT.png", default="out/demo.png")
    d.add_argument("--json", type=output_path, metavar="OUT", default="out/demo.json")
    d.add_argument("--virtual", action="store_true",
                   help="the emulator in this process on python-can's virtual bus, even where "
                   "vcan0 or a private network namespace is available")
    d.add_argument("--clock", choices=("lockstep", "realtime"), default="realtime",
                   help="the emulator's plant: the wall clock (default, as a rig) or exactly "
                   "one period per SYNC")
    add_drive_flags(d, default="synchronous")
    d.add_argument("--watchdog-cycles", type=positive_int, default=None, metavar="K",
                   help="cycles without valid feedback before the safe stop (default 50: an "
                   "emulator sharing this process stalls for tens of ms now and then)")
    d.add_argument("--capture", type=capture_path, default=None, metavar="OUT.blf|OUT.asc",
                   help="write every CAN frame of the controller's bus (python-can's BLF or "
                   "ASC writer, by the suffix); `sdc-hil replay` re-runs the controller on it")
    d.set_defaults(func=cmd_demo)

    y = sub.add_parser("replay", help="re-run the controller offline on a CAN capture and "
                       "report the metrics of `experiment` on the measured angles")
    y.add_argument("capture", type=Path, metavar="CAPTURE",
                   help="an .asc or .blf capture (demo/run --capture, or any CAN logger's)")
    y.add_argument("--scenario", default=None,
                   help="file or built-in name: the live run's (default: the sidecar's, "
                   "else table2_group1)")
    y.add_argument("--controller", type=controller, default=None,
                   help="default: the sidecar's, else sdc_mpc")
    y.add_argument("--node", type=node_id, default=None,
                   help="CANopen node id of the drive (default: the sidecar's, else 1)")
    y.add_argument("--period-s", type=period, default=None, metavar="S",
                   help="the live run's period (default: the sidecar's, else the scenario's)")
    y.add_argument("--timing", choices=("auto", "cycles", "capture"), default="auto",
                   help="without a cycle log, cycle times: i*Ts (cycles), the period index "
                   "from the SYNC timestamps (capture), or lockstep runs by cycles and paced "
                   "by capture (auto, the default)")
    y.add_argument("--stop-ramp-s", type=stop_ramp, default=None, metavar="S",
                   help="the live run's stop ramp (default: the sidecar's, else 0.2)")
    add_drive_flags(y)  # the live run's: the controller predicts with its delay
    y.add_argument("--no-sidecar", action="store_true",
                   help="ignore CAPTURE.json and CAPTURE.cycles beside the capture (the "
                   "daemon's settings and cycle log): the scenario's settings and reference")
    y.add_argument("--json", type=output_path, metavar="OUT",
                   help="write the metrics and agreement as JSON")
    y.set_defaults(func=cmd_replay)
