"""`sdc-hil bench`: what it measures and reports, not how fast (the figures are the bench's).

Short runs (tens of steps): the report's structure, the per-step best over passes, the check
that the passes repeat the same loop, and the CLI.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sdc_hil.experiments import bench
from sdc_hil.schema.controller import Estimator
from sdc_hil.schema.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]


def test_best_keeps_each_steps_minimum_over_the_passes_that_reached_it() -> None:
    passes = [np.array([50, 9000, 60]), np.array([55, 52, 4100]), np.array([70, 58])]
    np.testing.assert_array_equal(bench._best(passes), [50, 52, 60])


def test_report_covers_every_solver_and_the_targets(tmp_path: Path) -> None:
    out = io.StringIO()
    report = bench.run_bench(horizons=(10,), steps=40, warmup=20, passes=2,
                             json_path=tmp_path / "b.json", out=out, pin_cpu=False)
    r = report["horizons"]["10"]
    assert r["nv"] == 11 and r["rows"] == 20 and r["step"]["timed_steps"] == 40
    assert r["step"]["passes"] == 2 and r["fallbacks"] == 0
    # The bare PIQP run re-solves the controller's QPs: bit-identical solutions.
    piqp = r["solvers"]["piqp"]
    assert piqp["obj_rel_max"] == 0.0 and piqp["du0_max"] == 0.0 and piqp["passes"] == 2
    # The best of two passes is at most the first pass alone, step by step, so in every figure.
    for key in ("p50_us", "p99_us", "max_us"):
        assert r["step"][key] <= r["step_first_pass"][key]
    names = [t["name"] for t in report["targets"]]
    assert names == ["N=10 step p99 <= 100 us (best of 2 per step)",
                     "N=10 step p99 <= 3x bare PIQP p99 (best of 2 per step)"]
    assert report["targets"][0]["value"] == r["step"]["p99_us"]
    assert report["targets"][0]["first_pass_alone"] == r["step_first_pass"]["p99_us"]
    assert json.loads((tmp_path / "b.json").read_text())["context"]["passes"] == 2
    text = out.getvalue()
    assert "step, first pass alone" in text and "Targets:" in text


def test_targets_are_not_claimed_without_n10() -> None:
    out = io.StringIO()
    report = bench.run_bench(horizons=(5,), steps=10, warmup=5, passes=1, out=out,
                             pin_cpu=False)
    assert report["targets"] == []
    assert "N=10 not in the horizons: targets not evaluated" in out.getvalue()


def test_passes_that_ran_different_loops_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    real = bench.record_loop
    calls = []

    def drifting(scenario, warmup, steps):  # the second pass sees another seed
        calls.append(1)
        return real(replace(scenario, seed=scenario.seed + len(calls)), warmup, steps)

    monkeypatch.setattr(bench, "record_loop", drifting)
    s = load_scenario(bench.default_scenario())
    with pytest.raises(RuntimeError, match="differed between passes"):
        bench.record_passes(s, 5, 20, 2)


def test_cli_rejects_a_bad_pass_count() -> None:
    run = subprocess.run([sys.executable, "-m", "sdc_hil.cli", "bench", "--passes", "0"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--passes" in run.stderr and "Traceback" not in run.stderr


def test_the_kalman_variant_is_benched_on_the_same_loop() -> None:
    out = io.StringIO()
    report = bench.run_bench(horizons=(10,), steps=20, warmup=10, passes=1, out=out,
                             pin_cpu=False, estimator_=Estimator.KALMAN)
    assert report["context"]["estimator"] == "kalman"
    assert "sdc_mpc (kalman) on table1_limit_0.50.yaml" in out.getvalue()
    assert report["horizons"]["10"]["fallbacks"] == 0
    default = bench.run_bench(horizons=(5,), steps=5, warmup=2, passes=1, out=io.StringIO(),
                              pin_cpu=False)
    assert default["context"]["estimator"] == "dob"  # the Table 1 scenario's


@pytest.mark.parametrize("args", [["--estimator", "luenberger"],
                                  ["--loop", "--estimator", "kalman"]])
def test_cli_rejects_a_bad_estimator(args: list[str]) -> None:
    run = subprocess.run([sys.executable, "-m", "sdc_hil.cli", "bench", *args],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--estimator" in run.stderr and "Traceback" not in run.stderr


def test_the_loop_bench_sets_the_loops_compute_beside_the_benchs_step() -> None:
    """`bench --loop` compares the loop's compute with the same controller's step as `sdc-hil
    bench` times it; the figures only (how fast is the host's business, not a test's)."""
    from sdc_hil.bus.site import place_emulator
    from sdc_hil.experiments import loop_bench

    out = io.StringIO()
    report = loop_bench.run_loop_bench(out, place_emulator(in_process_only=True), "none",
                                       seconds=0.05, rates=(500.0,), bench_steps=20)
    (run,) = report["runs"]
    compute = run["jitter"]["compute"]["p50"]
    assert run["bench_step_p50_us"] > 0 and run["paced_step_p50_us"] > 0
    assert run["compute_over_bench"] == pytest.approx(compute / run["bench_step_p50_us"])
    verdict = "PASS" if run["compute_over_bench"] <= loop_bench.TARGET_COMPUTE_RATIO else "MISS"
    assert f"{verdict}  compute p50 <= 1.5x the bench's step p50" in out.getvalue()
