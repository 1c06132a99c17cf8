"""SocketCAN tier: tests marked ``socketcan`` need a kernel ``vcan0`` and are skipped without one.

This machine's kernel (and CI's) has no CAN support; ``tools/vcan-vm`` boots a small VM that
has one. On a rig or bench PC with a normal kernel, create vcan0 directly.
"""

from __future__ import annotations

from pathlib import Path

import pytest

VCAN_CHANNEL = "vcan0"
_SYSFS = Path("/sys/class/net") / VCAN_CHANNEL
_IFF_UP = 0x1

NO_VCAN_REASON = (
    "no vcan0 here: run `tools/vcan-vm -- python -m pytest -m socketcan tests/socketcan` "
    "or create vcan0 with "
    "`modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0`"
)
VCAN_DOWN_REASON = "vcan0 exists but is down: `ip link set up vcan0`"


def _vcan_skip_reason() -> str | None:
    if not _SYSFS.exists():
        return NO_VCAN_REASON
    try:
        flags = int((_SYSFS / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return None  # cannot tell: let the test try
    return None if flags & _IFF_UP else VCAN_DOWN_REASON


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    reason = _vcan_skip_reason()
    if reason is None:
        return
    skip = pytest.mark.skip(reason=reason)
    for item in items:
        if item.get_closest_marker("socketcan") is not None:
            item.add_marker(skip)
