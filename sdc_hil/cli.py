"""The `sdc-hil` command line.

Operator mistakes (bad file, bad key, bad argument) print one line and exit 2, like the tools
the lab knows; a traceback means a bug in sdc-hil.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .errors import SdcError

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
    from .bench import run_bench

    run_bench(horizons=tuple(args.horizons), json_path=args.json, out=sys.stdout)
    return 0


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
    b.set_defaults(func=cmd_bench)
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
