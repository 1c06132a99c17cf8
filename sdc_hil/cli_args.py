"""argparse `type=` converters the `sdc-hil` subcommands share: controller names and capture
paths. Each imports what it checks against only when it runs, so that building the
parser (and `sdc-hil --help`) stays fast."""

from __future__ import annotations

import argparse
from pathlib import Path


def controllers(text: str) -> tuple[str, ...]:
    """Comma-separated controller names of the registry."""
    from sdc_hil.core.registry import FACTORIES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in FACTORIES]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"unknown controller {bad[0] if bad else text!r}; choose from {', '.join(FACTORIES)}"
        )
    return names


def controller(text: str) -> str:
    names = controllers(text)
    if len(names) != 1:
        raise argparse.ArgumentTypeError(f"expected one controller, got {text!r}")
    return names[0]


def capture_path(text: str) -> Path:
    """An .asc or .blf path (python-can picks its log writer from the suffix)."""
    from sdc_hil.bus.capture import CaptureError, check_capture_path

    try:
        return check_capture_path(text)
    except CaptureError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
