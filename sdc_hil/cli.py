"""The `sdc-hil` command line.

Operator mistakes (bad file, bad key, bad argument) print one line and exit 2, like the tools
the lab knows; a traceback means a bug in sdc-hil.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import SdcError

if TYPE_CHECKING:
    from .experiments.scenario import Scenario

EXIT_USAGE = 2


def _controllers(text: str) -> tuple[str, ...]:
    from .controllers import FACTORIES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in FACTORIES]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"unknown controller {bad[0] if bad else text!r}; choose from {', '.join(FACTORIES)}"
        )
    return names


def cmd_experiment(args: argparse.Namespace) -> int:
    from .experiments.experiment import as_json, print_table, run_experiment
    from .experiments.scenario import load_scenario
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
        from .experiments.plots import plot_scenario

        print(f"wrote {plot_scenario(s, results, args.plot)}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .experiments.reproduce import reproduce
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
    if args.loop:
        from .experiments.loop_bench import run_loop_bench

        run_loop_bench(seconds=args.seconds, json_path=args.json, out=sys.stdout)
        return 0
    from .bench import run_bench

    run_bench(horizons=tuple(args.horizons), json_path=args.json, out=sys.stdout)
    return 0


def _scenario(text: str) -> Scenario:
    """A scenario file, or the name of a built-in one (table2_group1, ...)."""
    from .experiments.reproduce import scenario_dir
    from .experiments.scenario import load_scenario

    path = Path(text)
    if not path.exists() and (scenario_dir() / f"{text}.yaml").exists():
        path = scenario_dir() / f"{text}.yaml"
    return load_scenario(path)


def cmd_demo(args: argparse.Namespace) -> int:
    from firmware_sim.emulator import Clock

    from .experiments.demo import run_demo

    s = _scenario(args.scenario)
    seconds = args.seconds if args.seconds is not None else s.duration
    return run_demo(s, args.controller, seconds, sys.stdout,
                    Path(args.plot) if args.plot else None,
                    Path(args.json) if args.json else None, force_virtual=args.virtual,
                    clock=Clock(args.clock))


def cmd_run(args: argparse.Namespace) -> int:
    from .daemon import BusSpec, at_period, run_daemon
    from .loop import LoopSettings

    s = _scenario(args.scenario)
    if args.period_ms is not None:
        s = at_period(s, args.period_ms / 1e3)
    settings = LoopSettings(period_s=s.ts, paced=not args.lockstep,
                            watchdog_cycles=args.watchdog_cycles,
                            lockstep_timeout_s=args.feedback_timeout_ms / 1e3)
    seconds = args.seconds if args.seconds is not None else s.duration
    bus = BusSpec(args.interface, args.channel, args.node)
    return run_daemon(s, args.controller, bus, settings, seconds, sys.stdout,
                      Path(args.json) if args.json else None)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _controller(text: str) -> str:
    names = _controllers(text)
    if len(names) != 1:
        raise argparse.ArgumentTypeError(f"expected one controller, got {text!r}")
    return names[0]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sdc-hil", description="SDC-MPC hardware-in-the-loop controller for a flexible joint."
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    e = sub.add_parser("experiment", help="run a scenario file and print its metrics")
    e.add_argument("scenario", help="scenario YAML (see config/scenarios)")
    e.add_argument("--controllers", type=_controllers, default=None,
                   help="comma-separated names (default: the scenario's list)")
    e.add_argument("--trials", type=_positive_int, default=None, help="override the trial count")
    e.add_argument("--json", metavar="OUT", help="write the metrics as JSON")
    e.add_argument("--plot", metavar="OUT.png", help="write angle/zoom/velocity plot")
    e.set_defaults(func=cmd_experiment)

    r = sub.add_parser("reproduce", help="Tables 1-3 of the paper, ablations and Figures 3-8")
    r.add_argument("--json", metavar="OUT", help="write every figure as JSON")
    r.add_argument("--plots", metavar="DIR", help="write the PNG figures into DIR")
    r.add_argument("--trials", type=_positive_int, default=None,
                   help="override the trial count (the paper averages 3)")
    r.set_defaults(func=cmd_reproduce)

    b = sub.add_parser("bench", help="controller step time against bare solvers")
    b.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    b.add_argument("--horizons", type=_positive_int, nargs="+", default=[5, 10, 20, 40],
                   metavar="N", help="horizons to measure (default 5 10 20 40)")
    b.add_argument("--loop", action="store_true",
                   help="instead: the 1 kHz loop in real time against the emulator")
    b.add_argument("--seconds", type=_positive_float, default=10.0,
                   help="with --loop: how long (default 10 s)")
    b.set_defaults(func=cmd_bench)

    d = sub.add_parser("demo", help="emulator + controller loop, Table 2 scenario at 1 kHz")
    d.add_argument("--scenario", default="table2_group1", help="file or built-in name")
    d.add_argument("--controller", type=_controller, default="sdc_mpc")
    d.add_argument("--seconds", type=_positive_float, default=None,
                   help="run time (default: the scenario's duration)")
    d.add_argument("--plot", metavar="OUT.png", default="out/demo.png")
    d.add_argument("--json", metavar="OUT", default="out/demo.json")
    d.add_argument("--virtual", action="store_true",
                   help="in-process virtual bus even where vcan0 exists")
    d.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="the emulator's plant: one period per SYNC (default) or the wall clock")
    d.set_defaults(func=cmd_demo)

    u = sub.add_parser("run", help="the controller daemon against the drive on the bus")
    u.add_argument("--scenario", required=True, help="file or built-in name: controller "
                   "settings, nominal model, limits and reference")
    u.add_argument("--controller", type=_controller, default="sdc_mpc")
    u.add_argument("--interface", default="socketcan", help="python-can interface")
    u.add_argument("--channel", default="vcan0")
    u.add_argument("--node", type=_positive_int, default=1, help="CANopen node id of the drive")
    u.add_argument("--seconds", type=_positive_float, default=None,
                   help="run time (default: the scenario's duration; SIGTERM stops earlier)")
    u.add_argument("--period-ms", type=_positive_float, default=None,
                   help="loop period (default: the scenario's ts)")
    u.add_argument("--lockstep", action="store_true",
                   help="unpaced, for an emulator in lockstep: next cycle when the last is done")
    u.add_argument("--feedback-timeout-ms", type=_positive_float, default=1000.0,
                   help="with --lockstep: how long one feedback may take")
    u.add_argument("--watchdog-cycles", type=_positive_int, default=10,
                   help="cycles without valid feedback before the safe stop (K)")
    u.add_argument("--json", metavar="OUT", help="write the run's figures as JSON")
    u.set_defaults(func=cmd_run)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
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
