"""The `sdc-hil` command line: one parser, each subcommand added by its own module.

Operator mistakes (bad file, bad key, bad argument) print one line and exit 2, like the tools
the lab knows; a traceback means a bug in sdc-hil.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

from .errors import Interrupted, SdcError

EXIT_USAGE = 2


class _Unbuilt:
    """What a subcommand that will not run gets instead of its parser: it takes every call
    (add_argument, groups, nested subcommands, set_defaults) and builds nothing."""

    def __getattr__(self, name: str) -> Callable[..., _Unbuilt]:
        return lambda *args, **kwargs: self


class _Subcommands(argparse._SubParsersAction):  # type: ignore[type-arg]
    """Subcommands of which only `only` is built in full; the others are listed in --help and
    accepted as names, but their arguments are never set up. Building all 24 parsers took
    most of a verb's start (argparse's parser and argument setup, docs/operations.md)."""

    only: str | None = None  # None: build every parser

    def add_parser(self, name: str, **kwargs: Any) -> Any:
        if self.only is None or name == self.only:
            return super().add_parser(name, **kwargs)
        if "help" in kwargs:
            self._choices_actions.append(self._ChoicesPseudoAction(name, (), kwargs["help"]))
        self._name_parser_map[name] = None  # a choice; never parsed (it is not `only`)
        return _Unbuilt()


# Which module registers each subcommand, in --help's order; tests/test_cli_start.py checks
# this against what the modules register.
MODULES = {
    "sdc_hil.experiments.cli": ("experiment", "reproduce", "bench", "demo", "replay"),
    "sdc_hil.service.cli": ("run",),
    "sdc_hil.service.command.verbs": ("status", "enable", "disable", "stop", "reset", "jog",
                                      "limits", "reference"),
    "sdc_hil.calibration.cli": ("calibrate",),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with `only`, that subcommand's in full, from its module alone (the
    others' modules are not even imported), and a name no module registers (or "") lists all
    of them by name, as --help and an invalid choice do. Each module's register(subparsers)
    adds its subcommands; their handlers import the controller stack and the daemon only
    when they run."""
    p = argparse.ArgumentParser(
        prog="sdc-hil", description="SDC-MPC hardware-in-the-loop controller for a flexible joint."
    )
    p.register("action", "parsers", _Subcommands)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    assert isinstance(sub, _Subcommands)
    sub.only = only
    owner = [m for m, names in MODULES.items() if only in names]
    for module in owner or MODULES:
        _module(module).register(sub)
    return p


def _module(name: str) -> ModuleType:
    """A command module, imported only when asked for (plain imports: tests/test_layout.py
    reads them)."""
    if name == "sdc_hil.experiments.cli":
        from sdc_hil.experiments import cli as experiments

        return experiments
    if name == "sdc_hil.service.cli":
        from sdc_hil.service import cli as service

        return service
    if name == "sdc_hil.service.command.verbs":
        from sdc_hil.service.command import verbs

        return verbs
    from sdc_hil.calibration import cli as calibrate

    return calibrate


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # The top level has no option that takes a value: the first word is the subcommand.
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(only=command or "").parse_args(argv)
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
