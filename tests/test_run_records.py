"""Issue 13, classes 6 and 7: every run's evidence survives, and `sdc-hil replay` works on every
capture the daemon writes.

Class 7 (a restart destroys the last run's evidence): per-run directories and the `latest`
link, fixed paths set aside rather than truncated, a killed run's sidecar relabelled at the
next start, the cycle log read up to its last whole record, every file 0600; end to end, a
SIGKILL mid-run and a restart keep the killed run's files, the README's `rerun rrd verify`
passes on its recording, and the replay of its capture reports the live run's metrics.

Class 6 (replay refuses the daemon's own captures): a `start: disabled` run's enabled
stretches, one never enabled, the period and settings from the sidecar (a 2 ms run), a
missing or corrupt sidecar, a killed capture.

Daemons are `sdc-hil run --config` processes with the emulated drive at 500 Hz (as
test_service_commands.py). Waits are for cycles on disk or a state on the socket, never for
wall-clock time.
"""

from __future__ import annotations

import json
import math
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from sdc_hil.bus.capture import FLUSH_INTERVAL_S
from sdc_hil.cli import main
from sdc_hil.errors import ConfigError, SdcError
from sdc_hil.experiments.replay import CapturedRun
from sdc_hil.experiments.replay_run import check_period
from sdc_hil.experiments.reproduce import load_named
from sdc_hil.runtime.cycle_row import CycleRow
from sdc_hil.runtime.supervisor import Mode
from sdc_hil.service.command.client import request
from sdc_hil.service.config import load_service_config
from sdc_hil.service.daemon import at_period
from sdc_hil.telemetry.cycle_log import RECORD, CycleLog, CycleLogError, read_cycle_log
from sdc_hil.telemetry.runs import (
    LATEST,
    label_if_killed,
    read_sidecar,
    run_files,
    write_sidecar,
)
from tests.conftest import RERUN
from tests.test_service import Daemon
from tests.test_service_commands import start, wait_for
from tests.test_telemetry import read_series

pytestmark = pytest.mark.timeout(300)

AGREEMENT = 0.99  # cycles whose replayed torque is within one LSB of the captured one
METRICS_RTOL = 0.01  # the acceptance: the replay reports the live run's metrics within 1 %


# --- per-run names, set-aside, labels -------------------------------------------------------


def test_each_run_gets_its_own_directory_and_latest_follows(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    first = run_files(str(root), None, None, None)
    assert first.directory is not None and first.capture is not None
    first.capture.write_bytes(b"first run")
    second = run_files(str(root), None, None, None)
    assert second.directory != first.directory
    assert first.capture.read_bytes() == b"first run"  # untouched
    assert (root / LATEST).resolve() == second.directory.resolve()
    assert stat.S_IMODE(second.directory.stat().st_mode) == 0o700
    assert {p.name for p in (second.capture, second.sidecar, second.cycles, second.rrd,
                             second.summary_png)} == {
        "capture.blf", "capture.json", "capture.cycles", "run.rrd", "summary.png"}


def test_keep_runs_removes_the_oldest_only(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    made = [run_files(str(root), None, None, None, keep_runs=2).directory for _ in range(4)]
    left = sorted(p for p in root.iterdir() if not p.is_symlink())
    assert left == sorted(made[-2:])


def test_fixed_paths_are_set_aside_not_truncated(tmp_path: Path) -> None:
    """Recording paths that a restart used to truncate: each kept under a new name."""
    cap, rrd, png = tmp_path / "run.blf", tmp_path / "run.rrd", tmp_path / "run.png"
    side, cycles = tmp_path / "run.json", tmp_path / "run.cycles"
    for p in (cap, rrd, png, side, cycles):
        p.write_bytes(p.name.encode())
    side.write_text(json.dumps({"version": 1, "state": "ended"}))
    files = run_files(None, str(cap), str(rrd), str(png))
    assert files.capture == cap and files.sidecar == side and files.cycles == cycles
    for p in (cap, rrd, png, side, cycles):
        assert not p.exists(), p
        kept = list(tmp_path.glob(f"{p.stem}.*Z{p.suffix}"))
        assert len(kept) == 1, (p, list(tmp_path.iterdir()))
    assert next(tmp_path.glob("run.*Z.blf")).read_bytes() == b"run.blf"
    again = run_files(None, str(cap), str(rrd), str(png))  # nothing there: nothing moved
    assert again.capture == cap and len(list(tmp_path.glob("run.*Z.blf"))) == 1


def _sidecar(path: Path, pid: int, state: str = "running") -> None:
    write_sidecar(path, {"run": "r", "state": state, "pid": pid, "started": "then"})


def test_a_run_left_running_by_a_gone_process_is_labelled_killed(tmp_path: Path) -> None:
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    side = tmp_path / "capture.json"
    _sidecar(side, int(gone.stdout))
    assert label_if_killed(side)
    doc = read_sidecar(side)
    assert doc["state"] == "killed" and "found_killed" in doc
    assert not label_if_killed(side)  # once
    _sidecar(side, int(gone.stdout), "ended")
    assert not label_if_killed(side) and read_sidecar(side)["state"] == "ended"


def test_a_daemon_still_running_is_not_labelled_killed(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "sdc-hil"])
    try:
        side = tmp_path / "capture.json"
        _sidecar(side, proc.pid)
        assert not label_if_killed(side) and read_sidecar(side)["state"] == "running"
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("content", [b"{not json", b"[]", b'{"version": 99}',
                                     b"{" * 100_000, b" " * (2 << 20)])
def test_a_corrupt_sidecar_is_one_line_and_never_relabelled(content: bytes,
                                                            tmp_path: Path) -> None:
    side = tmp_path / "capture.json"
    side.write_bytes(content)
    with pytest.raises(SdcError) as info:
        read_sidecar(side)
    assert "\n" not in str(info.value) and str(side) in str(info.value)
    assert not label_if_killed(side) and side.read_bytes() == content


def test_recording_dir_and_fixed_paths_together_are_refused(tmp_path: Path) -> None:
    cfg = tmp_path / "daemon.yaml"
    cfg.write_text("scenario: table2_group1\nstart: scenario\n"
                   "recording: {dir: runs, capture: run.blf}\n")
    with pytest.raises(ConfigError, match="leave out rrd, summary_png and capture"):
        load_service_config(cfg)
    cfg.write_text("scenario: table2_group1\nstart: scenario\nrecording: {dir: runs, "
                   "keep_runs: 0}\n")
    with pytest.raises(ConfigError, match="keep_runs"):
        load_service_config(cfg)


# --- the cycle log ---------------------------------------------------------------------------


def _row(i: int) -> CycleRow:
    x = np.array([i, -i, 2 * i, 0.5], dtype=float)
    return CycleRow(i * 2e-3, x, 0.1 * i, -0.5, 0.5, 0.01 * i, np.zeros(2), 0.0, 0.0, 0.0, 0.0,
                    0.0, 0.0, 0.0, 0.0, i % 3 != 0, int(Mode.ENABLED))


def test_the_cycle_log_reads_back_whole_records_only(tmp_path: Path) -> None:
    path = tmp_path / "c.cycles"
    log = CycleLog(path)
    for i in range(500):
        log.append(_row(i))
    log.close()
    log.close()
    rec = read_cycle_log(path)
    assert rec.size == 500 and log.cycles == 500
    np.testing.assert_array_equal(rec["x"][:, 2], 2.0 * np.arange(500))
    np.testing.assert_array_equal(rec["valid"], np.arange(500) % 3 != 0)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    cut = tmp_path / "cut.cycles"  # a kill in the middle of a write
    cut.write_bytes(path.read_bytes()[: 16 + 100 * RECORD.itemsize + 7])
    assert read_cycle_log(cut).size == 100


def test_a_bad_cycle_log_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.cycles"
    bad.write_bytes(b"not a cycle log at all")
    with pytest.raises(CycleLogError, match="not a cycle log"):
        read_cycle_log(bad)
    fifo = tmp_path / "fifo.cycles"
    os.mkfifo(fifo)
    with pytest.raises(CycleLogError, match="not a regular file"):
        read_cycle_log(fifo)
    with pytest.raises(CycleLogError, match="cannot read"):
        read_cycle_log(tmp_path / "missing.cycles")


# --- the daemon end to end ---------------------------------------------------------------------


def write_config(tmp: Path, start_mode: str) -> Path:
    # SCHED_FIFO where permitted, as deployed: without it, beside a CPU-bound job in CI, the
    # killed run's enabled stretch ended at cycle 807 of 1508.
    cfg = tmp / "daemon.yaml"
    cfg.write_text(textwrap.dedent(f"""\
        scenario: table2_group1
        start: {start_mode}
        socket: {{path: sdc-hil.sock, mode: 0660}}
        limits: {{hard: {{lower: -0.6, upper: 0.6}}, soft_file: limits.yaml}}
        jog: {{speed: 0.5}}
        recording: {{dir: runs}}
        realtime: {{fifo_priority: 50}}
    """))
    return cfg


def cycles_on_disk(run_dir: Path) -> int:
    try:
        return int(read_cycle_log(run_dir / "capture.cycles").size)
    except CycleLogError:
        return 0


def replay_json(capture: Path, tmp: Path, *args: str) -> dict:
    out = tmp / f"replay-{time.monotonic_ns()}.json"
    assert main(["replay", str(capture), *args, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def assert_within(live: dict, replayed: dict, rtol: float = METRICS_RTOL) -> None:
    for key in ("rmse", "mae", "max_violation"):
        assert (live[key] is None) == (replayed[key] is None), key
        if live[key] is not None:
            np.testing.assert_allclose(replayed[key], live[key], rtol=rtol, atol=1e-12,
                                       err_msg=key)


def stop(d: Daemon) -> int:
    d.proc.send_signal(signal.SIGTERM)
    return d.wait(60)


def test_a_sigkill_mid_run_keeps_the_run_and_its_replay_reports_the_live_metrics(
        tmp_path: Path, daemons: list[Daemon], rerun_env: dict[str, str]) -> None:
    """The acceptance: after a SIGKILL in motion (past the 6.66 N m load step), the next start
    keeps the killed run's recordings, labelled; the README's verify command passes on its
    .rrd; its capture replays to its last complete cycle with the live run's metrics."""
    write_config(tmp_path, "scenario")
    d, _ = start(tmp_path, daemons)
    runs = tmp_path / "runs"
    killed = (runs / LATEST).resolve()
    deadline = time.monotonic() + 120
    while cycles_on_disk(killed) < 1500:  # 3 s of the scenario at 500 Hz: past the step
        assert d.proc.poll() is None and time.monotonic() < deadline, d.stderr
        time.sleep(0.1)
    d.proc.send_signal(signal.SIGKILL)
    d.wait()
    before = {p.name: p.stat().st_size for p in killed.iterdir()}
    assert {"capture.blf", "capture.json", "capture.cycles", "run.rrd"} <= set(before)
    assert read_sidecar(killed / "capture.json")["state"] == "running"

    d2, _ = start(tmp_path, daemons)  # the next start, as Restart= would do it
    assert stop(d2) == 0, d2.stderr
    assert "labelled killed" in d2.stderr
    assert (runs / LATEST).resolve() != killed
    after = {p.name: p.stat().st_size for p in killed.iterdir()}
    del after["capture.json"], before["capture.json"]  # relabelled: checked below
    assert after == before  # every recording kept whole
    assert read_sidecar(killed / "capture.json")["state"] == "killed"
    assert read_sidecar((runs / LATEST) / "capture.json")["state"] == "ended"
    for p in killed.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p

    verify = subprocess.run([str(RERUN), "rrd", "verify", "--check-footers=false",
                             str(killed / "run.rrd")], env=rerun_env, capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr

    r = replay_json(killed / "capture.blf", tmp_path)
    assert r["closed"] is False and r["period_s"] == pytest.approx(2e-3)
    assert r["cycles"] >= 1400 and r["segments"] == [[0, r["cycles"]]]
    assert r["agreement"]["within_lsb"] >= AGREEMENT
    assert_within(r["live"], r["replayed"])
    # The live loop's torques as the Rerun recording has them (another writer, another
    # file): the cycle log holds the same, for every cycle both have.
    log = read_cycle_log(killed / "capture.cycles")
    cycles, _, torque = read_series(killed / "run.rrd", "torque/command")
    assert cycles.size >= 500
    n = min(cycles.size, log.size)
    np.testing.assert_array_equal(cycles[:n], np.arange(n))
    np.testing.assert_allclose(log["u"][:n], torque[:n], rtol=0, atol=1e-12)
    # Without the sidecar: the scenario's reference at the period given, as before (its cycle
    # times from the SYNC timestamps, which a loaded machine can blur: not compared here).
    old = replay_json(killed / "capture.blf", tmp_path, "--no-sidecar", "--period-s", "0.002")
    # It reads the capture to its last complete cycle, the sidecar's replay stops with the
    # cycle log: each file was handed to the OS every FLUSH_INTERVAL_S, at its own moments, so
    # the two ends differ by at most that much (1528 against 1501 cycles in one run). Its
    # steps are periods on the capture's SYNC timestamps, which a loaded host spreads.
    assert abs(old["cycles"] - r["cycles"]) <= FLUSH_INTERVAL_S / 2e-3 + 1
    assert old["steps"] >= old["cycles"]


def test_a_start_disabled_run_replays_its_enabled_stretches(tmp_path: Path,
                                                            daemons: list[Daemon]) -> None:
    """Two enables, a jog, a sine and a disable fade; then the capture replays with the
    operator's references, and without its sidecar it is refused with the reason."""
    write_config(tmp_path, "disabled")
    d, sock = start(tmp_path, daemons)
    run_dir = (tmp_path / "runs" / LATEST).resolve()

    def enabled() -> None:
        assert request(sock, "enable")["ok"]
        wait_for(sock, lambda s: s["state"] == "enabled")

    def cycles() -> int:
        return int(request(sock, "status")["loop"]["cycles"])

    enabled()
    assert request(sock, "jog", to=0.2, speed=0.5)["ok"]
    wait_for(sock, lambda s: abs(s["joint"]["link"] - 0.2) < 0.01, 60)
    assert request(sock, "reference", kind="sine", amplitude=0.05, frequency=1.0,
                   offset=0.2)["ok"], "sine refused"
    k = cycles()
    wait_for(sock, lambda s: s["loop"]["cycles"] > k + 500, 60)
    assert request(sock, "disable")["ok"]
    wait_for(sock, lambda s: s["state"] == "disabled")
    enabled()
    assert request(sock, "jog", to=0.0, speed=0.5)["ok"]
    k = cycles()
    wait_for(sock, lambda s: s["loop"]["cycles"] > k + 300, 60)
    assert stop(d) == 0, d.stderr
    live = d.result()["measured_tracking"]

    capture = run_dir / "capture.blf"
    r = replay_json(capture, tmp_path)
    assert r["closed"] is True and r["start"] == "disabled"
    assert r["period_s"] == pytest.approx(2e-3)  # the sidecar's, not the scenario's 1 ms
    assert len(r["segments"]) == 2 and r["segments"][0][0] > 0
    assert r["agreement"]["within_lsb"] >= AGREEMENT and r["agreement"]["cycles"] > 800
    assert_within(live, r["live"])  # the daemon's own exit figures
    assert_within(live, r["replayed"])

    # A corrupt sidecar: one line, exit 2; ignored with --no-sidecar.
    side = run_dir / "capture.json"
    good = side.read_bytes()
    side.write_bytes(good[: len(good) // 2])
    assert main(["replay", str(capture)]) == 2
    with pytest.raises(SdcError, match="not a sidecar: bad JSON"):
        replay_with_args(capture)
    # Without it (--no-sidecar): the capture's 2 ms SYNCs are not the scenario's 1 ms ...
    with pytest.raises(SdcError, match="not the period of this run"):
        replay_with_args(capture, "--no-sidecar")
    # ... and at 2 ms the operator's references are missing: refused with where they are.
    with pytest.raises(SdcError, match="cycle log"):
        replay_with_args(capture, "--no-sidecar", "--period-s", "0.002")
    side.write_bytes(good)


def replay_with_args(capture: Path, *args: str) -> None:
    """The replay command's handler without main's error handling (to see the error)."""
    from sdc_hil.cli import build_parser

    ns = build_parser().parse_args(["replay", str(capture), *args])
    ns.func(ns)


def test_a_run_never_enabled_has_nothing_to_replay_and_says_so(
        tmp_path: Path, daemons: list[Daemon], capsys: pytest.CaptureFixture[str]) -> None:
    write_config(tmp_path, "disabled")
    d, sock = start(tmp_path, daemons)
    wait_for(sock, lambda s: s["loop"]["cycles"] > 200, 60)
    assert stop(d) == 0, d.stderr
    capture = (tmp_path / "runs" / LATEST / "capture.blf")
    capsys.readouterr()
    assert main(["replay", str(capture)]) == 0
    assert "never enabled" in capsys.readouterr().out
    assert main(["replay", str(capture), "--no-sidecar", "--period-s", "0.002"]) == 0
    assert "never enabled" in capsys.readouterr().out


def _paced(sync_time: np.ndarray) -> CapturedRun:
    n = sync_time.size
    z = np.zeros(n)
    return CapturedRun(None, 4 * n, np.arange(n), sync_time, np.zeros((n, 4)),
                       np.ones(n, bool), np.zeros(n, bool), z, z, True, math.nan, 0, {}, 0)


@pytest.mark.parametrize("seed", range(5))
def test_a_capture_read_at_the_wrong_period_is_refused_without_a_sidecar(seed: int) -> None:
    """Class 6: a 2 ms capture read at 1 ms (the issue's 1521 skipped periods), or at 4 ms.
    SYNCs on a 2 ms grid, 30 % of them skipping 1-3 periods and 20 % woken up to 0.9 of a
    period late: at 2 ms it passes, at 1 ms and 4 ms it is refused with the spacing."""
    rng = np.random.default_rng(seed)
    ts, n = 2e-3, 2000
    steps = 1 + (rng.random(n - 1) < 0.3) * rng.integers(1, 4, n - 1)
    k = np.concatenate([[0], np.cumsum(steps)])
    late = rng.gamma(2.0, 30e-6, n) + (rng.random(n) < 0.2) * rng.uniform(0, 0.9 * ts, n)
    run = _paced(1.7e9 + k * ts + late)
    s = load_named("table2_group1", trials=None)
    check_period(run, at_period(s, ts), Path("c.blf"))
    for wrong in (1e-3, 4e-3):
        with pytest.raises(SdcError, match="not the period of this run"):
            check_period(run, at_period(s, wrong), Path("c.blf"))
