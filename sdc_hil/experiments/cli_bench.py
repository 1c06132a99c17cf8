"""`sdc-hil bench --cli`: how long each operator verb takes, start to exit, with no daemon.

Each verb runs as the operator runs it: a fresh interpreter executing the `sdc-hil` entry point
(the console script's two lines), its socket a path where no daemon listens, so it answers
"no sdc-hil daemon" and exits 3 (`--help` exits 0). That is the verb's own cost: the
interpreter's start, the imports, the parser, the one connect; with a daemon running, the reply
adds what the daemon's status takes (docs/operations.md). The rounds are interleaved (every verb
once, then again) so a burst of load on the shared machine hits all verbs alike; the first
round is printed beside the best and the median of all, and the least CPU time (user and
system) a run took, which a loaded machine inflates less than the wall time. `python -c pass`
is the floor.
"""

from __future__ import annotations

import compileall
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

from sdc_hil.errors import SdcError
from sdc_hil.fileio import write_json_atomic
from sdc_hil.tables import Column, Table

TARGET_S = 0.15  # issue 13: every operator verb answers within this, with no daemon running
RUNS = 10
ENTRY = "import sys; from sdc_hil.cli import main; sys.exit(main())"  # the console script
FLOOR = "python -c pass"
# (what is shown, argv); {csv} is a small trajectory file the bench writes.
VERBS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("sdc-hil --help", ("--help",)),
    ("status", ("status",)),
    ("status --json", ("status", "--json")),
    ("enable", ("enable",)),
    ("disable", ("disable",)),
    ("stop", ("stop",)),
    ("reset", ("reset",)),
    ("jog --to", ("jog", "--to", "0.1")),
    ("jog --by --speed", ("jog", "--by", "-0.1", "--speed", "0.2")),
    ("limits show", ("limits", "show")),
    ("limits set", ("limits", "set", "--lower", "-0.4", "--upper", "0.4")),
    ("reference hold", ("reference", "hold")),
    ("reference step", ("reference", "step", "0.1")),
    ("reference sine", ("reference", "sine", "--amplitude", "0.1", "--frequency", "0.5")),
    ("reference file", ("reference", "file", "{csv}")),
)
ROWS = Table((Column("verb", 18, "<"), Column("first ms", 9), Column("best ms", 8),
              Column("median ms", 10), Column("best CPU ms", 12), Column("", 0, "<")),
             sep="  ")


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _time(cmd: list[str], env: dict[str, str], expect: int) -> tuple[float, float]:
    """Wall and CPU seconds (user + system) of one run of `cmd`."""
    cpu, t0 = _cpu(), time.perf_counter()
    r = subprocess.run(cmd, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       check=False, timeout=60)
    took, cpu = time.perf_counter() - t0, _cpu() - cpu
    if r.returncode != expect:  # a verb that fails otherwise is not timing what it should
        said = (r.stderr.strip().splitlines() or ["(nothing)"])[-1]
        raise SdcError(f"bench --cli: {' '.join(cmd[3:]) or cmd[-1]} exited {r.returncode}, "
                       f"expected {expect}: {said}")
    return took, cpu


def run_cli_bench(runs: int = RUNS, json_path: str | Path | None = None,
                  out: IO[str] | None = None) -> dict[str, Any]:
    out = out or sys.stdout
    # Bytecode first, as pip writes it at install: with PYTHONDONTWRITEBYTECODE set (as in
    # some shells and containers) every run would otherwise compile every module again.
    compileall.compile_dir(str(Path(__file__).resolve().parents[1]), quiet=1)
    with tempfile.TemporaryDirectory(prefix="sdc-hil-bench-") as tmp:
        csv = Path(tmp) / "trajectory.csv"
        csv.write_text("t,angle\n0,0\n1,0.1\n2,0.1\n")
        env = {**os.environ, "SDC_HIL_SOCKET": str(Path(tmp) / "no-daemon.sock")}
        cases = [(FLOOR, [sys.executable, "-c", "pass"], 0)] + [
            (name, [sys.executable, "-c", ENTRY, *(a.format(csv=csv) for a in argv)],
             0 if argv == ("--help",) else 3) for name, argv in VERBS]
        times: dict[str, list[float]] = {name: [] for name, _, _ in cases}
        cpus: dict[str, list[float]] = {name: [] for name, _, _ in cases}
        load = os.getloadavg()[0]
        for _ in range(runs):
            for name, cmd, expect in cases:
                wall, cpu = _time(cmd, env, expect)
                times[name].append(wall)
                cpus[name].append(cpu)
    verbs = {name: {"first_s": t[0], "best_s": min(t), "median_s": statistics.median(t),
                    "best_cpu_s": min(cpus[name]), "runs": len(t)} for name, t in times.items()}
    over = [n for n, v in verbs.items() if n != FLOOR and v["best_s"] >= TARGET_S]
    report: dict[str, Any] = {
        "target_s": TARGET_S, "runs": runs, "python": platform.python_version(),
        "cpus": os.cpu_count(), "loadavg_1min_before": load, "verbs": verbs,
        "over_target": over}
    out.write(f"sdc-hil verbs, start to exit, no daemon running: {runs} interleaved runs each "
              f"(load average {load:.2f} before, {os.cpu_count()} CPUs)\n")
    ROWS.write(out, ([name, f"{v['first_s'] * 1e3:.0f}", f"{v['best_s'] * 1e3:.0f}",
                      f"{v['median_s'] * 1e3:.0f}", f"{v['best_cpu_s'] * 1e3:.0f}",
                      "" if name == FLOOR else "ok" if v["best_s"] < TARGET_S else "OVER"]
                     for name, v in verbs.items()))
    worst = max((v["best_s"] for n, v in verbs.items() if n != FLOOR), default=0.0)
    out.write(f"target: best of {runs} under {TARGET_S * 1e3:.0f} ms for every verb: "
              f"{'met' if not over else 'missed by ' + ', '.join(over)} (slowest best "
              f"{worst * 1e3:.0f} ms)\n")
    if json_path is not None:
        write_json_atomic(json_path, report)
        out.write(f"wrote {json_path}\n")
    return report
