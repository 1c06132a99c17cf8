"""Logging for the daemon: journald-style under systemd, timestamped lines elsewhere.

When stderr is the journal (systemd sets ``JOURNAL_STREAM=dev:inode`` of that stream, see
systemd.exec(5)) every line carries an sd-daemon(3) ``<N>`` priority prefix that journald turns
into the entry's level, and no timestamp of ours: the journal has its own, so `journalctl`
would show two. ``INVOCATION_ID`` alone is not enough: systemd sets it for every unit, also
one whose output goes to a file or a terminal, where our timestamps are the only ones. A
multi-line message (the loop's timing table) gets the prefix on every line, as journald makes
one entry per line.
"""

from __future__ import annotations

import logging
import logging.handlers
import os
import queue
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import TextIO

# sd-daemon(3): SD_ERR, SD_WARNING, SD_INFO, SD_DEBUG (CRITICAL maps to SD_CRIT).
PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6,
            logging.DEBUG: 7}
PLAIN_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def priority(levelno: int) -> int:
    """The syslog priority of a logging level (custom levels round down to the next one)."""
    for level in sorted(PRIORITY, reverse=True):
        if levelno >= level:
            return PRIORITY[level]
    return PRIORITY[logging.DEBUG]


class JournalFormatter(logging.Formatter):
    """``<N>name: message`` on every line, no timestamp."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines())


def stderr_is_journal(environ: Mapping[str, str] | None = None,
                      stream: TextIO | None = None) -> bool:
    """True when our stderr is the stream systemd connected to journald."""
    env = os.environ if environ is None else environ
    journal = env.get("JOURNAL_STREAM")
    if not journal:
        return False
    try:
        dev, ino = (int(part) for part in journal.split(":"))
        st = os.fstat((stream or sys.stderr).fileno())
    except (ValueError, OSError):
        return False
    # A child whose stderr was redirected inherits the variable but not the stream.
    return (st.st_dev, st.st_ino) == (dev, ino)


def setup_logging(verbose: bool = False, stream: TextIO | None = None,
                  environ: Mapping[str, str] | None = None) -> logging.Handler:
    """One stderr handler on the root logger, journald-style or timestamped."""
    out = stream or sys.stderr
    handler = logging.StreamHandler(out)
    if stderr_is_journal(environ, out):
        handler.setFormatter(JournalFormatter())
    else:
        handler.setFormatter(logging.Formatter(PLAIN_FORMAT))
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "_sdc_hil", False)]:
        root.removeHandler(old)
    handler._sdc_hil = True  # type: ignore[attr-defined]  # ours, replaced on a second call
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    return handler


@contextmanager
def logging_off_the_loop() -> Iterator[None]:
    """Within the block our handler writes from a listener thread (the standard library's
    QueueHandler / QueueListener): a line to a slow journal or terminal never holds up a
    cycle. On exit every queued record is written before the handler is put back."""
    root = logging.getLogger()
    ours = [h for h in root.handlers if getattr(h, "_sdc_hil", False)]
    if not ours:
        yield
        return
    records: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    listener = logging.handlers.QueueListener(records, *ours, respect_handler_level=True)
    forward = logging.handlers.QueueHandler(records)
    for h in ours:
        root.removeHandler(h)
    root.addHandler(forward)
    listener.start()
    try:
        yield
    finally:
        root.removeHandler(forward)
        listener.stop()  # writes what is queued
        for h in ours:
            root.addHandler(h)
