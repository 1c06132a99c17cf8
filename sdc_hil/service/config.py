"""The daemon's configuration file (`sdc-hil run --config FILE`, example: config/daemon.yaml).

Built with config.build (unknown keys rejected, one-line errors naming file and key). Relative
paths in the file are taken from the file's own directory, so a config and the files it names
travel together. Every command-line flag of `sdc-hil run` overrides its key.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from pathlib import Path

from sdc_hil.runtime.loop import LoopSettings
from sdc_hil.runtime.realtime import RealtimeSettings
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.schema.loader import build, load_yaml
from sdc_hil.service.command.operator import JogSettings


@dataclass(frozen=True)
class BusSpec:
    interface: str = "socketcan"  # python-can interface
    channel: str = "vcan0"
    node_id: int = 1  # CANopen node id of the drive

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node_id must lie in 1..127, got {self.node_id}")


class Start(str, enum.Enum):
    DISABLED = "disabled"  # hold the drive disabled until `sdc-hil enable`
    SCENARIO = "scenario"  # enabled at once, following the scenario's reference


@dataclass(frozen=True)
class SocketSettings:
    path: str = "/run/sdc-hil/sdc-hil.sock"
    mode: int = 0o660  # YAML 1.1 reads 0660 as octal
    owner: str | None = None  # user name or id (None: the daemon's)
    group: str | None = None  # group name or id: its members may command the joint

    def __post_init__(self) -> None:
        if not 0 <= self.mode <= 0o777:
            raise ValueError(f"mode must be a permission mode like 0660, got {self.mode:o}")


@dataclass(frozen=True)
class LimitSettings:
    hard: AngleLimits | None = None  # the rig's (None: the scenario's limits)
    soft_file: str | None = None  # persisted soft limits (`sdc-hil limits set`)


@dataclass(frozen=True)
class RecordingSettings:
    rrd: str | None = None  # Rerun recording of every cycle
    live: str | None = None  # or stream to this viewer (e.g. rerun+http://127.0.0.1:9876/proxy)
    summary_png: str | None = None  # plot at the end of the run
    capture: str | None = None  # every CAN frame, .blf or .asc


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings (loop.LoopSettings) as the operator gives them."""

    period_ms: float | None = None  # None: the scenario's ts
    lockstep: bool = False  # unpaced, against an emulator in lockstep
    feedback_timeout_ms: float = 1000.0  # lockstep: how long one feedback may take
    feedback_budget: float | None = None  # of the period; None: 0.6, or 0.8 with --emulate
    watchdog_cycles: int = 10
    startup_timeout_s: float = 5.0
    stop_ramp_s: float = 0.2
    record_s: float = 60.0
    summary_every_s: float = 5.0

    def __post_init__(self) -> None:
        if self.period_ms is not None and not self.period_ms > 0:
            raise ValueError(f"period_ms must be positive, got {self.period_ms}")
        self.settings(1e-3, emulate=False)  # LoopSettings validates the rest

    def settings(self, period_s: float, emulate: bool) -> LoopSettings:
        # In one process the virtual bus round trip alone takes ~0.45 ms at 1 kHz (as in
        # `demo`): with the emulator in here, wait for feedback until 0.8 of the period.
        budget = (self.feedback_budget if self.feedback_budget is not None
                  else 0.8 if emulate else LoopSettings.feedback_budget)
        return LoopSettings(
            period_s=period_s, paced=not self.lockstep, feedback_budget=budget,
            watchdog_cycles=self.watchdog_cycles,
            lockstep_timeout_s=self.feedback_timeout_ms / 1e3,
            summary_every_s=self.summary_every_s, startup_timeout_s=self.startup_timeout_s,
            stop_ramp_s=self.stop_ramp_s, record_s=self.record_s)


@dataclass(frozen=True)
class ServiceConfig:
    scenario: str  # file or built-in name: controller settings, nominal model, limits, reference
    controller: str = "sdc_mpc"
    start: Start = Start.DISABLED
    seconds: float | None = None  # None: until stopped
    calibration: str | None = None  # nominal model and encoder zeros (`sdc-hil calibrate`)
    json: str | None = None  # the run's figures at exit
    bus: BusSpec = field(default_factory=BusSpec)
    loop: LoopConfig = field(default_factory=LoopConfig)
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
        socket=replace(cfg.socket, path=rel(cfg.socket.path)) if cfg.socket else None,
        limits=replace(cfg.limits, soft_file=opt(cfg.limits.soft_file)),
        recording=replace(r, rrd=opt(r.rrd), summary_png=opt(r.summary_png),
                          capture=opt(r.capture)))
