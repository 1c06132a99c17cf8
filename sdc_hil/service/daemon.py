"""`sdc-hil run`: the controller daemon against whatever drive answers on the bus.

It opens the bus from configuration, waits for the drive to answer, runs the fixed-rate loop
with the scenario's controller and reference, and stops on SIGTERM / SIGINT: the torque ramps
to zero over the loop's stop_ramp_s, the drive is disabled, logs are flushed, exit 0; a second
signal disables the drive at once. Exit code 0 after a clean run, 3 when the run ended in a
safe stop (the cause is printed), 2 when the bus failed or for operator mistakes.

Under systemd (`Type=notify`, tools/sdc-hil.service) it tells the service manager how it is
doing (notify.py): STATUS= lines (starting / running / safe stop: cause / stopping), READY=1
once the drive has answered with valid feedback, WATCHDOG=1 from inside the control loop at
half of WATCHDOG_USEC, so a hung loop stops pinging and gets restarted, and STOPPING=1.
Real-time knobs (realtime.py) are applied before the loop and reported in STATUS and the summary.

`--emulate` runs firmware_sim's drive emulator in place of a drive, for operators without
hardware and for testing the service end to end: as its own process where the host allows
(sdc_hil/bus/site.py: vcan0, else a private network namespace as root), else in this process
on its own thread and a python-can virtual bus. By default its drive is synchronous and its
plant follows the wall clock, as a rig; `--emulate-clock lockstep` steps it once per SYNC. It
is the one path from the daemon into firmware_sim, imported only then.

Recordings are per run (telemetry/runs.py): a start never truncates the last run's files, and
a run killed before its end is labelled so at the next start. Beside the capture go a sidecar
(what a replay needs: scenario, controller, period, drive timing) and the cycle log (the
loop's reference, limits and mode per cycle). Everything is written 0600 (umask 077, as the
unit's UMask=), as the soft-limits file is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from sdc_hil.bus.frames import FrameIds
from sdc_hil.bus.link import ControllerLink
from sdc_hil.bus.session import BusChannel, DriveSession, InProcess, Transport
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import ConfigError, SdcError
from sdc_hil.fileio import write_json_atomic
from sdc_hil.runtime.cycle_row import CycleRecorder, CycleRow
from sdc_hil.runtime.jitter import format_summary
from sdc_hil.runtime.loop import ControlLoop, LoopEvents, LoopResult
from sdc_hil.runtime.realtime import RealtimeReport, apply, gc_frozen
from sdc_hil.runtime.references import Scripted
from sdc_hil.runtime.supervisor import Mode, Supervisor
from sdc_hil.schema.drive import Application, DriveTiming
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.schema.loop import LoopSettings
from sdc_hil.schema.scenario import Scenario, find_scenario
from sdc_hil.service.command.operator import Operator, ServiceInfo, load_soft_limits
from sdc_hil.telemetry.cycle_log import tracking
from sdc_hil.telemetry.runs import RunFiles, read_sidecar, run_files, write_sidecar
from sdc_hil.threads import background_thread

from .config import BusSpec, ServiceConfig, Start, loop_settings
from .logs import logging_off_the_loop
from .notify import SystemdNotify, WatchdogPinger, watchdog_interval

if TYPE_CHECKING:
    from sdc_hil.bus.emulated import EmulatedDrive, EmulatorProcess
    from sdc_hil.bus.site import EmulatorSite
    from sdc_hil.service.command.server import CommandServer
    from sdc_hil.telemetry.recorder import Recorder

log = logging.getLogger(__name__)
EXIT_SAFE_STOP = 3
RECORDING_UMASK = 0o077  # recordings 0600, as the soft limits (mkstemp) and the unit's UMask=
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
END_STOP_MARGIN = 0.1  # rad: where the emulated rig's end stops sit beyond the hard limits


@dataclass(frozen=True)
class ServiceOptions:
    """What the configuration file does not say: emulation."""

    emulate: bool = False  # firmware_sim stands in for the drive
    emulate_trace: Path | None = None  # with emulate: the emulated rig's trace (.npz) at exit
    emulate_watchdog_s: float | None = None  # with emulate: the drive's command watchdog
    # with emulate: its drive's timing and its plant's clock (firmware_sim's Clock values)
    emulate_drive: Application = Application.SYNCHRONOUS
    emulate_clock: str = "realtime"
    emulate_site: EmulatorSite | None = None  # where it runs (site.py); None: in this process

    @property
    def lockstep_plant(self) -> bool:
        return self.emulate and self.emulate_clock == "lockstep"


def at_period(s: Scenario, period_s: float) -> Scenario:
    """The scenario at another sample time; the plant keeps its 0.1 ms integration step."""
    substeps = max(s.plant.substeps, int(np.ceil(period_s / 1e-4 - 1e-9)))
    return replace(s, ts=period_s, plant=replace(s.plant, substeps=substeps))


def measured_tracking(s: Scenario, result: LoopResult) -> dict[str, float | None]:
    """Tracking as the daemon sees it (measured angles, not the true plant) while enabled,
    against the soft limits in force at each cycle (an operator may change them)."""
    _, rec = result.record.chronological(result.cycles)
    valid = rec.valid & np.isfinite(rec.x[:, 0]) & (rec.mode == Mode.ENABLED)
    return tracking(rec.x[:, 0][valid] / s.nominal.N_m, rec.reference[valid],
                    rec.lower[valid], rec.upper[valid])


class ServiceEvents(LoopEvents):
    """The loop's events as systemd notifications; STOPPING=1 is sent once, by `stopping`."""

    def __init__(self, notify: SystemdNotify, watchdog_s: float | None) -> None:
        self.notify = notify
        self.pinger = WatchdogPinger(notify, watchdog_s)
        self.running = "running"
        self.stopping_sent = False

    def started(self) -> None:
        log.info("%s", self.running)
        self.notify.ready(self.running)

    def cycle(self, now_ns: int) -> None:
        self.pinger.tick(now_ns)

    def safe_stop(self, cause: str) -> None:
        self.notify.status(f"safe stop: {cause}")

    def reset(self) -> None:
        self.notify.status(self.running)

    def stopping(self, text: str) -> None:
        if self.stopping_sent:
            self.notify.status(text)
        else:
            self.notify.stopping(text)
            self.stopping_sent = True


@dataclass
class ServeResult:
    loop: LoopResult
    realtime: RealtimeReport
    watchdog_pings: int
    emulated_drive: dict[str, object] | None = None


def emulated_drive(s: Scenario, node_id: int, watchdog_s: float | None, scripted: bool,
                   hard: AngleLimits, clock: str = "lockstep") -> EmulatedDrive:
    """The scenario's rig, with end stops END_STOP_MARGIN beyond the hard limits (a joint left
    unpowered under load comes to rest there, as on a rig); its load profile only when the
    scenario runs from the start (the profile's times count from the emulator's start, which
    an operator's enable is not tied to: a load step on a disabled joint would only push it
    into the end stop). Its drive applies torque as the scenario's drive timing says."""
    from sdc_hil.bus.emulated import Clock, EmulatedDrive, rig_of, unloaded

    rig = rig_of(s, s.seed, node_id=node_id)
    stops = (hard.lower - END_STOP_MARGIN, hard.upper + END_STOP_MARGIN)
    rig = replace(rig, plant=replace(rig.plant, end_stops=stops))
    if not scripted:
        rig = unloaded(rig)
    if watchdog_s is not None:
        rig = replace(rig, drive=replace(rig.drive, watchdog_s=watchdog_s))
    return EmulatedDrive(rig, Clock(clock))


@dataclass(frozen=True)
class Plan:
    """A run as the configuration says, checked before anything opens."""

    scenario: Scenario
    settings: LoopSettings
    cycles: int | None
    hard: AngleLimits
    soft: AngleLimits
    zero: np.ndarray | None  # encoder zero offsets to subtract, from the calibration


def plan(cfg: ServiceConfig, emulate: bool,
         emulated_drive: Application = Application.SYNCHRONOUS) -> Plan:
    s = find_scenario(cfg.scenario)
    if emulate:  # the controller predicts with the emulated drive's delay
        s = replace(s, drive=DriveTiming(emulated_drive))
    zero = None
    if cfg.calibration is not None:
        from sdc_hil.calibration.file import apply_calibration, load_calibration, zero_offsets

        cal = load_calibration(cfg.calibration)
        s, zero = apply_calibration(s, cal), zero_offsets(cal)
    if cfg.loop.period_s is not None:
        s = at_period(s, cfg.loop.period_s)
    settings = loop_settings(cfg.loop, s.ts, emulate)
    out = cfg.limits.output  # the daemon's, over the scenario's: the link by default
    s = replace(s, limits=replace(s.limits, output=out))
    hard = replace(cfg.limits.hard or s.limits.angle, output=out)
    soft_file = Path(cfg.limits.soft_file) if cfg.limits.soft_file else None
    if soft_file is not None and soft_file.exists():
        soft = load_soft_limits(soft_file, hard)
    else:
        soft = s.limits.angle
        if not hard.contains(soft.lower, soft.upper):
            raise ConfigError(cfg.scenario, "limits", f"the scenario's limits [{soft.lower:g}, "
                              f"{soft.upper:g}] leave the rig's hard limits [{hard.lower:g}, "
                              f"{hard.upper:g}]")
    if cfg.socket is not None:
        # Before anything opens: a refused start (another daemon on the socket, say) must not
        # truncate the capture or the recording a running daemon is writing.
        from sdc_hil.service.command.server import check_socket

        check_socket(cfg.socket.path, cfg.socket.owner, cfg.socket.group, cfg.socket.mode)
    cycles = None if cfg.seconds is None else max(1, int(round(cfg.seconds / s.ts)))
    return Plan(s, settings, cycles, hard, soft, zero)


def open_recorder(rrd: Path | None, live: str | None, s: Scenario,
                  period_s: float) -> Recorder | None:
    if rrd is None and live is None:
        return None  # rerun is imported only for a recording
    from sdc_hil.telemetry.recorder import recorder_from_options

    return recorder_from_options(rrd, live, recording_name=s.name, period_s=period_s)


class _Both:
    """Each cycle to the Rerun recorder and the cycle log (the loop takes one recorder)."""

    def __init__(self, *recorders: CycleRecorder) -> None:
        self.recorders = recorders

    def append(self, row: CycleRow) -> None:
        for r in self.recorders:
            r.append(row)


def sidecar(cfg: ServiceConfig, p: Plan, bus: BusSpec, files: RunFiles,
            emulate: bool) -> dict[str, object]:
    """What a replay of this run's capture needs that the capture does not hold."""
    s = p.scenario
    return {
        "run": files.run_id, "state": "running", "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "scenario": cfg.scenario, "scenario_name": s.name, "controller": cfg.controller,
        "period_s": s.ts, "lockstep": p.settings.lockstep, "start": cfg.start.value,
        "drive": {"application": s.drive.application.value, "latency_s": s.drive.latency_s},
        "limits_output": s.limits.output.value,  # the angle the controller bounded
        "stop_ramp_s": p.settings.stop_ramp_s, "node_id": bus.node_id,
        "calibration": cfg.calibration, "emulated": emulate,
        "bus": f"{bus.interface}:{bus.channel}",
        "files": {k: v.name for k, v in (("capture", files.capture), ("cycles", files.cycles),
                                          ("rrd", files.rrd), ("summary_png", files.summary_png))
                  if v is not None},
    }


async def start_command_server(cfg: ServiceConfig, p: Plan, control: ControlLoop,
                               bus: BusSpec, realtime: str) -> CommandServer:
    from sdc_hil.service.command.server import CommandServer

    assert cfg.socket is not None
    soft_file = Path(cfg.limits.soft_file) if cfg.limits.soft_file else None
    operator = Operator(control, p.hard, soft_file, cfg.jog,
                        ServiceInfo(cfg.controller, f"{bus.interface}:{bus.channel}", realtime),
                        trajectory_dirs=cfg.socket.trajectory_dirs)
    server = CommandServer(cfg.socket.path, operator.handle, mode=cfg.socket.mode,
                           owner=cfg.socket.owner, group=cfg.socket.group, loop_idle=control.idle)
    await server.start()
    log.info("commands on %s", cfg.socket.path)
    return server


def _stop_signals(stack: contextlib.AsyncExitStack, events: ServiceEvents,
                  ramp_s: float) -> tuple[asyncio.Event, asyncio.Event]:
    """SIGTERM / SIGINT as the loop's stop, a second one as its abort, until `stack` closes;
    then _after_the_loop's handler."""
    loop = asyncio.get_running_loop()
    stop, abort = asyncio.Event(), asyncio.Event()

    def on_signal(sig: signal.Signals) -> None:
        if not stop.is_set():
            log.info("%s: stopping, torque to zero over %g s, then the drive is disabled (send "
                     "it again to stop at once)", sig.name, ramp_s)
            events.stopping(f"stopping: {sig.name}, torque to zero over {ramp_s:g} s")
            stop.set()
        else:
            log.warning("%s again: stopping at once", sig.name)
            events.stopping(f"stopping at once: {sig.name} again")
            abort.set()

    def restore() -> None:
        for sig in STOP_SIGNALS:
            loop.remove_signal_handler(sig)  # (which resets it to the default action)
            signal.signal(sig, _after_the_loop)

    for sig in STOP_SIGNALS:
        loop.add_signal_handler(sig, on_signal, sig)
    stack.callback(restore)
    return stop, abort


def _close_recorder(recorder: Recorder) -> None:
    log.info("recording: %s", recorder.close())


def _control_loop(cfg: ServiceConfig, p: Plan, link: ControllerLink, events: ServiceEvents,
                  stack: contextlib.AsyncExitStack, lockstep_plant: bool,
                  files: RunFiles) -> ControlLoop:
    """The scenario's controller within the soft limits, the supervisor (with the scenario's
    reference when it starts enabled) and the recorder, closed with `stack`."""
    s = p.scenario
    ctrl = scenario_controller(s, cfg.controller)
    ctrl.set_angle_limits(p.soft.lower, p.soft.upper)
    supervisor = Supervisor(p.soft,
                            Scripted(lambda t: float(s.reference(t)), s.name)
                            if cfg.start is Start.SCENARIO else None)
    recorder = open_recorder(files.rrd, cfg.recording.live, s, s.ts)
    if recorder is not None:
        stack.callback(_close_recorder, recorder)
    recorders: list[CycleRecorder] = [recorder] if recorder is not None else []
    if files.cycles is not None:
        from sdc_hil.telemetry.cycle_log import CycleLog

        cycle_log = CycleLog(files.cycles)
        stack.callback(cycle_log.close)
        recorders.append(cycle_log)
    both = recorders[0] if len(recorders) == 1 else _Both(*recorders) if recorders else None
    return ControlLoop(link, ctrl, supervisor.reference, p.settings, p.cycles, events,
                       supervisor, both, p.zero, plant_waits=lockstep_plant)


def _emulator_at_exit(drive: DriveSession, process: EmulatorProcess | None,
                      trace: Path | None) -> dict[str, object] | None:
    """The emulated drive's state once it has stopped; its trace written to `trace` (an
    emulator process has written it itself)."""
    if process is not None:
        return process.final_state()
    if drive.emulated is None:
        return None
    emulator = drive.emulated.emulator
    if trace is not None:
        emulator.save_trace(trace)
    d = emulator.drive
    return {"state": d.state.value, "applied_torque": d.applied_torque,
            "fault": d.fault_code.name}


async def _serve(cfg: ServiceConfig, p: Plan, bus: BusSpec, transport: Transport,
                 options: ServiceOptions, events: ServiceEvents,
                 files: RunFiles) -> ServeResult:
    # asyncio.to_thread's workers (saving the soft limits, the trajectory loader's waits) are
    # started by the loop thread and would inherit its SCHED_FIFO: made ordinary instead.
    asyncio.get_running_loop().set_default_executor(ThreadPoolExecutor(
        max_workers=2, thread_name_prefix="worker", initializer=background_thread))
    settings = p.settings
    emulate = (emulated_drive(p.scenario, bus.node_id, options.emulate_watchdog_s,
                              cfg.start is Start.SCENARIO, p.hard, options.emulate_clock)
               if options.emulate else None)
    own_process = emulate is not None and not isinstance(transport, InProcess)
    drive = DriveSession(transport, FrameIds(bus.node_id),
                         emulate=None if own_process else emulate, capture=files.capture)
    process: EmulatorProcess | None = None
    # Closed in reverse: the command server, the recorder, the link, the bus, the emulator,
    # then the signal handlers. The drive is disabled by then (the loop's own finally).
    async with contextlib.AsyncExitStack() as stack:
        stop, abort = _stop_signals(stack, events, settings.stop_ramp_s)
        events.notify.status("starting: opening the bus")
        if emulate is not None and not isinstance(transport, InProcess):
            from sdc_hil.bus.emulated import emulator_process

            process = await stack.enter_async_context(
                emulator_process(emulate, transport, options.emulate_trace))
        stack.push_async_exit(drive)
        await drive.start_drive()  # before the real-time knobs: its thread does not inherit
        if emulate is not None:
            log.info("emulated drive (firmware_sim%s): %s drive, plant clock %s, on %s",
                     f", pid {process.pid}" if process is not None else ", in this process",
                     p.scenario.drive.application.value, options.emulate_clock, transport)
        rt = apply(cfg.realtime)  # before the link: its receive thread inherits them
        control = _control_loop(cfg, p, drive.connect(), events, stack,
                                options.lockstep_plant, files)
        events.running = (f"running: {cfg.controller} at {1 / p.scenario.ts:g} Hz on "
                          f"{bus.interface}:{bus.channel}; real time: {rt.summary()}")
        if cfg.socket is not None:
            server = await start_command_server(cfg, p, control, bus, rt.summary())
            stack.push_async_callback(server.close)
        events.notify.status(f"starting: waiting for the drive on {bus.interface}:"
                             f"{bus.channel} (node {bus.node_id})")
        with gc_frozen(disable=cfg.realtime.freeze_gc):
            result = await control.run(stop, abort)
    emulated = _emulator_at_exit(drive, process, options.emulate_trace)
    return ServeResult(result, rt, events.pinger.pings, emulated)


def _after_the_loop(signum: int, frame: object) -> None:
    """A stop signal while the summary and files are written: the drive is disabled already,
    and being killed now (SIGTERM's default action) would only lose them."""
    log.info("%s: the loop has ended and the drive is disabled; finishing the summary",
             signal.Signals(signum).name)


def _stop_torques(result: LoopResult) -> list[float]:
    """The commands from the last one before the stop request to the end (the ramp)."""
    if result.stop_cycle is None:
        return []
    first, rec = result.record.chronological(result.cycles)
    start = max(result.stop_cycle - 1 - first, 0)
    return [float(u) + 0.0 for u in rec.u[start:]]  # no -0.0


def _how_it_ended(result: LoopResult) -> str:
    if result.fault is not None:
        return f"safe stop at cycle {result.fault_cycle}: {result.fault}"
    if result.stopped == "ramp":
        return f"ramped to zero on request from cycle {result.stop_cycle}"
    if result.stopped == "at once":
        return (f"disabled at once on request at cycle {result.cycles} (stop requested at "
                f"cycle {result.stop_cycle})")
    return "run complete"


def run_daemon(cfg: ServiceConfig, out: TextIO, options: ServiceOptions | None = None) -> int:
    options = options or ServiceOptions()
    p = plan(cfg, options.emulate, options.emulate_drive)
    site = options.emulate_site
    transport: Transport = (
        BusChannel(cfg.bus.interface, cfg.bus.channel) if not options.emulate
        else site.transport if site is not None and not isinstance(site.transport, InProcess)
        else InProcess.named("sdc-hil-emulated"))
    bus = replace(cfg.bus, interface=transport.interface, channel=transport.channel)
    notify = SystemdNotify()
    watchdog_s = watchdog_interval()
    if notify.enabled:
        log.info("systemd notify socket %s%s", notify.address,
                 f"; watchdog {watchdog_s:g} s, pinged every {watchdog_s / 2:g} s from the loop"
                 if watchdog_s else "")
    events = ServiceEvents(notify, watchdog_s)
    previous = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    umask = os.umask(RECORDING_UMASK)
    os.umask(umask | RECORDING_UMASK)  # at least as strict as it was
    try:
        r = cfg.recording
        files = run_files(r.dir, r.capture, r.rrd, r.summary_png, r.keep_runs)
        if files.directory is not None:
            log.info("recording run %s in %s", files.run_id, files.directory)
        if files.sidecar is not None:
            write_sidecar(files.sidecar, sidecar(cfg, p, bus, files, options.emulate))
        with logging_off_the_loop():
            served = asyncio.run(_serve(cfg, p, bus, transport, options, events, files))
        return _report(cfg, p, bus, served, events, out, files)
    except SdcError as exc:
        notify.status(f"failed: {exc}")
        raise
    finally:
        os.umask(umask)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        notify.close()


def write_summary(path: str, s: Scenario, result: LoopResult) -> Path:
    """The PNG summary of the cycles the record kept (the last loop.record_s seconds)."""
    from sdc_hil.telemetry.summary import write_summary_png

    first, r = result.record.chronological(result.cycles)
    kept = f" (cycles {first}-{result.cycles - 1})" if first else ""
    return write_summary_png(
        path, r.t, r.x, r.reference, r.lower, r.upper, r.u, r.d_hat, r.slack, r.compute_us,
        r.total_us, r.valid, s.ts, f"{s.name}: {result.cycles} cycles{kept}, "
        f"{_how_it_ended(result)}", gear_ratio=s.nominal.N_m)


def _report(cfg: ServiceConfig, p: Plan, bus: BusSpec, served: ServeResult,
            events: ServiceEvents, out: TextIO, files: RunFiles) -> int:
    """The run summary on `out`, the JSON and PNG, the final STATUS; the exit code."""
    s, settings, controller, result = p.scenario, p.settings, cfg.controller, served.loop
    json_path = Path(cfg.json) if cfg.json else None
    ended = _how_it_ended(result)
    events.stopping(f"stopped: {ended}; drive disabled")
    tracking = measured_tracking(s, result)
    out.write(f"{result.cycles} cycles of {controller} on {bus.interface}:{bus.channel}"
              f" ({'lockstep' if settings.lockstep else 'paced'}, period "
              f"{s.ts * 1e3:g} ms)\n")
    out.write(format_summary(result.jitter) + "\n")
    out.write(f"rejected frames: {result.rejects or 'none'}; drive emergencies: "
              f"{result.emergencies}\n")
    out.write("measured tracking: " + ", ".join(
        f"{k} {v:.4g}" if v is not None else f"{k} -" for k, v in tracking.items()) + "\n")
    out.write(f"real time: {served.realtime.summary()}\n")
    if events.pinger.every_ns is not None:
        out.write(f"systemd watchdog: {served.watchdog_pings} pings\n")
    if served.emulated_drive is not None:
        d = served.emulated_drive
        out.write(f"emulated drive at exit: {d['state']}, torque {d['applied_torque']:g} N m\n")
    if result.fault is not None:
        out.write(f"SAFE STOP at cycle {result.fault_cycle}: {result.fault}\n")
    else:
        out.write(f"stopped: {ended}\n")
    if files.summary_png is not None:
        out.write(f"wrote {write_summary(str(files.summary_png), s, result)}\n")
    if json_path is not None:
        write_json_atomic(json_path, {
            "controller": controller, "scenario": s.name, "cycles": result.cycles,
            "fault": result.fault, "fault_cycle": result.fault_cycle, "jitter": result.jitter,
            "rejects": result.rejects, "emergencies": result.emergencies,
            "measured_tracking": tracking, "stopped": result.stopped,
            "stop_cycle": result.stop_cycle, "stop_torques": _stop_torques(result),
            "stop_ramp_s": settings.stop_ramp_s, "realtime": served.realtime.as_dict(),
            "watchdog_pings": served.watchdog_pings, "emulated_drive": served.emulated_drive,
        })
    code = EXIT_SAFE_STOP if result.fault is not None else 0
    if files.sidecar is not None:
        with contextlib.suppress(OSError, SdcError):  # the run's end is reported above anyway
            doc = read_sidecar(files.sidecar)  # as the start wrote it
            doc.update(state="ended", ended=ended, cycles=result.cycles, exit_code=code,
                       fault=result.fault, fault_cycle=result.fault_cycle,
                       measured_tracking=tracking)
            write_sidecar(files.sidecar, doc)
    out.flush()
    for handler in logging.getLogger().handlers:
        handler.flush()
    sys.stderr.flush()
    return code
