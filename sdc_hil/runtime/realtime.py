"""Real-time knobs for the daemon: SCHED_FIFO, CPU affinity, mlockall, the garbage collector.

Each is applied when the process is permitted and otherwise refused with one clear warning
line (the loop still runs, only with more jitter); :class:`RealtimeReport` says what took
effect, for the service's STATUS and the run summary. Under systemd the unit can set the
policy itself (CPUSchedulingPolicy=, CPUAffinity=) and grant the limits (LimitRTPRIO=,
LimitMEMLOCK=); the report shows the effective state either way.

Scheduler and affinity are per thread on Linux: apply them before the threads that should
inherit them are started (python-can's receive thread on a `virtual` bus), after those that
should not (an emulated drive).

Around the loop every object made during setup is frozen out of collections
(:func:`gc_frozen`); with `freeze_gc` none run during the loop at all, and reference cycles
made in the loop (a feedback timeout's exception and traceback, for one) wait until it ends.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

# <sys/mman.h> on x86, arm and most others (alpha, powerpc, sparc use 0x2000/0x4000).
MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True)
class RealtimeSettings:
    fifo_priority: int | None = None  # SCHED_FIFO at this priority (1..99)
    cpus: tuple[int, ...] = ()  # pin to these CPUs (empty: leave the affinity alone)
    mlockall: bool = False  # lock current and future pages in RAM (no page faults in the loop)
    freeze_gc: bool = False  # no collection during the loop (setup is frozen anyway)

    def __post_init__(self) -> None:
        if self.fifo_priority is not None:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            if not lo <= self.fifo_priority <= hi:
                raise ValueError(f"SCHED_FIFO priority must lie in {lo}..{hi}, "
                                 f"got {self.fifo_priority}")
        if any(c < 0 for c in self.cpus):
            raise ValueError(f"CPU numbers must be non-negative, got {self.cpus}")

    @property
    def requested(self) -> bool:
        return self.fifo_priority is not None or bool(self.cpus) or self.mlockall \
            or self.freeze_gc


@dataclass
class RealtimeReport:
    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)  # one line each: what, and why not

    def summary(self) -> str:
        """One line: the effective state, e.g. 'SCHED_FIFO 80, CPU 1, mlockall, gc off'."""
        parts = ", ".join(self.applied) or "none"
        if self.refused:
            parts += "; not applied: " + "; ".join(self.refused)
        return parts

    def as_dict(self) -> dict[str, list[str]]:
        return {"applied": list(self.applied), "refused": list(self.refused)}


def _why(err: int, hint: str) -> str:
    reason = os.strerror(err).lower()
    return f"{reason} ({hint})" if err in (errno.EPERM, errno.ENOMEM) else reason


def set_fifo(priority: int) -> str | None:
    """SCHED_FIFO for the calling thread; None on success, else why not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return _why(exc.errno or 0, f"needs CAP_SYS_NICE or an RLIMIT_RTPRIO of {priority}: "
                                    f"LimitRTPRIO={priority} in the unit")
    return None


def set_affinity(cpus: tuple[int, ...]) -> str | None:
    """Pin the calling thread to `cpus`; None on success, else why not."""
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        if exc.errno == errno.EINVAL:
            return f"no such CPU among {sorted(os.sched_getaffinity(0))} allowed here"
        return _why(exc.errno or 0, "the cpuset does not allow it")
    return None


def _mlockall(flags: int) -> int:
    """libc mlockall(2): 0, or the errno."""
    libc = ctypes.CDLL(None, use_errno=True)
    return 0 if libc.mlockall(flags) == 0 else ctypes.get_errno()


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE); None on success, else why not."""
    err = _mlockall(MCL_CURRENT | MCL_FUTURE)
    if err:
        return _why(err, "needs CAP_IPC_LOCK or an RLIMIT_MEMLOCK above the process size: "
                         "LimitMEMLOCK=infinity in the unit")
    return None


def _effective_scheduling() -> str:
    policy = os.sched_getscheduler(0)
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        name = "SCHED_FIFO" if policy == os.SCHED_FIFO else "SCHED_RR"
        return f"{name} {os.sched_getparam(0).sched_priority}"
    return ""


def apply(settings: RealtimeSettings) -> RealtimeReport:
    """Scheduler, affinity and memory lock for this thread and the threads it starts later.

    The collector is separate (:func:`gc_frozen`, around the loop); it is listed here when
    requested so the report is complete.
    """
    report = RealtimeReport()

    def refuse(what: str, why: str) -> None:
        report.refused.append(f"{what}: {why}")
        log.warning("real time: %s not applied: %s", what, why)

    if settings.fifo_priority is not None:
        why = set_fifo(settings.fifo_priority)
        if why is not None:
            refuse(f"SCHED_FIFO {settings.fifo_priority}", why)
    if scheduling := _effective_scheduling():  # ours, or set by the unit (CPUSchedulingPolicy)
        report.applied.append(scheduling)
    if settings.cpus:
        why = set_affinity(settings.cpus)
        if why is None:
            report.applied.append("CPU " + ",".join(map(str, sorted(os.sched_getaffinity(0)))))
        else:
            refuse(f"CPU affinity {','.join(map(str, settings.cpus))}", why)
    if settings.mlockall:
        why = lock_memory()
        if why is None:
            report.applied.append("mlockall")
        else:
            refuse("mlockall", why)
    if settings.freeze_gc:
        report.applied.append("gc off")
    return report


@contextmanager
def gc_frozen(disable: bool = False) -> Iterator[None]:
    """Setup's objects out of the collector's way; with `disable`, no collection in the block.

    Always frozen: a full collection over setup's objects can outlast the drive's 50 ms command
    watchdog and end the run in a safe stop (figures: docs/realtime.md, "What limits it").
    Collection stays on unless asked: an open-ended run must not grow.
    """
    gc.collect()
    gc.freeze()
    was_enabled = gc.isenabled()
    if disable:
        gc.disable()
    try:
        yield
    finally:
        if disable and was_enabled:
            gc.enable()
        gc.unfreeze()
