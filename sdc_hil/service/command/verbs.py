"""CLI verbs that talk to the running daemon over its command socket.

    sdc-hil status | enable | disable | stop | reset
    sdc-hil jog --to ANGLE | --by DELTA [--speed RAD_S]
    sdc-hil limits show | set --lower L --upper U
    sdc-hil reference hold | step VALUE | sine --amplitude A --frequency F [--offset O] | file PATH

Each takes --socket PATH (default $SDC_HIL_SOCKET, else /run/sdc-hil/sdc-hil.sock) and --json
(print the daemon's reply as one JSON line on stdout, a refusal too). Exit codes, systemctl-
like: 0 done; 1 the daemon refused (`sdc-hil: VERB: reason` on stderr); 2 a usage mistake
(argparse's, also lower >= upper, a band narrower than one encoder count or a bad trajectory
file, caught before asking); 3 the daemon could not be asked (no daemon, permission denied,
timeout, unreadable reply), as LSB's "program is not running".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sdc_hil.errors import ConfigError
from sdc_hil.schema import values
from sdc_hil.schema.argtypes import angle, jog_speed, non_negative_angle, positive_float
from sdc_hil.schema.values import DEFAULT_SOCKET
from sdc_hil.tables import Column, Table

from .client import ClientError, request
from .wire import RequestError

EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE = 1, 2, 3
Reply = dict[str, Any]
STATUS_ROWS = Table((Column("", 10), Column("", 0, "<")), sep=": ")  # label: text


def _f(value: Any, spec: str) -> str:
    return "-" if not isinstance(value, int | float) else format(value, spec)


def _pair(value: Any) -> str:
    if not isinstance(value, list) or len(value) != 2:
        return "-"
    return f"[{_f(value[0], '.3f')}, {_f(value[1], '.3f')}]"


def describe_reference(ref: Any) -> str:
    """The status reply's reference: its one-line text."""
    text = ref.get("text") if isinstance(ref, dict) else None
    return str(text) if text else "-"


def _limits_line(reply: Reply) -> str:
    angle = reply.get("angle")
    on = f" on the {angle}" if isinstance(angle, str) else ""
    return f"soft {_pair(reply.get('soft'))} rad  hard {_pair(reply.get('hard'))} rad{on}"


def _limits_reply(reply: Reply) -> str:
    message = _message(reply)
    return f"{message}\n{_limits_line(reply)}" if message else _limits_line(reply)


def format_status(r: Reply) -> str:
    """The status reply (schema in wire.py) as systemctl status would show it."""
    def part(key: str) -> dict[str, Any]:
        value = r.get(key)
        return value if isinstance(value, dict) else {}

    drive, joint, limits, dist, loop = (part(k) for k in
                                        ("drive", "joint", "limits", "disturbance", "loop"))
    fault = drive.get("fault")
    rows = [
        ("State", f"{r.get('state') or '-'}   Drive: {drive.get('state') or '-'} "
                  f"({f'fault {fault}' if fault else 'no fault'})"),
        ("Joint", f"link angle {_f(joint.get('link'), '.4f')} rad  motor angle / N "
                  f"{_f(joint.get('motor'), '.4f')} rad  link velocity "
                  f"{_f(joint.get('velocity'), '.2f')} rad/s"),
        ("Reference", describe_reference(r.get("reference"))),
        ("Limits", _limits_line(limits)),
        ("Torque", f"{_f(r.get('torque'), '.3f')} N m   Disturbance est.: motor "
                   f"{_f(dist.get('motor'), '.3f')}, link {_f(dist.get('link'), '.3f')} "
                   "rad/s^2"),
        ("Loop", f"{_f(loop.get('cycles'), 'd')} cycles, deadline misses "
                 f"{_f(loop.get('deadline_misses'), 'd')} "
                 f"({_f(_percent(loop.get('deadline_miss_ratio')), '.3f')} %), feedback misses "
                 f"{_f(loop.get('feedback_misses'), 'd')}"
                 + (f", {starved} commands ran without idle time" if (
                     starved := loop.get("commands_without_idle")) else "")
                 + (f", {late} commands later than the modelled delay" if (
                     late := loop.get("late_commands")) else "")),
    ]
    head = (f"● sdc-hil — {r.get('service') or '-'}: {r.get('controller') or '-'} at "
            f"{_f(r.get('rate_hz'), 'g')} Hz on {r.get('bus') or '-'}")
    return "\n".join([head] + [STATUS_ROWS.line(row) for row in rows])


def _percent(ratio: Any) -> Any:
    return ratio * 100 if isinstance(ratio, int | float) else None


def _message(reply: Reply) -> str | None:
    message = reply.get("message")
    return str(message) if message else None


def _call(args: argparse.Namespace, verb: str, show: Callable[[Reply], str | None],
          **fields: Any) -> int:
    name = args.cli_verb
    try:
        reply = request(args.socket, verb, **fields)
    except RequestError as exc:  # its message starts with the verb already
        print(f"sdc-hil: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ClientError as exc:
        print(f"sdc-hil: {name}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    if args.json:
        print(json.dumps(reply))
    elif reply["ok"]:
        text = show(reply)
        if text:
            print(text)
    else:
        print(f"sdc-hil: {name}: {reply.get('error') or 'refused'}", file=sys.stderr)
    return 0 if reply["ok"] else EXIT_REFUSED


def cmd_status(args: argparse.Namespace) -> int:
    return _call(args, "status", format_status)


def cmd_action(args: argparse.Namespace) -> int:
    return _call(args, args.cli_verb, _message)


def cmd_jog(args: argparse.Namespace) -> int:
    move = {"to": args.to} if args.to is not None else {"by": args.by}
    speed = {} if args.speed is None else {"speed": args.speed}
    return _call(args, "jog", _message, **move, **speed)


def cmd_limits(args: argparse.Namespace) -> int:
    if args.action == "show":
        return _call(args, "limits", _limits_reply, action="show")
    try:  # a band the daemon would refuse by its width alone (the order: the wire's check)
        if args.lower < args.upper:
            values.band(args.lower, args.upper)  # AngleLimits' rule
    except ValueError as exc:
        print(f"sdc-hil: limits: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return _call(args, "limits", _limits_reply, action="set", lower=args.lower, upper=args.upper)


def cmd_reference(args: argparse.Namespace) -> int:
    if args.kind == "file":
        from .trajectory_csv import read_rows  # without numpy: the CLI starts fast

        # The daemon has its own working directory; check the file here to fail early.
        path = Path(args.path).resolve()
        try:
            read_rows(path)
        except ConfigError as exc:
            print(f"sdc-hil: reference: {exc}", file=sys.stderr)
            return EXIT_USAGE
        return _call(args, "reference", _message, kind="file", path=str(path))
    fields: dict[str, Any] = {}
    if args.kind == "step":
        fields = {"value": args.value}
    elif args.kind == "sine":
        fields = {"amplitude": args.amplitude, "frequency": args.frequency, "offset": args.offset}
    return _call(args, "reference", _message, kind=args.kind, **fields)


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--socket", type=Path, metavar="PATH",
                        default=os.environ.get("SDC_HIL_SOCKET") or DEFAULT_SOCKET,
                        help="the daemon's command socket (default $SDC_HIL_SOCKET, else "
                        f"{DEFAULT_SOCKET})")
    common.add_argument("--json", action="store_true", help="print the reply as JSON")
    return common


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the daemon's verbs to the `sdc-hil` subcommands; each sets `func` and `cli_verb`."""
    common = [_common()]

    def verb(name: str, help: str, func: Callable[[argparse.Namespace], int] | None,
             into: argparse._SubParsersAction[argparse.ArgumentParser] = sub,
             cli_verb: str | None = None) -> argparse.ArgumentParser:
        p = into.add_parser(name, help=help, parents=common if func else [])
        if func:
            p.set_defaults(func=func, cli_verb=cli_verb or name)
        return p

    verb("status", "the running daemon's state, joint, reference, limits and loop", cmd_status)
    verb("enable", "enable the drive, holding the joint where it is", cmd_action)
    verb("disable", "fade the torque to zero (the joint held), then disable the drive",
         cmd_action)
    verb("stop", "quick stop: zero torque now, latched until `sdc-hil reset`", cmd_action)
    verb("reset", "clear a safe stop or drive fault; the drive stays disabled", cmd_action)

    j = verb("jog", "move the joint to an angle, or by an angle, within the soft limits", cmd_jog)
    to = j.add_mutually_exclusive_group(required=True)
    to.add_argument("--to", type=angle, metavar="ANGLE", help="target link angle, rad")
    to.add_argument("--by", type=angle, metavar="DELTA", help="relative move, rad")
    j.add_argument("--speed", type=jog_speed, metavar="RAD_S",
                   help="rad/s (default: the daemon's jog speed)")

    lim = verb("limits", "show or set the soft limits (the CBF bounds)", None)
    lsub = lim.add_subparsers(dest="action", required=True, metavar="ACTION")
    verb("show", "the soft and the hard limits", cmd_limits, lsub, "limits")
    ls = verb("set", "new soft limits, within the hard limits; persisted", cmd_limits, lsub,
              "limits")
    ls.add_argument("--lower", type=angle, required=True, metavar="L", help="rad")
    ls.add_argument("--upper", type=angle, required=True, metavar="U", help="rad")

    ref = verb("reference", "what the joint follows", None)
    rsub = ref.add_subparsers(dest="kind", required=True, metavar="KIND")
    verb("hold", "hold the present angle", cmd_reference, rsub, "reference")
    st = verb("step", "step to an angle", cmd_reference, rsub, "reference")
    st.add_argument("value", type=angle, metavar="VALUE", help="rad")
    sn = verb("sine", "offset + amplitude sin(2 pi frequency t)", cmd_reference, rsub,
              "reference")
    sn.add_argument("--amplitude", type=non_negative_angle, required=True, metavar="A",
                    help="rad")
    sn.add_argument("--frequency", type=positive_float, required=True, metavar="F", help="Hz")
    sn.add_argument("--offset", type=angle, default=0.0, metavar="O", help="rad (default 0)")
    fl = verb("file", "a trajectory CSV of t,angle lines (see sdc_hil/command/trajectory.py)",
              cmd_reference, rsub, "reference")
    fl.add_argument("path", metavar="PATH")
