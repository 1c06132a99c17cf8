"""A periodic Linux timerfd on CLOCK_MONOTONIC with absolute deadlines, awaitable in asyncio.

asyncio.sleep() is millisecond-granular (epoll's timeout), too coarse for a 1 kHz loop. A
timerfd registered with loop.add_reader() wakes tens of microseconds late, and its expiration
count says how many periods passed, so overruns are counted, not guessed (docs/realtime.md).
Python 3.11 has no os.timerfd_create (3.13), hence ctypes.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import os
import struct
import time

CLOCK_MONOTONIC = 1  # the clock of time.monotonic_ns() on Linux
TFD_CLOEXEC = 0o2000000
TFD_NONBLOCK = 0o4000
TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.timerfd_settime.argtypes = [
        ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.POINTER(_Itimerspec)
    ]
    return libc


def _ts(ns: int) -> _Timespec:
    return _Timespec(ns // 1_000_000_000, ns % 1_000_000_000)


class PeriodicTimer:
    """Fires at start_ns + k * period_ns; `await wait()` returns the expirations since last."""

    def __init__(self, period_ns: int) -> None:
        if period_ns <= 0:
            raise ValueError(f"timer period must be positive, got {period_ns} ns")
        self.period_ns = period_ns
        self._libc = _libc()
        fd = self._libc.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create: {os.strerror(err)}")
        self.fd = fd
        self.start_ns = 0
        self._banked = 0
        self._waiter: asyncio.Future[int] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self, start_ns: int | None = None) -> int:
        """Arm the timer; the first expiration is at start_ns (default: one period from now)."""
        self.start_ns = start_ns if start_ns is not None else time.monotonic_ns() + self.period_ns
        spec = _Itimerspec(_ts(self.period_ns), _ts(self.start_ns))
        if self._libc.timerfd_settime(self.fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")
        return self.start_ns

    def deadline(self, k: int) -> int:
        """Absolute time of expiration k (k = 0 is start_ns)."""
        return self.start_ns + k * self.period_ns

    def _read(self) -> int:
        try:
            return struct.unpack("=Q", os.read(self.fd, 8))[0]
        except BlockingIOError:
            return 0

    def _on_readable(self) -> None:
        # The reader stays registered between waits: expirations read while nobody waits are
        # kept for the next wait, or that cycle would start a period late.
        self._banked += self._read()
        if self._banked and self._waiter is not None and not self._waiter.done():
            n, self._banked = self._banked, 0
            self._waiter.set_result(n)

    async def wait(self) -> int:
        """Expirations since the previous wait (1 on time; more after an overrun)."""
        n, self._banked = self._banked + self._read(), 0
        if n:
            return n
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            if self._loop is not None:
                self._loop.remove_reader(self.fd)
            loop.add_reader(self.fd, self._on_readable)
            self._loop = loop
        self._waiter = loop.create_future()
        try:
            return await self._waiter
        finally:
            self._waiter = None

    def close(self) -> None:
        if self._loop is not None:
            self._loop.remove_reader(self.fd)
            self._loop = None
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> PeriodicTimer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
