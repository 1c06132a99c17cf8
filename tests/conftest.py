"""Fixtures shared by the daemon tests (test_service.py, test_service_commands.py)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest


@pytest.fixture
def daemons() -> Iterator[list[Any]]:
    """Started daemons (test_service.Daemon), killed by PID if a test left one running."""
    started: list[Any] = []
    yield started
    for d in started:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait()
