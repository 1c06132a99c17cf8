"""python-can's `udp_multicast` interface as a CAN bus between two processes on one host.

Both ends join one IPv4 group on `lo` of a private network namespace (netns.py makes it), so
no frame can leave the machine. Unlike a CAN controller, a multicast socket hears its own
frames; on CAN each identifier has one producer (CANopen's connection set), so a frame on an
identifier this end has sent is its own echo and is dropped before any listener sees it.
Used by the controller's end (session.py) and by `python -m firmware_sim`.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass
from typing import Any, ClassVar

import can
from can.interfaces.udp_multicast import UdpMulticastBus

from sdc_hil.errors import BusError

GROUP = "239.74.163.2"  # IPv4 administratively scoped; the IPv6 default did not deliver on lo
PORT = 43113  # python-can's default


def interfaces() -> list[str]:
    """The network interfaces of the calling thread's namespace."""
    return sorted(name for _, name in socket.if_nameindex())


class LoopbackMulticastBus(UdpMulticastBus):  # type: ignore[misc]
    """A udp_multicast bus that drops the echo of its own frames (see the module's doc).

    Refuses to open where the namespace has an interface besides `lo`: its datagrams could
    leave the machine there."""

    def __init__(self, channel: str = GROUP, port: int = PORT, **kwargs: Any) -> None:
        found = interfaces()
        if found != ["lo"]:
            raise can.CanInitializationError(
                f"udp_multicast only in a private network namespace with nothing but lo; "
                f"this one has {', '.join(found)}")
        super().__init__(channel=channel, port=port, **kwargs)
        self._sent: set[int] = set()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._sent.add(msg.arbitration_id)
        super().send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg, filtered = super()._recv_internal(timeout)
        while msg is not None and msg.arbitration_id in self._sent:
            # Our own frame, looped back by the kernel: skipped in this call, so that None
            # from recv(0) means nothing is waiting (the emulator drains a backlog that way).
            msg, filtered = super()._recv_internal(0.0)
        return msg, filtered


@dataclass(frozen=True)
class Multicast:
    """DriveSession's transport for one end of a LoopbackMulticastBus."""

    channel: str = GROUP
    port: int = PORT
    interface: ClassVar[str] = "udp_multicast"

    def open(self) -> can.BusABC:
        try:
            return LoopbackMulticastBus(self.channel, self.port)
        except (can.CanError, OSError, ImportError, RuntimeError) as exc:  # msgpack missing
            raise BusError(f"cannot open udp_multicast {self.channel}:{self.port}: {exc}") from exc

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}:{self.port}"
