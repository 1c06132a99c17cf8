"""`sdc-hil run`: the controller daemon, its configuration file overridden by the flags.

Building the parser imports nothing of the daemon; the handler imports it when it runs.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sdc_hil.cli_args import capture_path, controller
from sdc_hil.errors import SdcError
from sdc_hil.schema.argtypes import (
    node_id,
    output_path,
    period,
    positive_float,
    positive_int,
    stop_ramp,
)

if TYPE_CHECKING:
    from .config import ServiceConfig


def _fifo_priority(text: str) -> int:
    import os

    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    value = positive_int(text)
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"SCHED_FIFO priority must lie in {lo}..{hi}, "
                                         f"got {value}")
    return value


def _cpus(text: str) -> tuple[int, ...]:
    try:
        cpus = tuple(sorted({int(c) for c in text.split(",") if c.strip()}))
    except ValueError:
        cpus = ()
    if not cpus or cpus[0] < 0:
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 1 or 2,3, got {text!r}")
    return cpus


def _service_config(args: argparse.Namespace) -> ServiceConfig:
    """The configuration file's settings (or, without one, a scenario run), with every flag
    given on the command line in place of its key."""
    from dataclasses import replace

    from sdc_hil.schema.scenario import find_scenario

    from .config import ServiceConfig, SocketSettings, Start, load_service_config

    def given(**kw: Any) -> dict[str, Any]:  # None: not on the command line
        return {k: v for k, v in kw.items() if v is not None}

    if args.config is not None:
        cfg = load_service_config(args.config)
        cfg = replace(cfg, **given(scenario=args.scenario))
    elif args.scenario is not None:
        # A scenario named on the command line is asked to run: enabled from the start, for
        # the scenario's duration unless --seconds says otherwise.
        cfg = ServiceConfig(scenario=args.scenario, start=Start.SCENARIO,
                            seconds=find_scenario(args.scenario).duration)
    else:
        raise SdcError("run: give --config FILE (see config/daemon.yaml) or --scenario NAME")
    try:  # a flag against a key of the file (--capture with recording.dir)
        recording = replace(cfg.recording, **given(
            rrd=args.record, live=args.live, summary_png=args.summary,
            capture=str(args.capture) if args.capture else None, dir=args.recording_dir))
    except ValueError as exc:
        raise SdcError(f"run: recording: {exc}") from None
    return replace(
        cfg, **given(controller=args.controller, seconds=args.seconds, json=args.json,
                     calibration=args.calibration,
                     start=Start(args.start) if args.start else None),
        bus=replace(cfg.bus, **given(interface=args.interface, channel=args.channel,
                                     node_id=args.node)),
        loop=replace(cfg.loop, **given(
            period_s=args.period_s, lockstep=args.lockstep,
            lockstep_timeout_s=args.lockstep_timeout_s, watchdog_cycles=args.watchdog_cycles,
            startup_timeout_s=args.startup_timeout_s, stop_ramp_s=args.stop_ramp_s)),
        realtime=replace(cfg.realtime, **given(
            fifo_priority=args.sched_fifo, cpus=args.cpu, mlockall=args.mlockall,
            freeze_gc=args.freeze_gc)),
        socket=replace(cfg.socket or SocketSettings(), path=args.socket) if args.socket
        else cfg.socket,
        recording=recording,
    )


def cmd_run(args: argparse.Namespace) -> int:
    from sdc_hil.schema.drive import Application

    from .daemon import ServiceOptions, run_daemon
    from .logs import setup_logging

    setup_logging(verbose=args.verbose)
    cfg = _service_config(args)
    site = None
    if args.emulate:
        # Chosen first: a private network namespace holds the threads and processes started
        # after it, and nothing else may be in one (site.py says what runs where).
        from sdc_hil.bus.site import Where, place_emulator

        site = place_emulator(in_process_only=args.emulate_in_process,
                              why_in_process=_why_in_process(cfg))
        logging.getLogger("sdc_hil.service").log(
            logging.WARNING if site.where is Where.IN_PROCESS and not args.emulate_in_process
            else logging.INFO, "%s", site.line)
    options = ServiceOptions(
        emulate=args.emulate, emulate_trace=Path(args.emulate_trace) if args.emulate_trace
        else None, emulate_watchdog_s=args.emulate_watchdog_ms / 1e3
        if args.emulate_watchdog_ms is not None else None,
        emulate_drive=Application(args.emulate_drive), emulate_clock=args.emulate_clock,
        emulate_site=site)
    return run_daemon(cfg, sys.stdout, options)


def _why_in_process(cfg: ServiceConfig) -> str | None:
    """What a private network namespace would cut off: an abstract-namespace systemd notify
    socket, a live Rerun viewer over TCP."""
    if os.environ.get("NOTIFY_SOCKET", "").startswith("@"):
        return "systemd's notify socket is in the host's network namespace"
    if cfg.recording.live is not None:
        return "a live Rerun viewer is reached over the host's network"
    return None




def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `run` to the `sdc-hil` subcommands."""
    u = sub.add_parser("run", help="the controller daemon against the drive on the bus",
                       description="Flags override the keys of --config FILE.")
    u.add_argument("--config", metavar="FILE", help="daemon configuration (config/daemon.yaml)")
    u.add_argument("--scenario", help="file or built-in name: controller settings, nominal "
                   "model, limits and reference (without --config: run it, enabled at once)")
    u.add_argument("--controller", type=controller, default=None, help="default sdc_mpc")
    u.add_argument("--start", choices=("disabled", "scenario"), default=None,
                   help="disabled: wait for `sdc-hil enable` (the --config default); scenario: "
                   "follow the scenario's reference at once")
    u.add_argument("--interface", default=None, help="python-can interface (socketcan)")
    u.add_argument("--channel", default=None, help="CAN channel (vcan0)")
    u.add_argument("--node", type=node_id, default=None, help="CANopen node id (1)")
    u.add_argument("--seconds", type=positive_float, default=None,
                   help="run time (--config default: until stopped; with --scenario: its "
                   "duration)")
    u.add_argument("--period-s", type=period, default=None, metavar="S",
                   help="loop period (default: the scenario's ts)")
    u.add_argument("--lockstep", action=argparse.BooleanOptionalAction, default=None,
                   help="unpaced, for an emulator in lockstep: next cycle when the last is done")
    u.add_argument("--lockstep-timeout-s", type=positive_float, default=None, metavar="S",
                   help="with --lockstep: how long one feedback may take (1)")
    u.add_argument("--watchdog-cycles", type=positive_int, default=None,
                   help="cycles without valid feedback before the safe stop (K, 10)")
    u.add_argument("--startup-timeout-s", type=positive_float, default=None, metavar="S",
                   help="the drive must answer within S s of starting (5)")
    u.add_argument("--stop-ramp-s", type=stop_ramp, default=None, metavar="S",
                   help="on SIGTERM/SIGINT or disable: torque to zero over S s (0.2; a second "
                   "signal disables at once)")
    u.add_argument("--calibration", metavar="FILE",
                   help="nominal model and encoder zeros from `sdc-hil calibrate`")
    u.add_argument("--socket", metavar="PATH", help="command socket (status, enable, jog, ...)")
    u.add_argument("--json", type=output_path, metavar="OUT",
                   help="write the run's figures as JSON")
    u.add_argument("--verbose", "-v", action="store_true", help="debug logging")
    tm = u.add_argument_group("telemetry")
    tm.add_argument("--record", type=output_path, metavar="OUT.rrd",
                    help="Rerun recording of every cycle")
    tm.add_argument("--live", metavar="URL", help="stream to a Rerun viewer instead (e.g. "
                    "rerun+http://127.0.0.1:9876/proxy, or 'spawn')")
    tm.add_argument("--summary", type=output_path, metavar="OUT.png",
                    help="summary plot at the end of the run")
    tm.add_argument("--capture", type=capture_path, default=None, metavar="OUT.blf|OUT.asc",
                    help="every CAN frame of the bus (python-can's BLF or ASC writer), with "
                    "a sidecar OUT.json and cycle log OUT.cycles for `sdc-hil replay`")
    tm.add_argument("--recording-dir", metavar="DIR", default=None,
                    help="one directory per run, DIR/<UTC time>-<pid>/, with the capture, "
                    "sidecar, cycle log, Rerun recording and summary; DIR/latest links the "
                    "newest (in place of --record, --summary, --capture)")
    rt = u.add_argument_group("real time (each applied when permitted, else a warning)")
    rt.add_argument("--sched-fifo", type=_fifo_priority, default=None, metavar="PRIO",
                    help="SCHED_FIFO at this priority (1..99)")
    rt.add_argument("--cpu", type=_cpus, default=None, metavar="N[,M]",
                    help="pin the loop to these CPUs")
    rt.add_argument("--mlockall", action=argparse.BooleanOptionalAction, default=None,
                    help="lock all current and future memory (no page faults in the loop)")
    rt.add_argument("--freeze-gc", action=argparse.BooleanOptionalAction, default=None,
                    help="no garbage collection at all during the loop (setup's objects "
                    "are frozen out of it in any case: a full collection over them took "
                    "36-55 ms, past the drive's 50 ms command watchdog)")
    em = u.add_argument_group("without a drive")
    em.add_argument("--emulate", action="store_true",
                    help="run firmware_sim's drive emulator in place of a drive: its own "
                    "process on vcan0 or in a private network namespace where the host "
                    "allows, else in this process (replaces --interface/--channel)")
    em.add_argument("--emulate-in-process", action="store_true",
                    help="with --emulate: in this process on a virtual bus, in any case")
    em.add_argument("--emulate-drive", choices=("synchronous", "on_receipt"),
                    default="synchronous",
                    help="with --emulate: the drive applies a torque at the next SYNC "
                    "(default, CiA 402 cyclic synchronous) or when it arrives; the "
                    "controller predicts with that delay")
    em.add_argument("--emulate-clock", choices=("realtime", "lockstep"), default="realtime",
                    help="with --emulate: the plant follows the wall clock (default, as a "
                    "rig) or steps exactly one period per SYNC")
    em.add_argument("--emulate-trace", type=output_path, metavar="OUT.npz",
                    help="with --emulate: write the emulated rig's true trace at exit")
    em.add_argument("--emulate-watchdog-ms", type=positive_float, default=None, metavar="MS",
                    help="with --emulate: the emulated drive's command watchdog (default: the "
                    "rig's, 50 ms; sharing this process, it trips on a loaded machine)")
    u.set_defaults(func=cmd_run)
