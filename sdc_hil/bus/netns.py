"""A private network namespace with nothing but `lo`: where the emulator's process and the
controller's meet on `udp_multicast` (multicast.py) when the host has no vcan0.

`enter_private_network()` moves the calling thread (call it before any other thread starts:
threads and processes started later inherit it) into a new namespace, brings `lo` up, routes
the multicast range to it, and checks that `lo` is the only interface, so traffic cannot leave
the machine. Needs root (CAP_SYS_ADMIN) and iproute2's `ip`. Unix sockets on the filesystem
(the daemon's command socket) are not namespaced and keep working.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import subprocess

from sdc_hil.errors import BusError

from .multicast import interfaces

CLONE_NEWNET = 0x40000000  # <sched.h>; Python 3.11 has no os.unshare (3.12 does)
MULTICAST_ROUTE = "224.0.0.0/4"


def why_not_private_network() -> str | None:
    """None where enter_private_network() can work here; else the reason, in a few words."""
    if os.geteuid() != 0:
        return "not root"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    return None


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise BusError(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")


def enter_private_network() -> None:
    """Into a fresh network namespace with only `lo`, up, carrying multicast; BusError if not."""
    reason = why_not_private_network()
    if reason is not None:
        raise BusError(f"no private network namespace: {reason}")
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)  # to go back on a failure
    try:
        if libc.unshare(CLONE_NEWNET) != 0:
            raise BusError("no private network namespace: unshare: "
                           f"{os.strerror(ctypes.get_errno())}")
        try:
            _ip("link", "set", "lo", "up")
            _ip("route", "add", MULTICAST_ROUTE, "dev", "lo")
            found = interfaces()
            if found != ["lo"]:  # never send where a frame could leave the machine
                raise BusError(f"the private network namespace has interfaces {found}, "
                               "not only lo")
        except BaseException:
            libc.setns(home, CLONE_NEWNET)
            raise
    finally:
        os.close(home)
