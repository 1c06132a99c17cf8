"""The `sdc-hil` command line: one parser, each subcommand added by its own module.

Operator mistakes (bad file, bad key, bad argument) print one line and exit 2, like the tools
the lab knows; a traceback means a bug in sdc-hil.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .errors import Interrupted, SdcError

EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    # Each module's register(subparsers) adds its subcommands, in this order in --help; their
    # handlers import the controller stack and the daemon only when they run.
    from sdc_hil.calibration import cli as calibrate
    from sdc_hil.experiments import cli as experiments
    from sdc_hil.service import cli as service
    from sdc_hil.service.command import verbs

    p = argparse.ArgumentParser(
        prog="sdc-hil", description="SDC-MPC hardware-in-the-loop controller for a flexible joint."
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    experiments.register(sub)  # experiment, reproduce, bench, demo, replay
    service.register(sub)  # run
    verbs.register(sub)  # status, enable, disable, stop, reset, jog, limits, reference
    calibrate.register(sub)  # calibrate zero | identify
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
