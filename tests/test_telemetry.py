"""Telemetry: Rerun recordings of the loop (written, verified with `rerun rrd verify`, read back
chunk by chunk) and the PNG summary of a run.

Read-back tolerances: the values pass through Rerun as float64 and must come back bit for bit
(NaN where NaN went in); time is stored as integer nanoseconds, so it must match to 1 ns.

The `rerun` executable runs with a config directory of its own where usage analytics are off:
they would contact Rerun's servers, and test traffic stays on this machine.
"""

from __future__ import annotations

import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="rerun-sdk is not installed: pip install rerun-sdk")
from rerun.chunk import RrdReader  # noqa: E402

from sdc_hil.errors import ConfigError  # noqa: E402
from sdc_hil.runtime.cycle_row import CycleRow  # noqa: E402
from sdc_hil.telemetry import recorder as recorder_module  # noqa: E402
from sdc_hil.telemetry.recorder import (  # noqa: E402
    Recorder,
    RecordingError,
    RecordingTarget,
    recorder_from_options,
)
from sdc_hil.telemetry.summary import write_summary_png  # noqa: E402

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]
from tests.conftest import RERUN  # noqa: E402

PERIOD = 1e-3
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def verify(path: Path, env: dict[str, str], footer: bool = True) -> None:
    """`rerun rrd verify`; without `footer`, a file that was never closed (no manifest)."""
    done = subprocess.run([str(RERUN), "rrd", "verify", f"--check-footers={str(footer).lower()}",
                           str(path)], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def synthetic(n: int) -> dict[str, np.ndarray]:
    """n cycles of distinct values, NaN in the timing where a loop has none."""
    i = np.arange(n)
    t = i * PERIOD
    valid = i % 5 != 0
    return {
        "t": t,
        "x": np.column_stack([np.sin(t), np.cos(t), 0.5 * np.sin(t), 0.5 * np.cos(t)]),
        "u": 0.01 * i - 3.0,
        "d_hat": np.column_stack([0.1 * t, -0.2 * t]),
        "wake_us": np.where(i % 3 == 0, np.nan, 10.0 + i % 7),
        "feedback_us": np.where(valid, 400.0 + i % 11, np.nan),
        "valid": valid,
    }


def feed(r: Recorder, d: dict[str, np.ndarray], pace: int | None = None) -> None:
    """Append every cycle; with `pace`, wait for the writer after each `pace` rows (a test
    appends far faster than 1 kHz, and this makes it reuse its blocks without dropping)."""
    for k in range(len(d["t"])):
        r.append(CycleRow(float(d["t"][k]), d["x"][k], 0.4, -0.5, 0.5, float(d["u"][k]),
                          d["d_hat"][k], 0.1, 0.2, 0.0, 0.01, float(d["wake_us"][k]),
                          float(d["feedback_us"][k]), 150.0, 900.0, bool(d["valid"][k]), 1))
        if pace and (k + 1) % pace == 0:
            wait_for(lambda: r.stats().rows + r.stats().failed == k + 1)  # noqa: B023 (runs now)


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.001)


def read_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cycle, time (s), value of one scalar series, in cycle order."""
    import pyarrow as pa

    cycles, times, values = [], [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != "/" + entity or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        scalars = rb.column("Scalars:scalars").flatten().to_numpy(zero_copy_only=False)
        assert len(scalars) == rb.num_rows  # one scalar per row
        cycles.append(rb.column("cycle").to_numpy())
        times.append(rb.column("time").cast(pa.int64()).to_numpy())
        values.append(scalars)
    if not cycles:
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    c, ns, v = np.concatenate(cycles), np.concatenate(times), np.concatenate(values)
    order = np.argsort(c, kind="stable")
    return c[order], ns[order] / 1e9, v[order]


@pytest.mark.parametrize("n", [1, 500, 2600])  # one row, exactly one block, 5.2 blocks
def test_recording_round_trip(tmp_path: Path, rerun_env: dict[str, str], n: int) -> None:
    path = tmp_path / "run.rrd"
    d = synthetic(n)
    # Two blocks only: paced, the writer reuses each one several times.
    r = Recorder(RecordingTarget(path, block=500, blocks=2), recording_name="round trip")
    feed(r, d, pace=500)
    stats = r.close()
    assert (stats.rows, stats.blocks, stats.dropped, stats.failed) == (n, -(-n // 500), 0, 0)
    assert stats.errors == () and stats.error_count == 0
    verify(path, rerun_env)

    for entity, expected in [("torque/command", d["u"]), ("joint/angle/link", d["x"][:, 2]),
                             ("disturbance/link", d["d_hat"][:, 1]),
                             ("loop/wake_lateness_us", d["wake_us"]),
                             ("loop/feedback_latency_us", d["feedback_us"]),
                             ("loop/feedback_valid", d["valid"].astype(float))]:
        cycle, t, v = read_series(path, entity)
        np.testing.assert_array_equal(cycle, np.arange(n), err_msg=entity)
        np.testing.assert_allclose(t, d["t"], rtol=0, atol=1e-9, err_msg=entity)
        np.testing.assert_array_equal(v, expected, err_msg=entity)  # NaN matches NaN


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_interrupted_run_leaves_a_readable_file(tmp_path: Path,
                                                rerun_env: dict[str, str]) -> None:
    """SIGKILL without close(): the writer process dies with its parent; every block it
    finished is in a valid file, only its footer (the chunk manifest close() writes) is
    missing."""
    path = tmp_path / "killed.rrd"
    script = """
import os, signal, sys, time
from pathlib import Path
import numpy as np
from sdc_hil.runtime.cycle_row import CycleRow
from sdc_hil.telemetry.recorder import Recorder, RecordingTarget
r = Recorder(RecordingTarget(Path(sys.argv[1]), block=500))
x, d = np.zeros(4), np.zeros(2)
for i in range(1200):
    r.append(CycleRow(i * 1e-3, x, 0.0, -1.0, 1.0, float(i), d, 0, 0, 0, 0, 0, 0, 0, 0, True, 1))
end = time.monotonic() + 20
while r.stats().blocks < 2 and time.monotonic() < end:
    time.sleep(0.01)
os.kill(os.getpid(), signal.SIGKILL)
"""
    done = subprocess.run([sys.executable, "-c", script, str(path)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == -signal.SIGKILL, done.stderr
    verify(path, rerun_env, footer=False)
    cycle, _, u = read_series(path, "torque/command")
    np.testing.assert_array_equal(cycle, np.arange(1000))
    np.testing.assert_array_equal(u, np.arange(1000.0))


def test_a_writer_process_gone_is_counted_not_raised(tmp_path: Path,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    """The Rerun writer process killed before any block: every block fails, each counted,
    one error logged, nothing raised into the loop."""
    r = Recorder(RecordingTarget(tmp_path / "gone.rrd", block=500, blocks=8))
    r._proc.kill()
    r._proc.wait()
    with caplog.at_level(logging.ERROR, logger=recorder_module.__name__):
        feed(r, synthetic(1200))  # two full blocks, and the partial one at close
        stats = r.close()
    assert (stats.rows, stats.blocks, stats.failed, stats.dropped) == (0, 0, 1200, 0)
    assert stats.error_count == 4  # three blocks and the close
    assert stats.errors == ("writer: the Rerun writer ended (Broken pipe)",
                            f"close: exit {-signal.SIGKILL}")
    assert len([rec for rec in caplog.records if rec.name == recorder_module.__name__]) == 1


def test_rows_dropped_while_the_writer_is_blocked(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    entered, release = threading.Event(), threading.Event()
    send = Recorder._send

    def blocked_send(self: Recorder, raw: bytes) -> str:
        entered.set()
        release.wait(20)
        return send(self, raw)

    monkeypatch.setattr(Recorder, "_send", blocked_send)
    r = Recorder(RecordingTarget(tmp_path / "slow.rrd", block=10, blocks=2))
    d = synthetic(100)
    t0 = time.perf_counter()
    feed(r, {k: v[:10] for k, v in d.items()})
    assert entered.wait(10)
    # The writer holds block 1's copy and gave the block back: blocks 2 and 3 fill, then no
    # block is free and the remaining 70 rows are dropped, without waiting.
    feed(r, {k: v[10:] for k, v in d.items()})
    assert time.perf_counter() - t0 < 5
    assert r.stats().dropped == 70
    release.set()
    stats = r.close()
    assert (stats.rows, stats.blocks, stats.dropped, stats.failed) == (30, 3, 70, 0)


def test_close_is_idempotent_and_append_never_raises(tmp_path: Path) -> None:
    r = Recorder(RecordingTarget(tmp_path / "twice.rrd", block=500))
    feed(r, synthetic(10))
    r.append(CycleRow(0.0, np.zeros(3), 0, 0, 0, 0, np.zeros(2), 0, 0, 0, 0, 0, 0, 0, 0, True,
                      1))  # bad x
    first = r.close()
    assert r.close() is first
    feed(r, synthetic(5))  # after close: counted, not written
    assert (first.rows, first.dropped, first.error_count) == (10, 1, 1)
    assert first.errors[0].startswith("append: IndexError")
    assert r.stats().dropped == 6


@pytest.mark.parametrize("kwargs, key", [
    ({"path": Path("out/run.txt")}, "path"),
    ({}, ""),
    ({"live": "http://127.0.0.1:9876/proxy"}, "live"),
    ({"path": Path("run.rrd"), "block": 0}, "block"),
    ({"path": Path("run.rrd"), "blocks": 1}, "blocks"),
])
def test_bad_targets_are_config_errors(kwargs: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as err:
        RecordingTarget(**kwargs)  # type: ignore[arg-type]
    assert err.value.key == key


def test_unopenable_file_is_a_recording_error(tmp_path: Path) -> None:
    (tmp_path / "a_file").write_text("")
    with pytest.raises(RecordingError, match="cannot record to"):
        Recorder(RecordingTarget(tmp_path / "a_file" / "run.rrd"))


def test_recorder_from_options(tmp_path: Path) -> None:
    assert recorder_from_options(None, None) is None
    with pytest.raises(ConfigError, match="does not end in .rrd"):
        recorder_from_options(str(tmp_path / "run.rr"), None)
    r = recorder_from_options(str(tmp_path / "sub" / "run.rrd"), None, block=50)
    assert r is not None and r.target.block == 50
    assert r.close().errors == ()
    assert (tmp_path / "sub" / "run.rrd").stat().st_size > 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server's file: never closed
def test_live_stream_to_a_loopback_server(tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """`rerun --save` on 127.0.0.1 stands in for a viewer and writes what it receives."""
    import rerun_cli

    # The binary itself: the venv's `rerun` wrapper would not pass on SIGTERM.
    exe = Path(rerun_cli.__file__).parent / "rerun"
    port, saved = free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen([str(exe), "--bind", "127.0.0.1", "--port", str(port),
                               "--save", str(saved)], env=rerun_env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: _listening(port))
        r = Recorder(RecordingTarget(live=f"rerun+http://127.0.0.1:{port}/proxy", block=500,
                                     blocks=8))
        d = synthetic(1200)
        feed(r, d)
        stats = r.close()
        assert (stats.rows, stats.dropped, stats.errors) == (1200, 0, ())
        wait_for(lambda: _rows(saved, "torque/command") == 1200)
    finally:
        server.terminate()
        server.wait(10)
    cycle, _, u = read_series(saved, "torque/command")
    np.testing.assert_array_equal(cycle, np.arange(1200))
    np.testing.assert_array_equal(u, d["u"])


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.1).close()
    except OSError:
        return False
    return True


def _rows(path: Path, entity: str) -> int:
    try:  # the server is still writing it
        return len(read_series(path, entity)[0])
    except Exception:
        return -1


def _check_png(path: Path) -> None:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_MAGIC
    h, w, channels = matplotlib.image.imread(path).shape
    assert h > 100 and w > 100 and channels in (3, 4)
    assert not list(path.parent.glob(".tmp-*"))  # the atomic write left no temp file


def test_summary_png(tmp_path: Path) -> None:
    n = 3000
    d = synthetic(n)
    total = np.where(d["valid"], 900.0 + (np.arange(n) % 300), np.nan)
    slack = np.zeros(n)
    slack[1000:1010] = 1e-3
    path = write_summary_png(tmp_path / "plots" / "run.png", d["t"], d["x"], np.full(n, 0.4),
                             np.full(n, -0.5), np.full(n, 0.5), d["u"], d["d_hat"], slack,
                             np.full(n, 150.0), total, d["valid"], PERIOD, "synthetic run",
                             gear_ratio=1.0)
    assert path == tmp_path / "plots" / "run.png"
    _check_png(path)


def test_summary_png_of_no_cycles(tmp_path: Path) -> None:
    empty = np.zeros(0)
    path = write_summary_png(tmp_path / "empty.png", empty, np.zeros((0, 4)), empty, empty,
                             empty, empty, np.zeros((0, 2)), empty, empty, empty, empty,
                             PERIOD, "nothing ran")
    _check_png(path)


def test_the_rerun_sdk_stays_out_of_the_loops_process(tmp_path: Path) -> None:
    """Its sends hold the interpreter lock for milliseconds: only the writer process has it."""
    script = """
import sys
from pathlib import Path
import numpy as np
from sdc_hil.runtime.cycle_row import CycleRow
from sdc_hil.telemetry.recorder import Recorder, RecordingTarget
r = Recorder(RecordingTarget(Path(sys.argv[1]), block=10))
for i in range(25):
    r.append(CycleRow(i * 1e-3, np.zeros(4), 0.0, -1.0, 1.0, 0.0, np.zeros(2), 0, 0, 0, 0, 0,
                      0, 0, 0, True, 1))
s = r.close()
assert (s.rows, s.errors) == (25, ()), s
print("rerun" in sys.modules)
"""
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path / "r.rrd")], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


def test_a_stop_signal_to_the_writer_leaves_the_recording_to_the_recorder(
        tmp_path: Path, rerun_env: dict[str, str]) -> None:
    """systemd's stop and a terminal's Ctrl-C signal the whole group: the writer goes on until
    the recorder closes it, so the last block and the footer are written."""
    path = tmp_path / "stopped.rrd"
    r = Recorder(RecordingTarget(path, block=500))
    for sig in (signal.SIGTERM, signal.SIGINT):
        r._proc.send_signal(sig)
    feed(r, synthetic(700))
    stats = r.close()
    assert (stats.rows, stats.blocks, stats.errors) == (700, 2, ())
    verify(path, rerun_env)  # closed: the footer is there
