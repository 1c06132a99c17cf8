"""The `sdc-hil` command line.

Operator mistakes (bad file, bad key, bad argument) print one line and exit 2, like the tools
the lab knows; a traceback means a bug in sdc-hil.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sdc_hil.schema.argtypes import node_id, non_negative_float, positive_float, positive_int

from .errors import SdcError

if TYPE_CHECKING:
    from sdc_hil.schema.scenario import Scenario
    from sdc_hil.service.config import ServiceConfig

EXIT_USAGE = 2


def _controllers(text: str) -> tuple[str, ...]:
    from sdc_hil.core.registry import FACTORIES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in FACTORIES]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"unknown controller {bad[0] if bad else text!r}; choose from {', '.join(FACTORIES)}"
        )
    return names


def cmd_experiment(args: argparse.Namespace) -> int:
    from sdc_hil.experiments.experiment import as_json, print_table, run_experiment
    from sdc_hil.schema.scenario import load_scenario

    from .fileio import write_json_atomic

    s = load_scenario(args.scenario)
    if args.trials:
        from dataclasses import replace

        s = replace(s, trials=args.trials)
    results = run_experiment(s, args.controllers)
    print_table(s, results, sys.stdout)
    if args.json:
        write_json_atomic(args.json, as_json(s, results))
        print(f"wrote {args.json}")
    if args.plot:
        from sdc_hil.experiments.plots import plot_scenario

        print(f"wrote {plot_scenario(s, results, args.plot)}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from sdc_hil.experiments.reproduce import reproduce

    from .fileio import write_json_atomic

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
    if args.loop:
        from sdc_hil.experiments.loop_bench import run_loop_bench

        run_loop_bench(seconds=args.seconds, json_path=args.json, out=sys.stdout)
        return 0
    from sdc_hil.experiments.bench import PASSES, run_bench

    run_bench(horizons=tuple(args.horizons), json_path=args.json, out=sys.stdout,
              passes=args.passes or PASSES)
    return 0


def _scenario(text: str) -> Scenario:
    from sdc_hil.schema.scenario import find_scenario

    return find_scenario(text)


def cmd_demo(args: argparse.Namespace) -> int:
    from firmware_sim.emulator import Clock
    from sdc_hil.experiments.demo import run_demo

    s = _scenario(args.scenario)
    seconds = args.seconds if args.seconds is not None else s.duration
    return run_demo(s, args.controller, seconds, sys.stdout,
                    Path(args.plot) if args.plot else None,
                    Path(args.json) if args.json else None, force_virtual=args.virtual,
                    clock=Clock(args.clock), capture=args.capture)


def cmd_replay(args: argparse.Namespace) -> int:
    from sdc_hil.bus.frames import FrameIds
    from sdc_hil.experiments.replay import Timing, as_json, replay_capture, replay_metrics, report

    from .fileio import write_json_atomic

    s = _scenario(args.scenario)
    r = replay_capture(args.capture, s, args.controller, ids=FrameIds(args.node),
                       timing=Timing(args.timing), stop_ramp_s=args.stop_ramp_s)
    metrics = replay_metrics(s, r)
    sys.stdout.write(report(s, r, metrics))
    if args.json:
        write_json_atomic(args.json, as_json(s, r, metrics))
        print(f"wrote {args.json}")
    return 0


def _service_config(args: argparse.Namespace) -> ServiceConfig:
    """The configuration file's settings (or, without one, a scenario run), with every flag
    given on the command line in place of its key."""
    from dataclasses import replace

    from sdc_hil.service.config import ServiceConfig, SocketSettings, Start, load_service_config

    def given(**kw: Any) -> dict[str, Any]:  # None: not on the command line
        return {k: v for k, v in kw.items() if v is not None}

    if args.config is not None:
        cfg = load_service_config(args.config)
        cfg = replace(cfg, **given(scenario=args.scenario))
    elif args.scenario is not None:
        # A scenario named on the command line is asked to run: enabled from the start, for
        # the scenario's duration unless --seconds says otherwise.
        cfg = ServiceConfig(scenario=args.scenario, start=Start.SCENARIO,
                            seconds=_scenario(args.scenario).duration)
    else:
        raise SdcError("run: give --config FILE (see config/daemon.yaml) or --scenario NAME")
    return replace(
        cfg, **given(controller=args.controller, seconds=args.seconds, json=args.json,
                     calibration=args.calibration,
                     start=Start(args.start) if args.start else None),
        bus=replace(cfg.bus, **given(interface=args.interface, channel=args.channel,
                                     node_id=args.node)),
        loop=replace(cfg.loop, **given(
            period_s=args.period_s, lockstep=args.lockstep,
            lockstep_timeout_s=args.lockstep_timeout_s, watchdog_cycles=args.watchdog_cycles,
            startup_timeout_s=args.startup_timeout_s, stop_ramp_s=args.stop_ramp_s)),
        realtime=replace(cfg.realtime, **given(
            fifo_priority=args.sched_fifo, cpus=args.cpu, mlockall=args.mlockall,
            freeze_gc=args.freeze_gc)),
        socket=replace(cfg.socket or SocketSettings(), path=args.socket) if args.socket
        else cfg.socket,
        recording=replace(cfg.recording, **given(
            rrd=args.record, live=args.live, summary_png=args.summary,
            capture=str(args.capture) if args.capture else None)),
    )


def cmd_run(args: argparse.Namespace) -> int:
    from sdc_hil.service.daemon import ServiceOptions, run_daemon

    options = ServiceOptions(
        emulate=args.emulate, emulate_trace=Path(args.emulate_trace) if args.emulate_trace
        else None, emulate_watchdog_s=args.emulate_watchdog_ms / 1e3
        if args.emulate_watchdog_ms is not None else None, stall_after_s=args.stall_after)
    return run_daemon(_service_config(args), sys.stdout, options)



def _controller(text: str) -> str:
    names = _controllers(text)
    if len(names) != 1:
        raise argparse.ArgumentTypeError(f"expected one controller, got {text!r}")
    return names[0]



def _fifo_priority(text: str) -> int:
    import os

    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    value = positive_int(text)
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"SCHED_FIFO priority must lie in {lo}..{hi}, "
                                         f"got {value}")
    return value


def _cpus(text: str) -> tuple[int, ...]:
    try:
        cpus = tuple(sorted({int(c) for c in text.split(",") if c.strip()}))
    except ValueError:
        cpus = ()
    if not cpus or cpus[0] < 0:
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 1 or 2,3, got {text!r}")
    return cpus



def _capture_path(text: str) -> Path:
    """An .asc or .blf path (python-can picks its log writer from the suffix)."""
    from sdc_hil.bus.capture import CaptureError, check_capture_path

    try:
        return check_capture_path(text)
    except CaptureError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sdc-hil", description="SDC-MPC hardware-in-the-loop controller for a flexible joint."
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    e = sub.add_parser("experiment", help="run a scenario file and print its metrics")
    e.add_argument("scenario", help="scenario YAML (see config/scenarios)")
    e.add_argument("--controllers", type=_controllers, default=None,
                   help="comma-separated names (default: the scenario's list)")
    e.add_argument("--trials", type=positive_int, default=None, help="override the trial count")
    e.add_argument("--json", metavar="OUT", help="write the metrics as JSON")
    e.add_argument("--plot", metavar="OUT.png", help="write angle/zoom/velocity plot")
    e.set_defaults(func=cmd_experiment)

    r = sub.add_parser("reproduce", help="Tables 1-3 of the paper, ablations and Figures 3-8")
    r.add_argument("--json", metavar="OUT", help="write every figure as JSON")
    r.add_argument("--plots", metavar="DIR", help="write the PNG figures into DIR")
    r.add_argument("--trials", type=positive_int, default=None,
                   help="override the trial count (the paper averages 3)")
    r.set_defaults(func=cmd_reproduce)

    b = sub.add_parser("bench", help="controller step time against bare solvers")
    b.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    b.add_argument("--horizons", type=positive_int, nargs="+", default=[5, 10, 20, 40],
                   metavar="N", help="horizons to measure (default 5 10 20 40)")
    b.add_argument("--passes", type=positive_int, default=None, metavar="K",
                   help="timed passes over the same steps; each step's best is kept (default 5)")
    b.add_argument("--loop", action="store_true",
                   help="instead: the 1 kHz loop in real time against the emulator")
    b.add_argument("--seconds", type=positive_float, default=10.0,
                   help="with --loop: how long (default 10 s)")
    b.set_defaults(func=cmd_bench)

    d = sub.add_parser("demo", help="emulator + controller loop, Table 2 scenario at 1 kHz")
    d.add_argument("--scenario", default="table2_group1", help="file or built-in name")
    d.add_argument("--controller", type=_controller, default="sdc_mpc")
    d.add_argument("--seconds", type=positive_float, default=None,
                   help="run time (default: the scenario's duration)")
    d.add_argument("--plot", metavar="OUT.png", default="out/demo.png")
    d.add_argument("--json", metavar="OUT", default="out/demo.json")
    d.add_argument("--virtual", action="store_true",
                   help="in-process virtual bus even where vcan0 exists")
    d.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="the emulator's plant: one period per SYNC (default) or the wall clock")
    d.add_argument("--capture", type=_capture_path, default=None, metavar="OUT.blf|OUT.asc",
                   help="write every CAN frame of the controller's bus (python-can's BLF or "
                   "ASC writer, by the suffix); `sdc-hil replay` re-runs the controller on it")
    d.set_defaults(func=cmd_demo)

    y = sub.add_parser("replay", help="re-run the controller offline on a CAN capture and "
                       "report the metrics of `experiment` on the measured angles")
    y.add_argument("capture", type=Path, metavar="CAPTURE",
                   help="an .asc or .blf capture (demo/run --capture, or any CAN logger's)")
    y.add_argument("--scenario", default="table2_group1",
                   help="file or built-in name: the live run's (default table2_group1)")
    y.add_argument("--controller", type=_controller, default="sdc_mpc")
    y.add_argument("--node", type=node_id, default=1, help="CANopen node id of the drive")
    y.add_argument("--timing", choices=("auto", "cycles", "capture"), default="auto",
                   help="cycle times: i*Ts (cycles), the period index from the SYNC "
                   "timestamps (capture), or lockstep runs by cycles and paced by capture "
                   "(auto, the default)")
    y.add_argument("--stop-ramp-s", type=float, default=0.2, metavar="S",
                   help="the live run's stop ramp (`run --stop-ramp-s`, default 0.2)")
    y.add_argument("--json", metavar="OUT", help="write the metrics and agreement as JSON")
    y.set_defaults(func=cmd_replay)

    u = sub.add_parser("run", help="the controller daemon against the drive on the bus",
                       description="Flags override the keys of --config FILE.")
    u.add_argument("--config", metavar="FILE", help="daemon configuration (config/daemon.yaml)")
    u.add_argument("--scenario", help="file or built-in name: controller settings, nominal "
                   "model, limits and reference (without --config: run it, enabled at once)")
    u.add_argument("--controller", type=_controller, default=None, help="default sdc_mpc")
    u.add_argument("--start", choices=("disabled", "scenario"), default=None,
                   help="disabled: wait for `sdc-hil enable` (the --config default); scenario: "
                   "follow the scenario's reference at once")
    u.add_argument("--interface", default=None, help="python-can interface (socketcan)")
    u.add_argument("--channel", default=None, help="CAN channel (vcan0)")
    u.add_argument("--node", type=node_id, default=None, help="CANopen node id (1)")
    u.add_argument("--seconds", type=positive_float, default=None,
                   help="run time (--config default: until stopped; with --scenario: its "
                   "duration)")
    u.add_argument("--period-s", type=positive_float, default=None, metavar="S",
                   help="loop period (default: the scenario's ts)")
    u.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=None,
                   help="unpaced, for an emulator in lockstep: next cycle when the last is done")
    u.add_argument("--lockstep-timeout-s", type=positive_float, default=None, metavar="S",
                   help="with --lockstep: how long one feedback may take (1)")
    u.add_argument("--watchdog-cycles", type=positive_int, default=None,
                   help="cycles without valid feedback before the safe stop (K, 10)")
    u.add_argument("--startup-timeout-s", type=positive_float, default=None, metavar="S",
                   help="the drive must answer within S s of starting (5)")
    u.add_argument("--stop-ramp-s", type=non_negative_float, default=None, metavar="S",
                   help="on SIGTERM/SIGINT or disable: torque to zero over S s (0.2; a second "
                   "signal disables at once)")
    u.add_argument("--calibration", metavar="FILE",
                   help="nominal model and encoder zeros from `sdc-hil calibrate`")
    u.add_argument("--socket", metavar="PATH", help="command socket (status, enable, jog, ...)")
    u.add_argument("--json", metavar="OUT", help="write the run's figures as JSON")
    u.add_argument("--verbose", "-v", action="store_true", help="debug logging")
    tm = u.add_argument_group("telemetry")
    tm.add_argument("--record", metavar="OUT.rrd", help="Rerun recording of every cycle")
    tm.add_argument("--live", metavar="URL", help="stream to a Rerun viewer instead (e.g. "
                    "rerun+http://127.0.0.1:9876/proxy, or 'spawn')")
    tm.add_argument("--summary", metavar="OUT.png", help="summary plot at the end of the run")
    tm.add_argument("--capture", type=_capture_path, default=None, metavar="OUT.blf|OUT.asc",
                    help="every CAN frame of the bus (python-can's BLF or ASC writer)")
    rt = u.add_argument_group("real time (each applied when permitted, else a warning)")
    rt.add_argument("--sched-fifo", type=_fifo_priority, default=None, metavar="PRIO",
                    help="SCHED_FIFO at this priority (1..99)")
    rt.add_argument("--cpu", type=_cpus, default=None, metavar="N[,M]",
                    help="pin the loop to these CPUs")
    rt.add_argument("--mlockall", action=argparse.BooleanOptionalAction, default=None,
                    help="lock all current and future memory (no page faults in the loop)")
    rt.add_argument("--freeze-gc", action=argparse.BooleanOptionalAction, default=None,
                    help="no garbage collection at all during the loop (setup's objects "
                    "are frozen out of it in any case: a full collection over them took "
                    "36-55 ms, past the drive's 50 ms command watchdog)")
    em = u.add_argument_group("without a drive")
    em.add_argument("--emulate", action="store_true",
                    help="run firmware_sim's drive emulator in this process on a virtual bus "
                    "(replaces --interface/--channel)")
    em.add_argument("--emulate-trace", metavar="OUT.npz",
                    help="with --emulate: write the emulated rig's true trace at exit")
    em.add_argument("--emulate-watchdog-ms", type=positive_float, default=None, metavar="MS",
                    help="with --emulate: the emulated drive's command watchdog (default: the "
                    "rig's, 50 ms; sharing this process, it trips on a loaded machine)")
    # Testing only: the controller step hangs after S s, so the loop stops pinging the
    # watchdog (tests/test_service.py). Not for operators, hence hidden.
    u.add_argument("--stall-after", type=positive_float, default=None, help=argparse.SUPPRESS)
    u.set_defaults(func=cmd_run)

    from sdc_hil.calibration.cli import register as register_calibrate
    from sdc_hil.service.command.verbs import register as register_verbs

    register_verbs(sub)  # status, enable, disable, stop, reset, jog, limits, reference
    register_calibrate(sub)  # calibrate zero | identify
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "run":
        from sdc_hil.service.logs import setup_logging

        setup_logging(verbose=args.verbose)
    from sdc_hil.runtime.foreground import Interrupted

    try:
        return int(args.func(args))
    except Interrupted as exc:
        print(f"sdc-hil: {exc}", file=sys.stderr)
        return 130
    except SdcError as exc:
        print(f"sdc-hil: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sdc-hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
