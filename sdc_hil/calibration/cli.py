"""`sdc-hil calibrate zero` and `sdc-hil calibrate identify`.

Each subcommand updates its own fields of the calibration file (--out) and keeps the others, so
`zero` then `identify` leaves one file with both; identify excites the joint on the zeros found
before. Errors are SdcErrors: sdc_hil.cli prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from sdc_hil.schema.argtypes import angle, duration, node_id
from sdc_hil.tables import Column, Table

if TYPE_CHECKING:
    from sdc_hil.schema.scenario import Scenario

    from .file import Calibration
    from .session import IdentifyRun, Target, ZeroReading

DEFAULT_OUT = "out/calibration.yaml"
IDENTIFIED = Table((Column("", 14, "<"), Column("identified", 11), Column("std err", 9),
                    Column("before", 11), Column("change", 8)), sep=" ", indent="  ")


def _target(args: argparse.Namespace, s: Scenario) -> Target:
    from .session import Target

    if not args.emulate:
        return Target(args.interface, args.channel, args.node, lockstep=args.lockstep)
    from sdc_hil.bus.emulated import load_rig, rig_of

    rig = load_rig(args.emulate_rig) if args.emulate_rig else rig_of(s, args.seed)
    return Target(emulate=rig)


def _base(path: Path, s: Scenario) -> Calibration:
    """The existing calibration file (its other step is kept), else the scenario's nominal."""
    from .file import Calibration, load_calibration

    return load_calibration(path) if path.exists() else Calibration.nominal_of(s)


def cmd_zero(args: argparse.Namespace) -> int:
    from sdc_hil.schema.scenario import find_scenario  # a file or a built-in name

    from .file import write_calibration
    from .session import measure_zero

    s = find_scenario(args.scenario)
    out = Path(args.out)
    base = _base(out, s)
    z = measure_zero(_target(args, s), s, seconds=args.seconds, at=args.at)
    cal = base.with_steps("zero", motor_zero_rad=z.motor_zero_rad, link_zero_rad=z.link_zero_rad)
    print_zero(z, args.at, sys.stdout)
    print(f"wrote {write_calibration(cal, out)}")
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    from sdc_hil.schema.scenario import find_scenario

    from .excitation import ExcitationSettings
    from .file import write_calibration
    from .session import run_identify

    s = find_scenario(args.scenario)
    out = Path(args.out)
    base = _base(out, s)
    run = run_identify(_target(args, s), s, base, seconds=args.seconds,
                       excitation=ExcitationSettings(seed=args.seed))
    print_identify(s, base, run, sys.stdout)
    print(f"wrote {write_calibration(run.calibration, out)}")
    return 0


def print_zero(z: ZeroReading, at: float, out: TextIO) -> None:
    from .session import COUNT

    out.write(f"{z.samples} samples at rest, drive disabled; this pose is now {at:g} rad\n")
    for name, value, scatter in (("motor", z.motor_zero_rad, z.scatter_counts[0]),
                                 ("link", z.link_zero_rad, z.scatter_counts[1])):
        out.write(f"  {name:<5} zero {value:+.6f} rad ({value / COUNT:+.1f} counts), "
                  f"scatter {scatter:.2f} counts rms\n")


def print_identify(s: Scenario, base: Calibration, run: IdentifyRun, out: TextIO) -> None:
    """Identified values, standard errors, the model before and the relative change."""
    found, cal = run.identified, run.calibration
    lo, hi = run.y_range
    out.write(f"{cal.excitation_s:g} s excitation on {s.name}: joint angle {lo:+.3f} .. "
              f"{hi:+.3f} rad (limits {s.limits.lower:+g} .. {s.limits.upper:+g})\n")
    out.write(IDENTIFIED.header() + "\n")
    for name, unit in (("J_m", "kg m^2"), ("I_m", "kg m^2"), ("K_m", "N m/rad"),
                       ("coulomb_motor", "N m"), ("viscous_motor", "N m s"),
                       ("coulomb_link", "N m"), ("viscous_link", "N m s")):
        value, before = getattr(found, name), getattr(base, name)
        change = f"{(value / before - 1) * 100:+.1f} %" if before > 0 else "-"
        row = (name, f"{value:.4g}", f"{found.stderr[name]:.2g}", f"{before:.4g}", change)
        out.write(f"{IDENTIFIED.line(row)}  {unit}\n")
    out.write(f"  fit: residual {found.residual_rms:.3g} N m rms, condition number "
              f"{found.condition_number:.3g}, {found.samples} rows\n")


def _common(p: argparse.ArgumentParser, seconds: float, what: str, most: float) -> None:
    p.add_argument("--scenario", default="table1_limit_0.50",
                   help="file or built-in name: nominal model, limits, sample time")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="FILE",
                   help=f"calibration file to update (default {DEFAULT_OUT})")
    p.add_argument("--seconds", type=duration(most), default=seconds,
                   help=f"{what} (default {seconds:g} s, at most {most:g} s)")
    p.add_argument("--interface", default="socketcan", help="python-can interface")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--node", type=node_id, default=1, help="CANopen node id of the drive")
    p.add_argument("--lockstep", action="store_true",
                   help="unpaced, for an emulator in lockstep: next cycle when the last is done")
    em = p.add_argument_group("without a drive")
    em.add_argument("--emulate", action="store_true",
                    help="firmware_sim's drive emulator in this process, lockstep (replaces "
                    "--interface/--channel)")
    em.add_argument("--emulate-rig", metavar="RIG.yaml", default=None,
                    help="with --emulate: this rig file (e.g. config/rig.yaml with encoder "
                    "zero offsets) instead of the scenario's plant")
    em.add_argument("--seed", type=int, default=1,
                    help="encoder noise of the emulated rig; for identify also the dither")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `calibrate` with `zero` and `identify` to the `sdc-hil` subcommands."""
    c = sub.add_parser("calibrate", help="encoder zeros and model identification: a "
                       "calibration file the controller uses as its nominal model")
    csub = c.add_subparsers(dest="calibrate_command", required=True, metavar="STEP")
    z = csub.add_parser("zero", help="encoder zero offsets, read at rest with the drive "
                        "disabled")
    _common(z, 0.5, "how long to read at rest", 60.0)
    z.add_argument("--at", type=angle, default=0.0, metavar="ANGLE",
                   help="the link angle of the present pose, rad (default 0), within the "
                   "scenario's limits")
    z.set_defaults(func=cmd_zero)
    i = csub.add_parser("identify", help="excitation run within the limits, then least "
                        "squares for J_m, I_m, K_m and friction")
    _common(i, 10.0, "excitation time", 3600.0)
    i.set_defaults(func=cmd_identify)
