"""Where the drive emulator runs, chosen the same way by `demo`, `bench --loop`, `run --emulate`
and the tests that measure the loop:

1. its own process on SocketCAN `vcan0`, where the kernel has it (as on a rig);
2. otherwise, as root, its own process in a private network namespace, the two ends on
   python-can's `udp_multicast` over `lo` (netns.py; no frame can leave the machine);
3. otherwise in this process on python-can's virtual bus, where the two ends share one
   interpreter lock, so timing figures say little about a rig.

Each choice comes with the line the command prints first.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from enum import Enum

from sdc_hil.errors import BusError

from .multicast import Multicast
from .netns import enter_private_network, why_not_private_network
from .session import BusChannel, InProcess, Transport

VCAN = "vcan0"


class Where(Enum):
    SOCKETCAN = "socketcan"
    NAMESPACE = "namespace"
    IN_PROCESS = "in_process"


@dataclass(frozen=True)
class EmulatorSite:
    where: Where
    transport: Transport
    line: str  # what the command says first


def vcan_available(channel: str = VCAN) -> bool:
    return os.path.exists(f"/sys/class/net/{channel}")


def in_process(reason: str) -> EmulatorSite:
    return EmulatorSite(Where.IN_PROCESS, InProcess(),
                        f"drive emulator: in this process on python-can's virtual bus ({reason}); "
                        "WARNING: both ends share one interpreter lock, so timing figures are "
                        "not meaningful for a rig")


def place_emulator(*, in_process_only: bool = False,
                   why_in_process: str | None = None) -> EmulatorSite:
    """The first site of the module's list this host allows (in this process when asked
    for, or for `why_in_process`). With a namespace, this thread has entered it: call before
    starting the threads and processes that should be in it."""
    if in_process_only:
        return in_process("asked for")
    if why_in_process is not None:
        return in_process(why_in_process)
    if vcan_available():
        return EmulatorSite(Where.SOCKETCAN, BusChannel("socketcan", VCAN),
                            f"drive emulator: its own process on SocketCAN {VCAN}")
    reason = why_not_private_network()
    if reason is None:
        try:
            enter_private_network()
        except BusError as exc:
            reason = str(exc)
        else:
            m = Multicast()
            return EmulatorSite(Where.NAMESPACE, m,
                                "drive emulator: its own process, in a private network "
                                "namespace (only lo) on python-can's udp_multicast "
                                f"{m.channel}:{m.port}")
    return in_process(f"no {VCAN}, and no private network namespace: {reason}")
