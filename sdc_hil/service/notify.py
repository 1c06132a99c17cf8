"""The systemd `Type=notify` protocol, spoken directly (sd_notify(3); no dependency needed).

A notification is one datagram of newline-separated ``KEY=VALUE`` lines sent to the unix socket
named by ``$NOTIFY_SOCKET``; a name starting with ``@`` is in the abstract namespace. Outside
systemd the variable is unset and every call is a no-op, so the daemon calls these
unconditionally.

Sending never blocks and never raises: the control loop pings the watchdog from its own cycle,
and a service manager that is slow to read must not stall it (a full socket drops the datagram,
counted in `dropped`).

The watchdog: systemd passes ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, the process meant) when
the unit has ``WatchdogSec=``; sd_watchdog_enabled(3) asks for a ping at half of it, which
:class:`WatchdogPinger` does from wherever it is ticked.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


def _address(name: str) -> str | bytes:
    if name.startswith("@"):  # abstract namespace: a leading NUL byte, no file
        return b"\0" + name[1:].encode()
    return name


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout (s) systemd set for this process, or None (no watchdog for us)."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    try:
        if pid and int(pid) != os.getpid():  # meant for another process (our parent, say)
            return None
        value = int(usec)
    except ValueError:
        log.warning("ignoring malformed WATCHDOG_USEC=%r / WATCHDOG_PID=%r", usec, pid)
        return None
    return value / 1e6 if value > 0 else None


class SystemdNotify:
    """sd_notify(3) for one process; ``address`` defaults to ``$NOTIFY_SOCKET``."""

    def __init__(self, address: str | None = None) -> None:
        name = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address = name or None
        self.dropped = 0  # datagrams not delivered (socket full or gone)
        self._sock: socket.socket | None = None
        if self.address is not None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # not inherited
            sock.setblocking(False)
            self._sock = sock

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; False if not sent (or not under systemd)."""
        if self._sock is None or self.address is None:
            return False
        try:
            self._sock.sendto("\n".join(lines).encode(), _address(self.address))
            return True
        except OSError as exc:  # full (EAGAIN), no listener (ECONNREFUSED), gone (ENOENT)
            self.dropped += 1
            log.debug("sd_notify %r failed: %s", lines, exc)
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *_status(status))

    def status(self, text: str) -> bool:
        return self.notify(*_status(text))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *_status(status))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status(text: str | None) -> tuple[str, ...]:
    # One STATUS line: a newline would end the value and start a bogus key.
    return () if text is None else ("STATUS=" + " ".join(text.split()),)


class WatchdogPinger:
    """WATCHDOG=1 at half the watchdog timeout, from the code that calls `tick` (the loop)."""

    def __init__(self, notifier: SystemdNotify, timeout_s: float | None) -> None:
        self.notifier = notifier
        self.every_ns = int(timeout_s * 1e9 / 2) if timeout_s else None
        self._next_ns = 0  # the first tick pings
        self.pings = 0

    def tick(self, now_ns: int) -> None:
        if self.every_ns is None or now_ns < self._next_ns:
            return
        self.notifier.watchdog()
        self.pings += 1
        # On the due times' grid, so the mean interval is half the timeout whatever the loop
        # period; after a stall a full half from now, not a burst of catch-up pings.
        self._next_ns += self.every_ns
        if self._next_ns <= now_ns:
            self._next_ns = now_ns + self.every_ns
