"""The daemon's configuration file (`sdc-hil run --config FILE`, example: config/daemon.yaml).

Built with config.build (unknown keys rejected, one-line errors naming file and key). Relative
paths in the file are taken from the file's own directory, so a config and the files it names
travel together. Every command-line flag of `sdc-hil run` overrides its key.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from pathlib import Path

from sdc_hil.runtime.realtime import RealtimeSettings
from sdc_hil.schema import values
from sdc_hil.schema.limits import AngleLimits, LimitOutput
from sdc_hil.schema.loader import build, load_yaml
from sdc_hil.schema.loop import LoopSettings
from sdc_hil.schema.values import DEFAULT_SOCKET
from sdc_hil.service.command.operator import JogSettings

DEFAULT_TRAJECTORY_DIR = "/var/lib/sdc-hil/trajectories"  # in the unit's StateDirectory


@dataclass(frozen=True)
class BusSpec:
    interface: str = "socketcan"  # python-can interface
    channel: str = "vcan0"
    node_id: int = 1  # CANopen node id of the drive

    def __post_init__(self) -> None:
        values.node_id("node_id", self.node_id)


class Start(str, enum.Enum):
    DISABLED = "disabled"  # hold the drive disabled until `sdc-hil enable`
    SCENARIO = "scenario"  # enabled at once, following the scenario's reference


@dataclass(frozen=True)
class SocketSettings:
    path: str = DEFAULT_SOCKET
    mode: int = 0o660  # YAML 1.1 reads 0660 as octal
    owner: str | None = None  # user name or id (None: the daemon's)
    group: str | None = None  # group name or id: its members may command the joint
    # `reference file` reads only files inside these (relative: to the config file's directory)
    trajectory_dirs: tuple[str, ...] = (DEFAULT_TRAJECTORY_DIR,)

    def __post_init__(self) -> None:
        if not 0 <= self.mode <= 0o777:
            raise ValueError(f"mode must be a permission mode like 0660, got {self.mode:o}")


@dataclass(frozen=True)
class LimitSettings:
    hard: AngleLimits | None = None  # the rig's (None: the scenario's limits)
    soft_file: str | None = None  # persisted soft limits (`sdc-hil limits set`)
    # The angle the soft and hard limits bound: the link by default (what hits an end stop),
    # whatever the scenario says; motor is the paper's theta / N_m.
    output: LimitOutput = LimitOutput.LINK


@dataclass(frozen=True)
class RecordingSettings:
    rrd: str | None = None  # Rerun recording of every cycle
    live: str | None = None  # or stream to this viewer (e.g. rerun+http://127.0.0.1:9876/proxy)
    summary_png: str | None = None  # plot at the end of the run
    capture: str | None = None  # every CAN frame, .blf or .asc (a sidecar .json beside it)
    # Or one directory per run under this one, with all of the above (telemetry/runs.py).
    dir: str | None = None
    keep_runs: int | None = None  # with dir: the runs kept (the oldest removed at a start)

    def __post_init__(self) -> None:
        if self.dir is not None and (self.rrd or self.summary_png or self.capture):
            raise ValueError("dir names each run's files (capture.blf, run.rrd, summary.png "
                             "in DIR/<run id>/): leave out rrd, summary_png and capture")
        if self.keep_runs is not None and not (isinstance(self.keep_runs, int)
                                               and 1 <= self.keep_runs <= 100_000):
            raise ValueError(f"keep_runs must be a whole number of runs from 1, got "
                             f"{self.keep_runs!r}")


def loop_settings(loop: LoopSettings, ts: float, emulate: bool) -> LoopSettings:
    """The daemon's loop at the scenario's ts (which `plan` set to loop.period_s if given)."""
    # In one process the virtual bus round trip takes much of a 1 kHz period (as in `demo`):
    # with the emulator in here, wait for feedback until 0.8 of the period.
    budget = (loop.feedback_budget if loop.feedback_budget is not None
              else 0.8 if emulate else None)
    return replace(loop, period_s=ts, feedback_budget=budget)


@dataclass(frozen=True)
class ServiceConfig:
    scenario: str  # file or built-in name: controller settings, nominal model, limits, reference
    controller: str = "sdc_mpc"
    start: Start = Start.DISABLED
    seconds: float | None = None  # None: until stopped
    calibration: str | None = None  # nominal model and encoder zeros (`sdc-hil calibrate`)
    json: str | None = None  # the run's figures at exit
    bus: BusSpec = field(default_factory=BusSpec)
    # An open-ended run keeps the last minute of cycles, one of given length too unless told.
    loop: LoopSettings = field(default_factory=lambda: LoopSettings(record_s=60.0))
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    socket: SocketSettings | None = None
    limits: LimitSettings = field(default_factory=LimitSettings)
    jog: JogSettings = field(default_factory=JogSettings)
    recording: RecordingSettings = field(default_factory=RecordingSettings)

    def __post_init__(self) -> None:
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"seconds must be positive, got {self.seconds}")
        if self.start is Start.DISABLED and self.socket is None:
            raise ValueError("start: disabled needs a `socket:` to enable the joint from (or "
                             "start: scenario)")


def load_service_config(path: str | Path) -> ServiceConfig:
    data, source = load_yaml(path)
    cfg = build(ServiceConfig, data, source)
    base = Path(path).parent

    def rel(p: str) -> str:
        return p if Path(p).is_absolute() else str(base / p)

    def opt(p: str | None) -> str | None:
        return None if p is None else rel(p)

    # A bare name is a built-in scenario (table2_group1); a path is relative to this file.
    scenario = (rel(cfg.scenario) if "/" in cfg.scenario
                or cfg.scenario.endswith((".yaml", ".yml")) else cfg.scenario)
    r = cfg.recording
    return replace(
        cfg, scenario=scenario, calibration=opt(cfg.calibration), json=opt(cfg.json),
        socket=replace(cfg.socket, path=rel(cfg.socket.path), trajectory_dirs=tuple(
            map(rel, cfg.socket.trajectory_dirs))) if cfg.socket else None,
        limits=replace(cfg.limits, soft_file=opt(cfg.limits.soft_file)),
        recording=replace(r, rrd=opt(r.rrd), summary_png=opt(r.summary_png),
                          capture=opt(r.capture), dir=opt(r.dir)))
