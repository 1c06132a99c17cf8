"""The Rerun writer process: `python -m sdc_hil.telemetry.rerun_writer PARENT_PID`, started by
Recorder.

The Rerun SDK holds the interpreter lock while it sends: in the loop's process each
`rr.send_columns` of a 500-row block held it 1-8 ms, and a daemon recording at 1 kHz missed
its feedback deadline ~12 times per block (docs/operations.md, "Recordings"). Here it holds
this process's lock only. The loop's process never imports rerun.

Protocol on stdin/stdout (binary in, text lines out):
  in:  one JSON line {"path", "live", "application_id", "recording_name", "period_s"};
       then per block a little-endian uint32 row count n and n x COLUMNS float64, row-major;
       the end of input (Recorder.close) closes the recording. When the recorder's process
       dies, this one is killed with it (`_as_a_child_of`).
  out: "READY" or "ERROR <text>" once; "OK n" or "FAIL n <text>" per block;
       "CLOSED" or "ERROR <text>" at the end.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import os
import signal
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np
import rerun as rr

from sdc_hil.threads import background_thread

from .recorder import COLUMNS, COUNT, SERIES, SPAWN_PORT


def _sinks(path: str | None, live: str | None) -> list[rr.FileSink | rr.GrpcSink]:
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(path))
    if live == "spawn":
        exe = Path(sys.executable).parent / "rerun"  # the venv's, also when it is not on PATH
        rr.spawn(port=SPAWN_PORT, connect=False,
                 executable_path=str(exe) if exe.exists() else None)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"))
    elif live is not None:
        sinks.append(rr.GrpcSink(live))
    return sinks


def open_stream(header: dict[str, Any]) -> rr.RecordingStream:
    """The recording with its sinks, name, loop period and series legends."""
    rec = rr.RecordingStream(header["application_id"])
    rec.set_sinks(*_sinks(header.get("path"), header.get("live")))
    if header.get("recording_name"):
        rec.send_recording_name(header["recording_name"])
    rec.send_property("loop", rr.AnyValues(period_s=header["period_s"]))
    for path, name in SERIES:
        rec.log(path, rr.SeriesLines(names=name), static=True)
    return rec


def send_block(rec: rr.RecordingStream, cols: np.ndarray) -> None:
    """One block, columns as Recorder lays them out, each series with one send_columns; then
    flushed, so an interrupted run keeps it."""
    # Rerun keeps integer nanoseconds: rounded here, where it would truncate 2.094 s to
    # 2.093999999.
    ns = np.rint(cols[1] * 1e9).astype(np.int64).view("timedelta64[ns]")
    indexes = [rr.TimeColumn("cycle", sequence=cols[0].astype(np.int64)),
               rr.TimeColumn("time", duration=ns)]
    for k, (path, _) in enumerate(SERIES, start=2):
        rr.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=cols[k]),
                        recording=rec)
    rec.flush(timeout_sec=5.0)


def _read_exact(src: IO[bytes], n: int) -> bytes | None:
    data = src.read(n)
    return data if data is not None and len(data) == n else None


def _say(line: str) -> None:
    # The recorder's process may be gone: nobody to tell, the file still closes.
    with contextlib.suppress(OSError):
        os.write(1, (line.replace("\n", " ") + "\n").encode())


PR_SET_PDEATHSIG = 1  # <sys/prctl.h>


def _as_a_child_of(parent: int) -> bool:
    """Live only as long as the recorder's process: SIGKILL when it ends, as the writer thread
    died with it (a killed daemon's file has every flushed block and no footer). SIGTERM and
    SIGINT are for that process: systemd's stop and a terminal's Ctrl-C reach the whole group,
    and the recording ends when the recorder closes it. False if the parent is gone already."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    return os.getppid() == parent  # checked after: a parent gone before the prctl is missed


def main() -> int:
    if not _as_a_child_of(int(sys.argv[1])):
        return 1
    # Below the loop on a shared core (a FIFO daemon's child inherits its policy), as the
    # recorder's thread was; Rerun's threads, started after, inherit it.
    background_thread()
    src = sys.stdin.buffer
    try:
        header = json.loads(src.readline())
        rec = open_stream(header)
    except Exception as exc:  # noqa: BLE001 - what rerun raises for a file or a URL varies
        _say(f"ERROR {exc}")
        return 1
    _say("READY")
    while (head := _read_exact(src, COUNT.size)) is not None:
        (n,) = COUNT.unpack(head)
        raw = _read_exact(src, n * COLUMNS * 8)
        if raw is None:
            break  # the recorder's process died mid-block: keep what is complete
        try:
            send_block(rec, np.frombuffer(raw).reshape(n, COLUMNS).T)
        except Exception as exc:  # noqa: BLE001 - disk full, viewer gone: counted there
            _say(f"FAIL {n} {exc}")
        else:
            _say(f"OK {n}")
    try:
        rec.flush(timeout_sec=10.0)
        rec.disconnect()  # ends the file (its footer) or the connection
    except Exception as exc:  # noqa: BLE001
        _say(f"ERROR {exc}")
        return 1
    _say("CLOSED")
    return 0


if __name__ == "__main__":
    sys.exit(main())
