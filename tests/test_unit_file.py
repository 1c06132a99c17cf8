"""Issue 13, class 9: the systemd unit is sandboxed, and the daemon still runs under it.

`systemd-analyze security --offline=yes` scores the unit file (no systemd needed as PID 1).
Where this machine allows, the daemon then runs the way the unit starts it: SCHED_FIFO 80 set
before exec (chrt, as CPUSchedulingPolicy= does), no capabilities at all (an empty bounding
set, no_new_privs), MemoryDenyWriteExecute's kernel equivalent (prctl PR_SET_MDWE, kept
across exec), under strace: every system call it makes must be in the unit's
SystemCallFilter= and every socket family in its RestrictAddressFamilies=. What this cannot
check (systemd itself applying the filter, LimitMEMLOCK, a CAN interface) is in
docs/operations.md#the-units-sandbox.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

from tests.test_service import REPO

UNIT = REPO / "tools" / "sdc-hil.service"
MAX_EXPOSURE = 4.0  # the acceptance
STOP_TIMEOUT_MIN_S = 20  # above SIGTERM-to-exit after a 60 s record (docs/operations.md)
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1

pytestmark = pytest.mark.timeout(300)


def service_section() -> dict[str, list[str]]:
    """[Service] keys with every value given (SystemCallFilter= may appear twice)."""
    keys: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
        elif section == "[Service]":
            key, _, value = line.partition("=")
            keys.setdefault(key, []).append(value)
    return keys


def one(keys: dict[str, list[str]], key: str) -> str:
    assert len(keys.get(key, [])) == 1, (key, keys.get(key))
    return keys[key][0]


def test_the_unit_drops_everything_the_daemon_does_not_need() -> None:
    k = service_section()
    assert one(k, "CapabilityBoundingSet") == "" and one(k, "AmbientCapabilities") == ""
    assert set(one(k, "RestrictAddressFamilies").split()) == {"AF_UNIX", "AF_CAN", "AF_NETLINK"}
    assert one(k, "UMask") == "0077"
    for key in ("NoNewPrivileges", "MemoryDenyWriteExecute", "LockPersonality",
                "RestrictNamespaces", "ProtectKernelTunables", "ProtectKernelModules",
                "ProtectKernelLogs", "ProtectClock", "ProtectHostname", "PrivateDevices",
                "ProtectControlGroups", "RestrictSUIDSGID"):
        assert one(k, key) == "yes", key
    assert "RestrictRealtime" not in k  # SCHED_FIFO is the point
    # The real-time settings the daemon gets its knobs from, without a capability.
    assert one(k, "CPUSchedulingPolicy") == "fifo"
    assert int(one(k, "LimitRTPRIO")) >= int(one(k, "CPUSchedulingPriority"))
    assert one(k, "LimitMEMLOCK") == "infinity"
    assert int(one(k, "TimeoutStopSec").removesuffix("s")) >= STOP_TIMEOUT_MIN_S


def test_systemd_analyze_scores_the_unit_at_most_4() -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("no systemd-analyze here (apt-get install systemd)")
    out = subprocess.run([tool, "security", "--offline=yes", str(UNIT)], capture_output=True,
                         text=True, timeout=120)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", out.stdout + out.stderr)
    assert m is not None, out.stdout + out.stderr
    assert float(m.group(1)) <= MAX_EXPOSURE, out.stdout


@cache
def syscall_group(name: str) -> frozenset[str]:
    out = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    names: set[str] = set()
    for line in out.splitlines()[1:]:
        word = line.strip().split(" ")[0]
        if not word or word.startswith("#"):
            continue
        names |= syscall_group(word) if word.startswith("@") else {word}
    return frozenset(names)


def allowed_syscalls(keys: dict[str, list[str]]) -> set[str]:
    """The allow lists of SystemCallFilter= less its ~deny lists, as systemd combines them."""
    allow: set[str] = set()
    deny: set[str] = set()
    for value in keys["SystemCallFilter"]:
        target = deny if value.startswith("~") else allow
        for item in value.removeprefix("~").split():
            target |= syscall_group(item) if item.startswith("@") else {item}
    return allow - deny


def _mdwe_available() -> bool:
    """PR_SET_MDWE (Linux 6.3) in a child, so this process keeps executable mappings."""
    code = ("import ctypes, sys; l = ctypes.CDLL(None, use_errno=True); "
            f"sys.exit(l.prctl({PR_SET_MDWE}, {PR_MDWE_REFUSE_EXEC_GAIN}, 0, 0, 0) != 0)")
    return subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0


def test_the_daemon_runs_under_the_units_sandbox(tmp_path: Path) -> None:
    missing = [t for t in ("strace", "setpriv", "chrt", "systemd-analyze")
               if shutil.which(t) is None]
    if missing or os.geteuid() != 0:
        pytest.skip(f"needs root and {', '.join(missing) or 'these tools'}")
    if not _mdwe_available():
        pytest.skip("no PR_SET_MDWE in this kernel (Linux 6.3+)")
    keys = service_section()
    wrapper = tmp_path / "mdwe.py"
    wrapper.write_text(
        "import ctypes, os, sys\n"
        "libc = ctypes.CDLL(None, use_errno=True)\n"
        f"if libc.prctl({PR_SET_MDWE}, {PR_MDWE_REFUSE_EXEC_GAIN}, 0, 0, 0) != 0:\n"
        "    sys.exit('PR_SET_MDWE failed')\n"
        "os.execv(sys.argv[1], sys.argv[1:])\n")
    cpu = min(os.sched_getaffinity(0))
    priority = one(keys, "CPUSchedulingPriority")
    trace, out = tmp_path / "strace.txt", tmp_path / "run.json"
    # Paced, as a rig runs, but the plant steps once per SYNC: under strace the loop misses
    # nearly every deadline, and on the wall clock how far the joint drifts meanwhile (to a
    # trip past its limit, or not) depended on how slow the machine was.
    daemon = [sys.executable, "-m", "sdc_hil.cli", "run", "--scenario", "table2_group1",
              "--emulate", "--emulate-clock", "lockstep",
              "--emulate-watchdog-ms", "100000", "--watchdog-cycles", "100000",
              "--seconds", "2", "--cpu", str(cpu), "--socket", str(tmp_path / "s.sock"),
              "--recording-dir", str(tmp_path / "runs"), "--json", str(out)]
    # -s: whole strings in the trace (the default 32 bytes cut a long checkout path short)
    cmd = ["strace", "-f", "-qq", "-s", "4096", "-o", str(trace), "chrt", "-f", priority,
           "setpriv", "--no-new-privs", "--bounding-set=-all", "--inh-caps=-all",
           sys.executable, str(wrapper), *daemon]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    applied = json.loads(out.read_text())["realtime"]["applied"]
    assert f"SCHED_FIFO {priority}" in applied and f"CPU {cpu}" in applied, applied
    lines = trace.read_text().splitlines()
    # From the daemon's exec on: systemd applies the filter at ExecStart='s execve.
    exec_line = f'execve("{sys.executable}", ["{sys.executable}", "-m", "sdc_hil.cli"'
    first = next(i for i, line in enumerate(lines) if exec_line in line)
    used = {m.group(1) for line in lines[first:] if (m := re.match(r"\d+\s+(\w+)\(", line))}
    assert len(used) > 20, lines[first:first + 5]
    assert used - allowed_syscalls(keys) == set(), "outside the unit's SystemCallFilter="
    families = {m.group(1) for line in lines[first:]
                if (m := re.search(r"\bsocket\((AF_\w+)", line))}
    assert "AF_UNIX" in families  # the command socket
    assert families <= set(one(keys, "RestrictAddressFamilies").split())
