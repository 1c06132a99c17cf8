"""The command socket end to end: `sdc-hil run --config` with the emulated drive, driven by the
CLI verbs an operator types, and hostile clients against the running loop.

The daemon is its own process (as under systemd), paced at 500 Hz with the drive emulator in
it (see test_service.py for why in process, and why 2 ms); the verbs are `python -m
sdc_hil.cli VERB --socket PATH` processes. The hostile clients run in a process of their own,
so they compete with the daemon as a real client would and not through this test's GIL.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from sdc_hil.bus.frames import ControlWord
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.service.command.client import request
from sdc_hil.service.command.operator import load_soft_limits
from tests.conftest import RERUN
from tests.test_service import PERIOD_MS, REPO, Daemon, start_daemon, wait_cycles
from tests.test_telemetry import read_series

pytestmark = pytest.mark.timeout(300)


def write_config(tmp: Path, extra: str = "") -> Path:
    cfg = tmp / "daemon.yaml"
    cfg.write_text(extra + textwrap.dedent("""\
        scenario: table2_group1
        start: disabled
        socket:
          path: sdc-hil.sock
          mode: 0660
        limits:
          hard: {lower: -0.6, upper: 0.6}
          soft_file: limits.yaml
        jog:
          speed: 0.5
    """))
    return cfg


def start(tmp: Path, daemons: list[Daemon], census: Path | None = None) -> tuple[Daemon, Path]:
    cfg = tmp / "daemon.yaml"
    d = start_daemon(tmp, None, "--config", str(cfg if cfg.exists() else write_config(tmp)),
                     census=census)
    daemons.append(d)
    sock = tmp / "sdc-hil.sock"
    deadline = time.monotonic() + 60
    while True:
        assert d.proc.poll() is None, d.stderr
        assert time.monotonic() < deadline, "the daemon did not answer on its socket"
        try:
            if request(sock, "status")["joint"] is not None:
                return d, sock
        except Exception:  # noqa: BLE001 - not listening yet
            pass
        time.sleep(0.2)


def cli(sock: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sdc_hil.cli", *args, "--socket", str(sock)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)


def wait_for(sock: Path, what, timeout_s: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        status = request(sock, "status")
        if what(status):
            return status
        assert time.monotonic() < deadline, status
        time.sleep(0.1)


def test_the_verbs_move_and_stop_the_emulated_joint(tmp_path: Path,
                                                    daemons: list[Daemon]) -> None:
    d, sock = start(tmp_path, daemons)
    shown = cli(sock, "status")
    assert shown.returncode == 0, shown.stderr
    assert "State: disabled" in shown.stdout and "sdc_mpc at 500 Hz" in shown.stdout

    refused = cli(sock, "jog", "--to", "0.1")
    assert refused.returncode == 1 and "`sdc-hil enable` first" in refused.stderr
    assert cli(sock, "enable").returncode == 0
    wait_for(sock, lambda s: s["state"] == "enabled")

    beyond = cli(sock, "jog", "--to", "0.55")
    assert beyond.returncode == 1
    assert "beyond the soft limits [-0.5, 0.5]" in beyond.stderr
    hard = cli(sock, "limits", "set", "--lower", "-0.8", "--upper", "0.3")
    assert hard.returncode == 1 and "outside the rig's hard limits" in hard.stderr

    assert cli(sock, "jog", "--to", "0.2").returncode == 0  # at the configured 0.5 rad/s
    s = wait_for(sock, lambda s: abs(s["joint"]["motor"] - 0.2) < 5e-3
                 and s["reference"]["value"] == 0.2)
    assert s["fault"] is None

    narrowed = cli(sock, "limits", "set", "--lower", "-0.4", "--upper", "0.3")
    assert narrowed.returncode == 0, narrowed.stderr
    assert load_soft_limits(tmp_path / "limits.yaml", AngleLimits(-0.6, 0.6)) == AngleLimits(
        -0.4, 0.3)
    assert "[-0.400, 0.300]" in cli(sock, "limits", "show").stdout
    assert cli(sock, "jog", "--to", "0.35").returncode == 1

    sine = cli(sock, "reference", "sine", "--amplitude", "0.05", "--frequency", "1",
               "--offset", "0.2")
    assert sine.returncode == 0, sine.stderr
    assert cli(sock, "disable").returncode == 0
    wait_for(sock, lambda s: s["state"] == "disabled" and s["drive"]["state"] == "disabled")

    assert cli(sock, "enable").returncode == 0
    wait_for(sock, lambda s: s["state"] == "enabled")
    assert cli(sock, "stop").returncode == 0
    s = wait_for(sock, lambda s: s["drive"]["state"] == "fault")
    assert s["state"] == "fault" and s["drive"]["fault"] == "QUICK_STOP" and s["torque"] == 0.0
    in_fault = cli(sock, "disable")  # not "already fault", exit 0
    assert in_fault.returncode == 1 and "in safe stop (quick stop by the operator)" in \
        in_fault.stderr and "`sdc-hil reset`" in in_fault.stderr
    assert cli(sock, "reset").returncode == 0
    wait_for(sock, lambda s: s["state"] == "disabled" and s["drive"]["state"] == "disabled")

    as_json = cli(sock, "status", "--json")
    assert json.loads(as_json.stdout)["faults"] == 1
    d.proc.send_signal(signal.SIGTERM)
    assert d.wait() == 0, d.stderr
    assert not sock.exists()  # the server removes its socket file


HOSTILE = textwrap.dedent("""\
    import socket, sys, time
    path, seconds, decoy = sys.argv[1], float(sys.argv[2]), sys.argv[3] == "decoy"
    peers = []
    def connect():
        if decoy:  # the same work on this side, against socket pairs nobody serves or reads
            s, peer = socket.socketpair()
            peers.append(peer)
        else:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(path)
        s.setblocking(False)
        return s
    half = connect(); half.send(b'{"cmd": "sta')               # never finished
    big = connect()                                            # 1 MB without a newline
    deaf = connect()                                           # asks, never reads
    garbage = connect()
    end = time.monotonic() + seconds
    sent = 0
    while time.monotonic() < end:
        for s, data in ((big, b"x" * 4096), (deaf, b'{"cmd": "status"}\\n' * 64),
                        (garbage, b"\\xff{not json]\\n" * 64)):
            try:
                sent += s.send(data)
            except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                pass
        time.sleep(0.001)
    print(sent)
""")


def misses(sock: Path) -> tuple[int, int]:
    loop = request(sock, "status")["loop"]
    return loop["deadline_misses"], loop["cycles"]


def test_hostile_clients_work_runs_in_the_loops_idle_time_only(tmp_path: Path,
                                                               daemons: list[Daemon]) -> None:
    """The server's work for hostile clients (their requests answered, their hang-ups) runs
    in the loop's idle time only: no piece starts inside a control cycle, or without room for
    its expected cost (the longest piece lately) before the next cycle's deadline, unless it
    found no idle time in max_wait_s. A piece that takes longer than that can still run into
    the cycle; how often depends on the host's speed (one in 956 with a CPU-bound job beside
    the suite), so it is printed, and only held to a minority. Checked on the daemon's own
    record of its event loop (tests/loop_census.py), since its deadline misses alone swing with
    the host's load more than the clients could move them: they are printed, not asserted."""
    write_config(tmp_path, "realtime: {fifo_priority: 80}\n")  # as deployed, where permitted
    census = tmp_path / "census.npz"
    d, sock = start(tmp_path, daemons, census)
    assert request(sock, "enable")["ok"]
    wait_for(sock, lambda s: s["state"] == "enabled")
    seconds = 2.0

    def window(code: str, target: str) -> tuple[float, float, int, int]:
        """(deadline-miss ratio, cycles run per period of wall time, start, end) of one client
        run; the times in time.monotonic_ns()."""
        m0, c0 = misses(sock)
        t0 = time.monotonic_ns()
        run = subprocess.run([sys.executable, "-c", code, str(sock), str(seconds), target],
                             capture_output=True, text=True, timeout=60)
        t1 = time.monotonic_ns()
        assert run.returncode == 0, run.stderr
        m1, c1 = misses(sock)
        periods = (t1 - t0) / 1e6 / PERIOD_MS
        return (m1 - m0) / (c1 - c0), (c1 - c0) / periods, t0, t1

    idle = window("import sys, time; time.sleep(float(sys.argv[2]))", "")
    decoy, attacked = [window(HOSTILE, "decoy")], []
    for _ in range(5):  # interleaved: decoy, attacked, decoy, ... decoy
        attacked.append(window(HOSTILE, "daemon"))
        decoy.append(window(HOSTILE, "decoy"))
    s = request(sock, "status")
    assert s["state"] == "enabled" and s["fault"] is None
    # The loop is not stalled: it ran its cycles through every attack (a client holding it
    # for 0.4 s of a window would fail this).
    assert min(w[1] for w in attacked) >= 0.8, attacked
    d.proc.send_signal(signal.SIGTERM)
    assert d.wait() == 0, d.stderr

    with np.load(census) as record:
        cycles, pieces, full = record["cycles"], record["pieces"], bool(record["full"])
    assert not full, "the census filled up: raise its capacity"
    during = np.zeros(len(pieces), bool)
    for _, _, t0, t1 in attacked:
        during |= (pieces[:, 0] >= t0) & (pieces[:, 0] < t1)
    attack = pieces[during]
    assert len(attack) >= 20 * len(attacked), len(attack)  # served: at least 10 bad ones each
    due, starved = next_deadline(cycles, attack), attack[:, 2] == 1
    began, cpu, need = attack[:, 0], attack[:, 1], attack[:, 3]
    late, unfit, over = began + cpu > due, began + need > due, cpu > need
    cpu_us = cpu / 1e3
    text = (f"real time: {s['realtime']}; {len(attack)} pieces of work in the attacks (CPU "
            f"p50 {np.median(cpu_us):.0f} us, max {cpu_us.max():.0f} us): {late.sum()} ran into "
            f"a cycle, {starved.sum()} had found no idle time, {(late & starved).sum()} both, "
            f"{over.sum()} took longer than expected ({(late & over).sum()} of them ran into a "
            "cycle). "
            f"Deadline misses in 2 s windows: idle {idle[0]:.2%}; the same clients against "
            "socket pairs " + " ".join(f"{w[0]:.2%}" for w in decoy)
            + "; against the daemon " + " ".join(f"{w[0]:.2%}" for w in attacked))
    print(text)
    assert not np.any(unfit & ~starved), text  # only a piece that had waited in vain
    assert not np.all(starved), text  # the idle time is found at all
    assert over.sum() < (~over).sum(), text  # the expected cost is what pieces take


def next_deadline(cycles: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """For each piece, the deadline of the cycle after the last one that had ended when it
    began: work not done by then ran into a control cycle. One begun inside a cycle meets that
    cycle's deadline, already past; one after the last cycle meets none."""
    deadline, end = cycles[:, 0], cycles[:, 1]
    following = np.searchsorted(end, pieces[:, 0], side="right")  # index of the next cycle
    return np.append(deadline, np.iinfo(np.int64).max)[following]


def test_a_second_daemon_on_the_same_socket_is_refused(tmp_path: Path,
                                                       daemons: list[Daemon]) -> None:
    """Refused before it opens anything: the first daemon's capture stays whole."""
    cfg = write_config(tmp_path)
    with cfg.open("a") as f:
        f.write("recording:\n  capture: run.blf\n")
    first, sock = start(tmp_path, daemons)
    (tmp_path / "second").mkdir()
    second = start_daemon(tmp_path / "second", None, "--config", str(cfg))
    daemons.append(second)
    assert second.wait() == 2
    assert f"another sdc-hil daemon is listening on {sock}" in second.stderr
    assert socket.socket(socket.AF_UNIX).connect_ex(str(sock)) == 0  # the first still is
    first.proc.send_signal(signal.SIGTERM)
    assert first.wait() == 0, first.stderr
    frames = list(can.LogReader(tmp_path / "run.blf"))
    assert len(frames) > 1000  # a few seconds of SYNC, feedback and torque frames


@pytest.mark.parametrize("socket_keys", ["mode: 0666", "mode: 0604", "owner: nobody"])
def test_a_socket_anyone_could_command_through_is_refused_at_start(
        tmp_path: Path, daemons: list[Daemon], socket_keys: str) -> None:
    cfg = write_config(tmp_path).read_text().replace("  mode: 0660", f"  {socket_keys}")
    (tmp_path / "daemon.yaml").write_text(cfg)
    d = start_daemon(tmp_path, None, "--config", str(tmp_path / "daemon.yaml"))
    daemons.append(d)
    assert d.wait() == 2
    said = [line for line in d.stderr.splitlines() if "error" in line.lower()]
    assert len(said) == 1 and said[0].startswith("sdc-hil: error: command socket "), said
    assert "refused" in said[0] and "Traceback" not in d.stderr
    assert not (tmp_path / "sdc-hil.sock").exists()


def test_stop_gets_through_eight_pollers(tmp_path: Path, daemons: list[Daemon]) -> None:
    """Eight clients polling status hold every slot (none idle long enough to be closed):
    `sdc-hil stop` and `disable` still work, every try; `status` is refused meanwhile."""
    d, sock = start(tmp_path, daemons)
    assert cli(sock, "enable").returncode == 0
    wait_for(sock, lambda s: s["state"] == "enabled")
    quit_, held = threading.Event(), []

    def poll() -> None:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(30)
            s.connect(str(sock))
            held.append(s)
            f = s.makefile("rb")
            with contextlib.suppress(OSError):
                while not quit_.is_set():
                    s.sendall(b'{"cmd": "status"}\n')
                    assert f.readline().startswith(b'{"id":null,"ok":true')
                    quit_.wait(0.5)

    pollers = [threading.Thread(target=poll) for _ in range(8)]
    for t in pollers:
        t.start()
    try:
        while len(held) < 8:
            time.sleep(0.05)
        time.sleep(0.5)
        status = cli(sock, "status")
        assert status.returncode == 1 and "too many clients (8)" in status.stderr
        disabled = cli(sock, "disable")
        assert disabled.returncode == 0, disabled.stderr
        assert disabled.stdout.startswith("disabling: torque to zero")
        for _ in range(3):
            stopped = cli(sock, "stop")
            assert stopped.returncode == 0, stopped.stderr
    finally:
        quit_.set()
        for t in pollers:
            t.join(30)
    s = wait_for(sock, lambda s: s["state"] == "fault")
    assert s["fault"] == "quick stop by the operator"
    assert "Traceback" not in d.stderr


def test_sigterm_in_motion_leaves_complete_recordings(tmp_path: Path, daemons: list[Daemon],
                                                      rerun_env: dict[str, str]) -> None:
    """Issue 4, acceptance 2: SIGTERM while the joint holds against the load step. The torque
    ramps to zero and the drive is disabled; the Rerun recording verifies and holds every
    cycle the loop ran, the CAN capture reads back with python-can, and the PNG is there."""
    rrd, blf, png = tmp_path / "run.rrd", tmp_path / "run.blf", tmp_path / "run.png"
    sock = tmp_path / "sdc-hil.sock"
    d = start_daemon(tmp_path, None, "--record", str(rrd), "--capture", str(blf),
                     "--summary", str(png), "--socket", str(sock))
    daemons.append(d)
    # 2.5 s of plant time (cycles; a loaded host's skipped periods do not advance the plant):
    # past the 6.66 N m load step of 1.6 s, in motion, the torque far from 0.
    wait_cycles(d, sock, round(2.5 / (PERIOD_MS / 1e3)))
    d.proc.send_signal(signal.SIGTERM)
    assert d.wait() == 0, d.stderr
    run = d.result()
    assert run["stopped"] == "ramp" and abs(run["stop_torques"][0]) > 1.0
    assert run["stop_torques"][-1] == 0.0
    assert run["emulated_drive"]["state"] == "disabled"

    verify = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], env=rerun_env,
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    cycles, _, torque = read_series(rrd, "torque/command")
    assert len(cycles) == run["cycles"]  # every cycle, the ramp's last zero included
    np.testing.assert_array_equal(cycles, np.arange(run["cycles"]))
    np.testing.assert_allclose(torque[-len(run["stop_torques"]):], run["stop_torques"],
                               rtol=0, atol=1e-12)

    frames = list(can.LogReader(blf))
    torque_frames = [m for m in frames if m.arbitration_id == 0x201]
    assert len(torque_frames) == run["cycles"] + 1  # one a cycle, and the final DISABLE
    assert torque_frames[-1].data[2] == ControlWord.DISABLE
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
