"""Per-run recording names, so that a restart never truncates the last run's evidence.

With `recording.dir: DIR` every start of the daemon writes into its own directory
``DIR/<UTC start time>-<pid>/`` (``20261218T133000.123456Z-4242/``: capture.blf, capture.json,
capture.cycles, run.rrd, summary.png) and points the symlink ``DIR/latest`` at it (replaced
atomically). With fixed
paths instead (`recording.capture: run.blf` ...), a file already there is renamed aside with
its modification time in its name (``run.20261218T133000Z.blf``) before the run opens its own.

The sidecar ``capture.json`` beside each capture says what a replay needs and the capture does
not: the scenario, controller, period, drive timing, start mode, stop ramp, calibration, and
the run's state: `running` from the start, `ended` (with how) at a clean exit. At the next
start a sidecar still `running` whose process is gone is relabelled `killed`, and the log says
so: a SIGKILL's recordings stay, named as what they are.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdc_hil.errors import SdcError
from sdc_hil.fileio import write_json_atomic

log = logging.getLogger(__name__)

LATEST = "latest"
SIDECAR_SUFFIX = ".json"
CYCLES_SUFFIX = ".cycles"
SIDECAR_VERSION = 1
SIDECAR_MAX_BYTES = 1 << 20  # a sidecar is a few hundred bytes: more is not one
RUN_ID = re.compile(r"^\d{8}T\d{6}\.\d{6}Z-\d+(-\d+)?$")


class RunFilesError(SdcError):
    """The run's directory or files cannot be made (permissions, a file where a dir goes)."""


def sidecar_of(capture: Path) -> Path:
    return capture.with_suffix(SIDECAR_SUFFIX)


def cycle_log_of(capture: Path) -> Path:
    return capture.with_suffix(CYCLES_SUFFIX)


@dataclass(frozen=True)
class RunFiles:
    """Where this run writes; None: not recorded."""

    run_id: str
    directory: Path | None  # DIR/<run id> (recording.dir), None with fixed paths
    capture: Path | None
    rrd: Path | None
    summary_png: Path | None

    @property
    def sidecar(self) -> Path | None:
        return sidecar_of(self.capture) if self.capture is not None else None

    @property
    def cycles(self) -> Path | None:
        return cycle_log_of(self.capture) if self.capture is not None else None


def _stamp(t: float) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t))


def run_files(directory: str | None, capture: str | None, rrd: str | None,
              summary_png: str | None, keep_runs: int | None = None) -> RunFiles:
    """This run's files: a fresh run directory, or the fixed paths with old files set aside."""
    now = time.time()  # to the microsecond: names sort as the runs started
    run_id = f"{_stamp(now)[:-1]}.{int(now * 1e6) % 1_000_000:06d}Z-{os.getpid()}"
    try:
        if directory is not None:
            return _new_run_dir(Path(directory), run_id, keep_runs)
        paths = [Path(p) if p is not None else None for p in (capture, rrd, summary_png)]
        cap = paths[0]
        for p in ([cap, sidecar_of(cap), cycle_log_of(cap)] if cap is not None else []) + paths[1:]:
            if p is not None:
                set_aside(p)
        return RunFiles(run_id, None, *paths)
    except OSError as exc:
        raise RunFilesError(f"recording: {exc.filename or directory}: {exc.strerror}") from None


def _new_run_dir(root: Path, run_id: str, keep_runs: int | None) -> RunFiles:
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    runs = sorted(p for p in root.iterdir() if p.is_dir() and not p.is_symlink()
                  and RUN_ID.match(p.name))
    for run in runs:
        label_if_killed(run / f"capture{SIDECAR_SUFFIX}")
    if keep_runs is not None:
        for old in runs[: max(0, len(runs) - (keep_runs - 1))]:
            log.info("recording: removing %s (recording.keep_runs: %d)", old, keep_runs)
            shutil.rmtree(old, ignore_errors=True)
    d, n = root / run_id, 1
    while d.exists():  # two starts within a second by one pid: only in tests
        d, n = root / f"{run_id}-{n}", n + 1
    d.mkdir(mode=0o700)
    link = root / f".{LATEST}-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    link.symlink_to(d.name)
    os.replace(link, root / LATEST)  # a reader sees the old run or the new one
    return RunFiles(d.name, d, d / "capture.blf", d / "run.rrd", d / "summary.png")


def set_aside(path: Path) -> Path | None:
    """Rename an existing file to carry its modification time; None if there was none."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    if path.suffix == SIDECAR_SUFFIX:
        label_if_killed(path)
    base = f"{path.stem}.{_stamp(st.st_mtime)}"
    new, n = path.with_name(base + path.suffix), 1
    while new.exists():
        new, n = path.with_name(f"{base}-{n}{path.suffix}"), n + 1
    os.rename(path, new)
    log.info("recording: kept the last run's %s as %s", path.name, new.name)
    return new


def read_sidecar(path: Path) -> dict[str, Any]:
    """A sidecar's contents; SdcError (one line) if it is not one."""
    try:
        with open(path, "rb") as f:
            data = f.read(SIDECAR_MAX_BYTES + 1)
    except OSError as exc:
        raise SdcError(f"{path}: cannot read the capture's sidecar: {exc.strerror}") from None
    if len(data) > SIDECAR_MAX_BYTES:
        raise SdcError(f"{path}: not a sidecar (over {SIDECAR_MAX_BYTES} bytes)")
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise SdcError(f"{path}: not a sidecar: bad JSON ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("version") != SIDECAR_VERSION:
        raise SdcError(f"{path}: not a sidecar of this sdc-hil (version "
                       f"{SIDECAR_VERSION} expected)")
    return doc


def _process_alive(pid: object) -> bool:
    if not isinstance(pid, int) or pid <= 0 or pid == os.getpid():
        return False
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return b"sdc" in f.read()  # a daemon still running (a pid reused by another: no)
    except OSError:
        return False


def label_if_killed(sidecar: Path) -> bool:
    """Relabel a sidecar left `running` by a process that is gone as `killed`."""
    if not sidecar.is_file():
        return False
    try:
        doc = read_sidecar(sidecar)
    except SdcError as exc:
        log.warning("recording: %s", exc)
        return False
    if doc.get("state") != "running" or _process_alive(doc.get("pid")):
        return False
    doc["state"] = "killed"
    doc["found_killed"] = _stamp(time.time())
    write_json_atomic(sidecar, doc)
    log.warning("recording: the run of %s never ended (killed?): its recordings are kept in "
                "%s, labelled killed in %s", doc.get("started", "?"), sidecar.parent,
                sidecar.name)
    return True


def write_sidecar(path: Path, doc: dict[str, Any]) -> None:
    write_json_atomic(path, {"version": SIDECAR_VERSION, **doc})
