"""Issue 13, class 10: the operator's verbs start fast because of what they do not import.

Not a timed test (the figures are `sdc-hil bench --cli`'s, docs/benchmark.md): what is checked
is the import graph. Every operator verb, run with no daemon, must leave the controller stack,
the bus, the event loop and the numerics unimported; the parser is built only for the command
that runs.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from typing import Any

import pytest

from sdc_hil import cli
from sdc_hil.experiments import cli_bench

# What a verb must not import: numerics, the controller, the bus, the loop, the daemon's side.
HEAVY = ("numpy", "scipy", "piqp", "can", "yaml", "asyncio", "matplotlib", "rerun",
         "subprocess", "firmware_sim", "sdc_hil.core", "sdc_hil.bus", "sdc_hil.runtime",
         "sdc_hil.experiments", "sdc_hil.calibration", "sdc_hil.telemetry",
         "sdc_hil.service.daemon", "sdc_hil.service.command.server",
         "sdc_hil.service.command.operator", "sdc_hil.service.command.trajectory")
# The command modules themselves are light (their handlers import the rest); --help lists them.
LIGHT = ("sdc_hil.experiments", "sdc_hil.experiments.cli", "sdc_hil.calibration",
         "sdc_hil.calibration.cli")
PROBE = """
import json, sys
from sdc_hil.cli import main
seen = {}
for argv in json.loads(sys.argv[1]):
    before = set(sys.modules)
    try:
        code = main(argv)
    except SystemExit as exc:  # --help
        code = exc.code
    seen[" ".join(argv)] = [code, sorted(set(sys.modules) - before)]
print(json.dumps(seen))
"""


def _heavy(modules: list[str]) -> list[str]:
    return [m for m in modules if m not in LIGHT
            and any(m == h or m.startswith(h + ".") for h in HEAVY)]


def test_no_operator_verb_imports_the_controller_stack(tmp_path: Any) -> None:
    csv = tmp_path / "t.csv"
    csv.write_text("0,0\n1,0.1\n")
    runs = [[a.format(csv=csv) for a in argv] + ([] if argv == ("--help",) else
                                                 ["--socket", str(tmp_path / "none.sock")])
            for _, argv in cli_bench.VERBS]
    runs += [["limits", "--help"], ["reference", "file", "--help"], ["jog", "--to", "nan"]]
    r = subprocess.run([sys.executable, "-c", PROBE, json.dumps(runs)], capture_output=True,
                       text=True, timeout=120, check=False)
    seen = json.loads(r.stdout.splitlines()[-1])
    assert len(seen) == len(runs)
    for argv, (code, modules) in seen.items():
        assert code in (0, 2, 3), (argv, code, r.stderr)  # help, usage, no daemon
        assert not _heavy(modules), (argv, _heavy(modules))
    # The probe sees imports at all: the first verb brings in the client.
    assert any("sdc_hil.service.command.client" in m for _, m in seen.values())


def test_the_bench_times_every_operator_verb() -> None:
    timed = {argv[0] for _, argv in cli_bench.VERBS}
    assert set(cli.MODULES["sdc_hil.service.command.verbs"]) <= timed
    assert "--help" in timed


class _Recorder:
    """Stands for the subparsers action: records the names a module registers."""

    def __init__(self) -> None:
        self.names: list[str] = []

    def add_parser(self, name: str, **kwargs: Any) -> Any:
        self.names.append(name)
        return cli._Unbuilt()


def test_the_table_of_subcommands_is_what_each_module_registers() -> None:
    for module, names in cli.MODULES.items():
        rec = _Recorder()
        cli._module(module).register(rec)
        assert cli._module(module).__name__ == module
        assert tuple(rec.names) == names, module


@pytest.mark.parametrize("command", ["status", "jog", "limits", "reference", "calibrate", "run",
                                     "demo", "bench", "replay", "experiment"])
def test_a_parser_built_for_one_command_is_the_full_parsers(command: str) -> None:
    def sub(p: Any) -> Any:
        return p._subparsers._group_actions[0]

    full, lazy = cli.build_parser(), cli.build_parser(only=command)
    assert sub(lazy).choices[command].format_help() == sub(full).choices[command].format_help()
    assert cli.build_parser(only="").format_help() == full.format_help()


def test_bench_cli_reports_every_verb_and_the_floor(tmp_path: Any) -> None:
    out = io.StringIO()
    report = cli_bench.run_cli_bench(runs=1, json_path=tmp_path / "cli.json", out=out)
    assert set(report["verbs"]) == {cli_bench.FLOOR} | {name for name, _ in cli_bench.VERBS}
    for v in report["verbs"].values():
        assert v["runs"] == 1 and 0 < v["best_s"] == v["first_s"] and v["best_cpu_s"] >= 0
    assert json.loads((tmp_path / "cli.json").read_text())["target_s"] == cli_bench.TARGET_S
    text = out.getvalue()
    assert "target: best of 1 under 150 ms" in text and "reference file" in text
