"""``python -m firmware_sim``: run the emulated rig on a CAN bus until SIGTERM/SIGINT.

Prints one line ``READY`` on stdout (flushed) once the bus is open and the notifier runs, since
a frame sent to the rig before that is lost, and as it stops one line ``STOPPED {json}``: the
drive's state, applied torque and fault; everything else goes to stderr. Exit codes:
0 after a clean stop (trace written), 2 for bad arguments or a bad rig file, 1 when the bus
cannot be opened, fails while running, or the trace cannot be written. Operator mistakes give
one line on stderr, never a traceback.

``--interface virtual`` connects only buses inside this one process (python-can's virtual bus),
so it is useful for a smoke run; a controller in another process needs socketcan (vcan0) or
``udp_multicast`` inside a private network namespace (``unshare --net``; see
sdc_hil/bus/netns.py): the channel is the IPv4 group.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import ctypes.util
import gc
import json
import logging
import os
import signal
import sys
from pathlib import Path
from typing import NoReturn

import can

from firmware_sim.emulator import Clock, Emulator
from firmware_sim.faults import FaultInjection
from firmware_sim.rig import RigConfig
from sdc_hil.bus.multicast import LoopbackMulticastBus
from sdc_hil.errors import ConfigError
from sdc_hil.schema.argtypes import fraction, int_in, non_negative_float, positive_float

PROG = "firmware_sim"
log = logging.getLogger(PROG)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # argparse prints the usage too; the contract is one line.
        self.exit(2, f"{PROG}: error: {message}\n")



def parser() -> argparse.ArgumentParser:
    p = _Parser(prog=f"python -m {PROG}", description="Emulated flexible-joint rig on CAN.")
    p.add_argument("--rig", required=True, type=Path, help="rig file (YAML), see config/rig.yaml")
    p.add_argument("--interface", choices=("virtual", "socketcan", "udp_multicast"),
                   default="socketcan")
    p.add_argument("--channel", default="vcan0",
                   help="vcan0, a virtual channel name, or udp_multicast's IPv4 group")
    p.add_argument("--clock", choices=[c.value for c in Clock], default=Clock.LOCKSTEP.value)
    p.add_argument("--drop", type=fraction, default=0.0, help="fraction of feedback frames lost")
    p.add_argument("--latency-ms", type=non_negative_float, default=0.0, help="feedback delay, ms")
    p.add_argument("--malformed", type=fraction, default=0.0, help="fraction of junk cycles")
    p.add_argument("--silent-after", type=non_negative_float, default=None, metavar="S",
                   help="send nothing at all after S seconds")  # fmt: skip
    p.add_argument("--silent-after-syncs", type=int_in(0, what="SYNC count"), default=None,
                   metavar="N",
                   help="send nothing at all after answering N SYNCs")  # fmt: skip
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGTERM/SIGINT)")  # fmt: skip
    p.add_argument("--trace", type=Path, default=None, metavar="OUT.npz",
                   help="write the true-plant trace here on exit")  # fmt: skip
    p.add_argument("--parent-pid", type=int_in(1, what="process id"), default=None,
                   metavar="PID", help="stop (as on SIGTERM) when process PID, our parent, "
                   "ends: a controller killed by SIGKILL leaves no emulator behind")
    p.add_argument("--verbose", "-v", action="store_true", help="debug logging")
    return p


PR_SET_PDEATHSIG = 1  # <sys/prctl.h>


def _follow_parent(pid: int) -> bool:
    """SIGTERM to us when our parent ends (Linux prctl); False if it has ended already."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    return os.getppid() == pid  # checked after: a parent gone before the prctl is missed by it


def _fail(message: str, code: int) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.parent_pid is not None and not _follow_parent(args.parent_pid):
        return _fail(f"the parent process {args.parent_pid} has ended", 1)
    try:
        rig = RigConfig.from_file(args.rig)
    except ConfigError as exc:
        return _fail(str(exc), 2)
    faults = FaultInjection(
        drop=args.drop, latency_ms=args.latency_ms, malformed=args.malformed,
        silent_after=args.silent_after,
        silent_after_syncs=args.silent_after_syncs,
    )  # fmt: skip
    if args.trace is not None and not args.trace.parent.is_dir():
        return _fail(f"--trace: directory {args.trace.parent} does not exist", 2)
    logging.basicConfig(
        stream=sys.stderr,
        level=logging.DEBUG if args.verbose else logging.INFO,
        format=f"{PROG}: %(levelname)s %(message)s",
    )
    try:
        bus = (LoopbackMulticastBus(args.channel) if args.interface == "udp_multicast"
               else can.Bus(interface=args.interface, channel=args.channel))
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError,
            RuntimeError) as exc:
        return _fail(f"cannot open {args.interface} bus {args.channel!r}: {exc}", 1)
    emulator = Emulator(rig, bus, clock=Clock(args.clock), faults=faults)
    # Setup's objects out of the collector's way (as the daemon does): the first gen-1 pass
    # over them took 1.3 ms and pushed a SYNC's answer past the controller's feedback budget
    # at ~0.47 s of every demo.
    gc.collect()
    gc.freeze()
    return asyncio.run(_serve(emulator, args.duration, args.trace))


async def _serve(emulator: Emulator, duration: float | None, trace: Path | None) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    code = 0
    try:
        stats = await emulator.run(stop, duration=duration, on_ready=_ready)
        log.info("stopped: %s", stats)
    except (can.CanError, OSError) as exc:
        log.error("bus failed: %s", exc)
        code = 1
    if trace is not None:
        try:
            emulator.save_trace(trace)
        except OSError as exc:
            return _fail(f"cannot write trace {trace}: {exc.strerror or exc}", 1)
        log.info("trace: %d SYNCs -> %s", len(emulator.trace()), trace)
    d = emulator.drive
    try:
        print("STOPPED " + json.dumps({"state": d.state.value, "applied_torque": d.applied_torque,
                                       "fault": d.fault_code.name}), flush=True)
    except BrokenPipeError:  # our parent has gone: no one to tell
        sys.stdout = None  # type: ignore[assignment]  # nor at exit, when Python flushes it
    return code


def _ready() -> None:
    print("READY", flush=True)


if __name__ == "__main__":
    sys.exit(main())
