"""Issue 13, class 4: every file the project reads or writes is bounded.

The class: a path that is not a regular file of a sensible size. Its members here are
/dev/zero (never ends), a FIFO (an open to read waits for a writer forever), a directory, a
file past the size cap (sparse: no disk used) and a symlink to /dev/zero. Each reader of a file
a user names must refuse each of them with a one-line ConfigError, and each writer must refuse
to replace the ones it could otherwise replace, leaving them as they were.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from firmware_sim.rig import RigConfig
from firmware_sim.trace import MAX_TRACE_BYTES, RigTrace
from sdc_hil.calibration.file import load_calibration
from sdc_hil.errors import ConfigError, FileError
from sdc_hil.fileio import (
    MAX_TEXT_BYTES,
    read_text_bounded,
    write_bytes_atomic,
    write_json_atomic,
)
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.schema.scenario import find_scenario, load_scenario
from sdc_hil.service.command.operator import load_soft_limits
from sdc_hil.service.command.trajectory import load_trajectory
from sdc_hil.service.command.trajectory_csv import MAX_BYTES as MAX_TRAJECTORY_BYTES
from sdc_hil.service.command.trajectory_csv import read_rows
from sdc_hil.service.config import load_service_config

CLI = "import sys; from sdc_hil.cli import main; sys.exit(main())"
REASONS = {"zero": "not a regular file (a character device)", "fifo": "not a regular file (a FIFO)",
           "dir": "not a regular file (a directory)", "huge": "larger than",
           "link": "not a regular file (a character device)"}


def member(kind: str, tmp_path: Path, cap: int) -> Path:
    """One member of the class, made under tmp_path (the huge file just past `cap`)."""
    if kind == "zero":
        return Path("/dev/zero")
    path = tmp_path / f"{kind}.in"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dir":
        path.mkdir()
    elif kind == "huge":
        with open(path, "wb") as f:
            f.truncate(cap + 1)  # sparse
    elif kind == "link":
        path.symlink_to("/dev/zero")
    return path


READERS: dict[str, tuple[Callable[[Path], Any], int]] = {
    "yaml text": (read_text_bounded, MAX_TEXT_BYTES),
    "scenario (experiment)": (load_scenario, MAX_TEXT_BYTES),
    "scenario by name or path": (lambda p: find_scenario(str(p)), MAX_TEXT_BYTES),
    "daemon config (--config)": (load_service_config, MAX_TEXT_BYTES),
    "calibration (--calibration, calibrate --out)": (load_calibration, MAX_TEXT_BYTES),
    "rig file (firmware_sim --rig, --emulate-rig)": (RigConfig.from_file, MAX_TEXT_BYTES),
    "soft limits file": (lambda p: load_soft_limits(p, AngleLimits(-1, 1)), MAX_TEXT_BYTES),
    "trajectory CSV (CLI check)": (read_rows, MAX_TRAJECTORY_BYTES),
    "trajectory (daemon)": (load_trajectory, MAX_TRAJECTORY_BYTES),
    "emulator trace": (RigTrace.from_file, MAX_TRACE_BYTES),
}


@pytest.mark.parametrize("kind", REASONS)
@pytest.mark.parametrize("reader", READERS)
def test_every_reader_refuses_every_member_of_the_class(reader: str, kind: str,
                                                        tmp_path: Path) -> None:
    read, cap = READERS[reader]
    path = member(kind, tmp_path, cap)
    with pytest.raises(ConfigError) as err:
        read(path)
    assert str(err.value) == f"{path}: {REASONS[kind]}" + (f" {cap} bytes" if kind == "huge"
                                                            else "")


def test_a_file_that_grows_past_the_cap_while_read_is_cut_off(tmp_path: Path) -> None:
    """/proc files report size 0 and can be longer: the cap holds on what is read, too."""
    big = tmp_path / "big.yaml"
    big.write_bytes(b"a: 1\n" * (MAX_TEXT_BYTES // 5 + 1))
    with pytest.raises(ConfigError, match="larger than"):
        read_text_bounded(big)
    assert read_text_bounded("/proc/self/status").startswith("Name:")  # size 0, read to EOF


def test_undecodable_bytes_are_refused_without_echoing_them(tmp_path: Path) -> None:
    path = tmp_path / "bin.yaml"
    path.write_bytes(b"a: 1\n\xff\xfe secret")
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(err.value) == f"{path}: not UTF-8 text (at byte 5)"


def test_yaml_nested_past_the_parsers_recursion_is_one_line(tmp_path: Path) -> None:
    for i, text in enumerate(("[" * 100_000, "a: " + "{b: " * 50_000)):
        path = tmp_path / f"deep{i}.yaml"
        path.write_text(text)
        with pytest.raises(ConfigError, match="nested too deeply"):
            load_scenario(path)


def test_an_unreadable_file_names_the_reason_not_a_descriptor(tmp_path: Path) -> None:
    path = tmp_path / "closed.yaml"
    path.write_text("a: 1\n")
    path.chmod(0)
    if os.access(path, os.R_OK):
        pytest.skip("running as root: permissions are not enforced")
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(err.value) == f"{path}: cannot open: Permission denied"


@pytest.mark.parametrize("kind", ["fifo", "dir", "link", "zero"])
@pytest.mark.parametrize("write", [lambda p: write_bytes_atomic(p, b"x"),
                                   lambda p: write_json_atomic(p, {"a": 1})],
                         ids=["bytes", "json"])
def test_writers_refuse_what_is_not_a_regular_file_and_leave_it(
        kind: str, write: Callable[[Path], Any], tmp_path: Path) -> None:
    path = member(kind, tmp_path, 0)
    before = os.lstat(path)
    with pytest.raises(FileError, match="not a regular file: refusing to write it"):
        write(path)
    after = os.lstat(path)
    assert (after.st_mode, after.st_ino) == (before.st_mode, before.st_ino)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        p.name for p in tmp_path.iterdir() if not p.name.startswith(".tmp-"))


def test_a_write_error_is_one_line_and_an_oserror(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(FileError) as err:
        write_bytes_atomic(tmp_path / "file" / "below", b"x")  # a file where a dir must be
    assert isinstance(err.value, OSError) and "\n" not in str(err.value)
    assert str(err.value).startswith(f"{tmp_path / 'file' / 'below'}: cannot write: ")


def test_a_regular_file_and_a_symlink_to_one_are_still_written(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    target.write_text("old")
    link = tmp_path / "latest.json"
    link.symlink_to(target)
    write_json_atomic(target, {"a": 1})
    write_json_atomic(link, {"b": 2})
    assert target.read_text() == '{\n  "a": 1\n}\n'
    assert stat.S_ISREG(os.lstat(link).st_mode)  # replaced atomically, as before


def _cli(*argv: str, module: str | None = None,
         timeout: float = 60) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", module] if module else [sys.executable, "-c", CLI]
    return subprocess.run([*cmd, *argv], capture_output=True, text=True, timeout=timeout,
                          check=False, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("kind", ["zero", "fifo", "link"])
def test_the_command_lines_refuse_the_class_in_one_line(kind: str, tmp_path: Path) -> None:
    """The examples of the issue, at the command line; a hang would be a TimeoutExpired."""
    path = str(member(kind, tmp_path, 0))
    reason = REASONS[kind]
    runs = {
        "experiment": _cli("experiment", path),
        "run --config": _cli("run", "--config", path, "--emulate", "--emulate-in-process"),
        "run --calibration": _cli("run", "--scenario", "table2_group1", "--emulate",
                                  "--emulate-in-process", "--calibration", path,
                                  "--seconds", "0.01"),
        "calibrate zero --out": _cli("calibrate", "zero", "--emulate", "--out", path),
        "calibrate --emulate-rig": _cli("calibrate", "zero", "--emulate", "--emulate-rig", path,
                                        "--out", str(tmp_path / "cal.yaml")),
        "firmware_sim --rig": _cli("--rig", path, "--interface", "virtual", "--duration", "0.1",
                                   module="firmware_sim"),
    }
    for name, r in runs.items():
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (name, r.stderr)
        assert lines[-1].endswith(f"{path}: {reason}"), (name, r.stderr)
        # One line of error; the daemon may have logged its start (INFO lines) before it.
        assert all(" INFO " in line for line in lines[:-1]), (name, r.stderr)
    if kind == "fifo":
        assert stat.S_ISFIFO(os.stat(path).st_mode)  # calibrate did not replace it


# --- issue 13, class 10: a CSV that starts with a UTF-8 byte-order mark -------------------------

@pytest.mark.parametrize("text", ["\ufefft,angle\n0,0\n1,0.1\n", "\ufeff0,0\n1,0.1\n",
                                  "\ufeff# made in a spreadsheet\n0,0\n1,0.1\n"])
def test_a_trajectory_csv_with_a_byte_order_mark_is_accepted(text: str, tmp_path: Path) -> None:
    path = tmp_path / "bom.csv"
    path.write_bytes(text.encode("utf-8"))
    assert read_rows(path) == [(0.0, 0.0), (1.0, 0.1)]
    traj = load_trajectory(path)
    assert list(traj.t) == [0.0, 1.0] and list(traj.angle) == [0.0, 0.1]
    # The CLI's own check passes it on to the daemon (exit 3: none is running), not exit 2.
    r = _cli("reference", "file", str(path), "--socket", str(tmp_path / "none.sock"))
    assert r.returncode == 3 and "no sdc-hil daemon" in r.stderr, r.stderr


def test_a_byte_order_mark_elsewhere_is_still_refused(tmp_path: Path) -> None:
    path = tmp_path / "mid.csv"
    path.write_bytes("0,0\n\ufeff1,0.1\n".encode())
    with pytest.raises(ConfigError, match="line 2: expected two numbers"):
        read_rows(path)


def test_yaml_files_with_a_byte_order_mark_load(tmp_path: Path) -> None:
    path = tmp_path / "limits.yaml"
    path.write_bytes("\ufefflower: -0.3\nupper: 0.3\n".encode())
    assert load_soft_limits(path, AngleLimits(-0.6, 0.6)) == AngleLimits(-0.3, 0.3)


@pytest.mark.parametrize("kind", ["fifo", "dir", "zero"])
@pytest.mark.parametrize("flag", [("run", "--scenario", "table2_group1", "--record"),
                                  ("run", "--scenario", "table2_group1", "--summary"),
                                  ("run", "--scenario", "table2_group1", "--json"),
                                  ("run", "--scenario", "table2_group1", "--emulate-trace"),
                                  ("experiment", "table2_group1", "--json"),
                                  ("demo", "--plot")], ids=" ".join)
def test_output_flags_refuse_what_is_not_a_regular_file_before_running(
        flag: tuple[str, ...], kind: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    from sdc_hil.cli import main

    path = member(kind, tmp_path, 0)
    with pytest.raises(SystemExit) as exc:
        main([*flag, str(path)])
    assert exc.value.code == 2
    assert "not a regular file: refusing to write it" in capsys.readouterr().err


def test_an_empty_output_flag_still_means_none() -> None:
    from sdc_hil.schema.argtypes import output_path

    assert output_path("") == ""  # `demo --plot "" --json ""`


@pytest.mark.parametrize("kind", ["fifo", "dir"])
def test_a_capture_path_that_is_not_a_regular_file_is_refused(kind: str, tmp_path: Path) -> None:
    from sdc_hil.bus.capture import CaptureError, check_capture_path

    path = tmp_path / f"cap.{kind}.blf"
    os.mkfifo(path) if kind == "fifo" else path.mkdir()
    with pytest.raises(CaptureError, match="not a regular file"):
        check_capture_path(path)
    assert check_capture_path(tmp_path / "new.blf") == tmp_path / "new.blf"
