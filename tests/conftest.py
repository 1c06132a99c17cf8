"""Fixtures shared by the daemon and telemetry tests."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

# Hypothesis's timing checks (a slow example, slow input generation) measure the host's load,
# not the code, and fail a run on a loaded machine. The tests check behaviour; speed is the
# benchmarks' (`sdc-hil bench`).
settings.register_profile("sdc-hil", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("sdc-hil")

RERUN = Path(sys.executable).parent / "rerun"  # rerun-sdk's command line


@pytest.fixture
def daemons() -> Iterator[list[Any]]:
    """Started daemons (test_service.Daemon), killed by PID if a test left one running."""
    started: list[Any] = []
    yield started
    for d in started:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait()


@pytest.fixture(scope="session")
def rerun_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """An environment for the `rerun` command line with its own config and analytics off (it
    would otherwise send usage data off this machine)."""
    if not RERUN.exists():
        pytest.skip(f"no rerun executable at {RERUN}: pip install rerun-sdk into this venv")
    home = tmp_path_factory.mktemp("rerun-home")
    env = {**os.environ, "XDG_CONFIG_HOME": str(home / "config"),
           "XDG_DATA_HOME": str(home / "data")}
    subprocess.run([str(RERUN), "analytics", "disable"], env=env, check=True,
                   capture_output=True, timeout=60)
    return env
