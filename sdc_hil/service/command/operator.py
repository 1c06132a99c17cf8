"""The running daemon's operator commands: status, enable, disable, quick stop, reset, jog,
limits and reference, as the command socket delivers them.

Every command is checked against the loop's present state before anything changes: a refused
command raises CommandRefused with the reason and leaves everything as it was. Accepted ones
become supervisor requests the loop carries out at its next cycle (supervisor.py). Handlers run
on the loop's own asyncio thread between cycles, so they only read and set fields; the one slow
step, persisting new soft limits, runs in a worker thread before the limits change.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from sdc_hil.bus.frames import StatusBits
from sdc_hil.core.prediction import gear_ratio
from sdc_hil.errors import ConfigError, SdcError
from sdc_hil.fileio import write_text_atomic
from sdc_hil.runtime.loop import ControlLoop, fault_name, joint_angle
from sdc_hil.runtime.references import Hold, Jog, Reference, Sine
from sdc_hil.runtime.supervisor import Mode, Supervisor
from sdc_hil.schema import values
from sdc_hil.schema.limits import AngleLimits
from sdc_hil.schema.loader import build, load_yaml

from . import wire as proto
from .trajectory import confine, load_elsewhere

START_TOLERANCE = 1e-3  # rad: how far a new sine or trajectory may start from the present
FAR_FUTURE_S = 1e9  # s (30 years): a new reference is evaluated there too, as the loop would
ENABLE_MAX_SPEED = 0.2  # rad/s (link side): a joint coasting faster is not enabled


class CommandRefused(SdcError, ValueError):
    """A well-formed command the daemon will not carry out now; the message says why."""


def load_soft_limits(path: Path, hard: AngleLimits) -> AngleLimits:
    """Soft limits persisted by `sdc-hil limits set`, on the angle the hard limits bound;
    refused where the link cannot reach them (outside the hard limits)."""
    data, source = load_yaml(path)
    soft = build(AngleLimits, data, source, base=AngleLimits(output=hard.output))
    if soft.output is not hard.output:
        raise ConfigError(source, "output", f"soft limits on the {angle_name(soft)}, the "
                          f"daemon bounds the {angle_name(hard)}")
    if not hard.contains(soft.lower, soft.upper):
        raise ConfigError(source, "lower" if soft.lower < hard.lower else "upper",
                          unreachable(soft.lower, soft.upper, hard))
    return soft


def angle_name(lim: AngleLimits) -> str:
    """What the band bounds, for messages and status."""
    return {"link": "link angle", "motor": "motor angle / N",
            "both": "link angle and motor angle / N"}[lim.output.value]


def unreachable(lower: float, upper: float, hard: AngleLimits) -> str:
    """Why a soft band outside the hard limits is refused: the hard limits are the rig's, the
    end stops a little beyond them, so the link cannot reach past them."""
    return (f"soft limits [{lower:g}, {upper:g}] rad on the {angle_name(hard)} outside the rig's "
            f"hard limits [{hard.lower:g}, {hard.upper:g}]: the link cannot reach them")


def save_soft_limits(path: Path, limits: AngleLimits) -> None:
    write_text_atomic(path, "# soft joint limits (rad), written by `sdc-hil limits set`\n"
                      + yaml.safe_dump({"lower": limits.lower, "upper": limits.upper}))


@dataclass(frozen=True)
class JogSettings:
    speed: float = 0.2  # rad/s when the request names none
    max_speed: float = 1.0  # rad/s: faster jogs are refused

    def __post_init__(self) -> None:
        values.jog_speed("max_speed", self.max_speed)
        values.in_range("speed", self.speed, values.MIN_SPEED_RAD_S, self.max_speed, "rad/s")


@dataclass(frozen=True)
class ServiceInfo:
    """What status tells about the daemon itself."""

    controller: str
    bus: str  # interface:channel
    realtime: str  # realtime.RealtimeReport.summary()


class Operator:
    def __init__(self, loop: ControlLoop, hard: AngleLimits, limits_file: Path | None,
                 jog: JogSettings, info: ServiceInfo,
                 trajectory_dirs: Sequence[str | Path] = ()) -> None:
        """`trajectory_dirs`: `reference file` reads only files inside these (none: no file)."""
        self.loop, self.hard, self.limits_file, self.jog_settings = loop, hard, limits_file, jog
        self.info = info
        self.trajectory_dirs = tuple(trajectory_dirs)
        self._limits_lock = asyncio.Lock()  # one persist-then-apply at a time
        self._limits_pending = False
        self._loading: str | None = None  # the trajectory file being loaded

    # -- state ------------------------------------------------------------------------------
    @property
    def _sup(self) -> Supervisor:
        return self.loop.supervisor

    def _now(self) -> float:
        """The loop time of the next cycle (references start there)."""
        return self.loop.t + self.loop.period_s

    def _gear(self) -> float:
        m = self.loop.controller.model
        return gear_ratio(m) if m is not None else 1.0

    def _angle(self) -> float | None:
        x = self.loop.x_last
        return joint_angle(self.loop.controller, x) if x is not None else None

    def status(self) -> dict[str, Any]:
        """The reply of `status` (schema: command/wire.py)."""
        loop, sup = self.loop, self._sup
        fb, x = loop.last_feedback, loop.x_last
        d_hat = loop.controller.info.d_hat
        drive = None
        if fb is not None:
            faulted = bool(fb.status & StatusBits.FAULT)
            drive = {"state": "fault" if faulted else "enabled" if fb.status & StatusBits.ENABLED
                     else "disabled",
                     "fault": fault_name(fb.fault_code) if faulted else None}
        jitter = loop.jitter
        return {
            "service": "safe stop" if loop.fault is not None else "running",
            "controller": self.info.controller,
            "rate_hz": 1.0 / loop.period_s,
            "bus": self.info.bus,
            "state": sup.mode.name.lower(),
            "fault": loop.fault,
            "faults": loop.faults,
            "drive": drive,
            "joint": None if x is None else {
                "link": float(x[2]), "motor": float(x[0]) / self._gear(),
                "velocity": float(x[3])},
            "reference": {"text": sup.reference.describe(), "value": self._value_now()},
            "limits": self.limits(),
            "torque": loop.u_last,
            "disturbance": {"motor": float(d_hat[0]), "link": float(d_hat[1])},
            "slack": loop.controller.info.slack,
            "loop": {"cycles": loop.cycle, "deadline_misses": jitter.deadline_misses,
                     "deadline_miss_ratio": jitter.deadline_misses / max(
                         loop.cycle + jitter.skipped_periods, 1),
                     "feedback_misses": jitter.feedback_misses,
                     "late_commands": jitter.late_commands,
                     "modelled_delay_us": jitter.modelled_delay_us,
                     "commands_without_idle": loop.idle.starved},
            "realtime": self.info.realtime,
        }

    # -- drive state ------------------------------------------------------------------------
    def enable(self) -> str:
        sup, loop = self._sup, self.loop
        if sup.mode is Mode.FAULT:
            raise CommandRefused(f"in safe stop ({loop.fault}): `sdc-hil reset` first")
        if sup.mode is Mode.ENABLED:
            return "already enabled"
        if sup.mode is Mode.DISABLING:
            raise CommandRefused("still disabling (the torque is ramping down): try again")
        if sup.mode is Mode.STOPPING:
            raise CommandRefused("the daemon is stopping")
        if self._limits_pending:
            raise CommandRefused("the soft limits are being changed: try again")
        fb = loop.last_feedback
        if fb is not None and fb.status & StatusBits.FAULT:
            raise CommandRefused(f"the drive still reports {fault_name(fb.fault_code)}: "
                                 "wait for the reset to take, or `sdc-hil reset` again")
        y = self._angle()
        if y is None:
            raise CommandRefused("no feedback from the drive yet")
        lim = sup.limits
        if not lim.lower <= y <= lim.upper:
            raise CommandRefused(f"the joint is at {y:.4f} rad, outside the soft limits "
                                 f"[{lim.lower:g}, {lim.upper:g}]: widen them or move the joint")
        x = self.loop.x_last
        speed = max(abs(float(x[1])) / self._gear(), abs(float(x[3]))) if x is not None else 0.0
        if speed > ENABLE_MAX_SPEED:
            raise CommandRefused(f"the joint is moving at {speed:.2f} rad/s: enabling would "
                                 "brake it at full torque; wait until it is at rest")
        sup.request_enable()
        return f"enabling: holding {y:.4f} rad"

    def disable(self) -> str:
        sup = self._sup
        if sup.mode is Mode.DISABLED and sup.enable_requested:
            sup.enable_requested = False
            return "enable cancelled: the drive stays disabled"
        if sup.mode is Mode.FAULT:  # not "disabled": enable stays refused until a reset
            raise CommandRefused(f"in safe stop ({self.loop.fault}): the drive is disabled "
                                 "already and stays so; `sdc-hil reset` clears the fault")
        if sup.mode is Mode.STOPPING:
            return "the daemon is stopping: the torque is fading to zero already"
        if sup.mode is not Mode.ENABLED:
            return f"already {sup.mode.name.lower()}"
        sup.request_disable()
        return (f"disabling: torque to zero over {self.loop.settings.stop_ramp_s:g} s, then the "
                "drive is disabled")

    def quick_stop(self) -> str:
        if self._sup.mode is Mode.FAULT:
            return "in safe stop already: the drive is disabled"
        self._sup.request_quick_stop()
        return "quick stop: zero torque now, the drive latches QUICK_STOP until `sdc-hil reset`"

    def reset(self) -> str:
        if self._sup.mode is not Mode.FAULT:
            raise CommandRefused(f"nothing to reset: the joint is {self._sup.mode.name.lower()}")
        self._sup.request_reset()
        return f"resetting the fault ({self.loop.fault}): the drive stays disabled"

    # -- motion ---------------------------------------------------------------------------
    def _require_enabled(self, what: str) -> None:
        sup = self._sup
        if sup.mode is not Mode.ENABLED or sup.enable_requested or sup.disable_requested:
            raise CommandRefused(f"{what} needs the joint enabled (it is "
                                 f"{sup.mode.name.lower()}): `sdc-hil enable` first")
        if self._limits_pending:
            raise CommandRefused("the soft limits are being changed: try again")

    def _value_now(self) -> float | None:
        """The present reference at the next cycle; None if it cannot be evaluated (the loop
        replaces such a reference at its next cycle)."""
        try:
            return float(self._sup.reference(self._now()))
        except Exception:  # noqa: BLE001 - a status must not fail on it
            return None

    def _present(self) -> float:
        value = self._value_now()
        if value is None or not math.isfinite(value):
            raise CommandRefused("the present reference cannot be evaluated: try again")
        return value

    def _check_values(self, what: str, ref: Reference) -> None:
        """The reference evaluated as the loop will, at its first cycles, at its end and far
        ahead: anything not finite there (or its span) is refused."""
        t0, ts = self._now(), self.loop.period_s
        times = [t0 + k * ts for k in range(3)] + [t0 + FAR_FUTURE_S]
        duration = getattr(ref, "duration", None)
        if duration is not None:
            times.append(t0 + float(duration))
        for t in times:
            try:
                value = float(ref(t))
            except Exception:  # noqa: BLE001 - refused like a non-finite value
                value = math.nan
            if not math.isfinite(value):
                raise CommandRefused(f"{what} is not a finite angle at t = {t - t0:g} s from "
                                     "now: refused")
        if not all(map(math.isfinite, ref.span())):
            raise CommandRefused(f"{what} reaches a non-finite angle: refused")

    def _check_rate(self, what: str, rate: float) -> None:
        """References are held to the jog's speed limit, like a jog."""
        if not math.isfinite(rate):
            raise CommandRefused(f"{what} moves at a non-finite rate: refused")
        if rate > self.jog_settings.max_speed:
            raise CommandRefused(f"{what} moves at up to {rate:.3g} rad/s, faster than "
                                 f"jog.max_speed {self.jog_settings.max_speed:g} rad/s")

    def _check_start(self, what: str, start: float) -> None:
        """A reference must start where the present one is: a jump is a step the controller
        answers with full torque."""
        present = self._present()
        if abs(start - present) > START_TOLERANCE:
            ref = self._sup.reference
            held = isinstance(ref, Hold) or (isinstance(ref, Jog) and present == ref.target)
            where = (f"the joint is held at {present:.4f} rad" if held else
                     f"the present reference ({ref.describe()}) is at {present:.4f} rad")
            then = (f"`sdc-hil jog --to {start:.4f}` first" if isinstance(ref, Hold | Jog)
                    else f"`sdc-hil reference hold`, then `sdc-hil jog --to {start:.4f}`")
            raise CommandRefused(f"{what} starts at {start:.4f} rad, {where}: {then}")

    def _check_span(self, what: str, lo: float, hi: float) -> None:
        lim = self._sup.limits
        if not (lim.lower <= lo and hi <= lim.upper):
            beyond = lo if lo < lim.lower else hi
            raise CommandRefused(f"{what} reaches {beyond:.4f} rad, beyond the soft limits "
                                 f"[{lim.lower:g}, {lim.upper:g}]")

    def jog(self, to: float | None = None, by: float | None = None,
            speed: float | None = None) -> str:
        self._require_enabled("jog")
        speed = self.jog_settings.speed if speed is None else speed
        if not values.MIN_SPEED_RAD_S <= speed <= self.jog_settings.max_speed:
            raise CommandRefused(f"jog speed {speed:g} rad/s outside [{values.MIN_SPEED_RAD_S:.3g}"
                                 f", {self.jog_settings.max_speed:g}] (one encoder count a "
                                 "second to jog.max_speed)")
        t0 = self._now()
        start = self._present()
        target = to if to is not None else start + (by or 0.0)
        self._check_span("jog", min(start, target), max(start, target))
        ref = Jog(start, target, speed, t0)
        self._check_values("jog", ref)
        self._sup.set_reference(ref)
        return ref.describe()

    def set_reference(self, reference: Reference) -> str:
        """A reference whose times count from the next cycle (built with t0 = `now`)."""
        self._require_enabled("a new reference")
        self._check_values("the reference", reference)
        self._check_span("the reference", *reference.span())
        self._sup.set_reference(reference)
        return reference.describe()

    async def reference(self, args: proto.Reference) -> str:
        t0 = self._now()
        ref: Reference
        if isinstance(args, proto.HoldReference):
            self._require_enabled("a new reference")
            ref = Hold(self._present())
        elif isinstance(args, proto.StepReference):
            return self.jog(to=args.value)  # a step is taken at the jog speed
        elif isinstance(args, proto.SineReference):
            self._require_enabled("a new reference")
            nyquist = 0.5 / self.loop.period_s
            if args.frequency > nyquist:
                raise CommandRefused(f"a sine at {args.frequency:g} Hz is above the loop's "
                                     f"Nyquist frequency {nyquist:g} Hz")
            self._check_rate("the sine", 2 * math.pi * args.frequency * args.amplitude)
            self._check_start("the sine", args.offset)
            ref = Sine(args.amplitude, args.frequency, args.offset, t0)
        else:
            self._require_enabled("a new reference")  # before reading a file for nothing
            if not Path(args.path).is_absolute():  # the daemon's working directory is not yours
                raise CommandRefused(f"{args.path}: not an absolute path")
            try:  # here already: no loader process for a path it would refuse
                confine(args.path, self.trajectory_dirs)
            except ConfigError as exc:
                raise CommandRefused(str(exc)) from None
            if self._loading:
                raise CommandRefused(f"still loading {self._loading}: try again")
            self._loading = args.path
            try:  # in a process of its own: a large file takes a while to parse
                traj, fastest = await load_elsewhere(args.path, self.trajectory_dirs)
            except ConfigError as exc:
                raise CommandRefused(str(exc)) from None
            finally:
                self._loading = None
            self._require_enabled("a new reference")  # still, after the load
            self._check_rate("the trajectory", fastest)
            self._check_start("the trajectory", float(traj.angle[0]))
            ref = replace(traj, t0=self._now(), source=f"file {args.path}")
        return self.set_reference(ref)

    async def handle(self, request: proto.Request) -> dict[str, Any]:
        """The command server's handler: the reply's fields; CommandRefused -> an error reply."""
        verb, args = request.verb, request.args
        if verb == "status":
            return self.status()
        if verb == "limits":
            if isinstance(args, proto.LimitsSet):
                message = await self.set_limits(args.lower, args.upper)
                return {"message": message, **self.limits()}
            return self.limits()
        simple = {"enable": self.enable, "disable": self.disable, "stop": self.quick_stop,
                  "reset": self.reset}
        if verb in simple:
            return {"message": simple[verb]()}
        if verb == "jog" and isinstance(args, proto.Jog):
            return {"message": self.jog(args.to, args.by, args.speed)}
        if verb == "reference" and args is not None and not isinstance(
                args, proto.Jog | proto.LimitsShow | proto.LimitsSet):
            return {"message": await self.reference(args)}
        raise CommandRefused(f"{verb}: not understood")  # the protocol lets nothing else by

    # -- limits -----------------------------------------------------------------------------
    def limits(self) -> dict[str, list[float] | str]:
        lim = self._sup.limits
        return {"soft": [lim.lower, lim.upper], "hard": [self.hard.lower, self.hard.upper],
                "angle": angle_name(self.hard)}

    async def set_limits(self, lower: float, upper: float) -> str:
        try:
            new = AngleLimits(lower, upper, output=self.hard.output)
        except ValueError as exc:
            raise CommandRefused(str(exc)) from None
        if not self.hard.contains(lower, upper):
            raise CommandRefused(unreachable(lower, upper, self.hard))
        async with self._limits_lock:
            y, sup = self._angle(), self._sup
            moving = sup.mode is not Mode.DISABLED or sup.enable_requested
            if moving and y is not None and not (lower <= y <= upper):
                raise CommandRefused(f"the joint is at {y:.4f} rad, outside [{lower:g}, "
                                     f"{upper:g}]: jog inside first")
            lo, hi = self._sup.reference.span()  # infinite for a scenario's: the CBF clips it
            if (self._sup.mode is Mode.ENABLED and math.isfinite(lo) and math.isfinite(hi)
                    and not (lower <= lo and hi <= upper)):
                raise CommandRefused(f"the present reference ({self._sup.reference.describe()})"
                                     f" leaves [{lower:g}, {upper:g}]: change it first")
            if self.limits_file is not None:
                # Meanwhile enable, jog and references are refused: they would be checked
                # against the limits about to go.
                self._limits_pending = True
                try:
                    await asyncio.to_thread(save_soft_limits, self.limits_file, new)
                except OSError as exc:
                    raise CommandRefused(f"cannot persist the limits to {self.limits_file}: "
                                         f"{exc.strerror or exc}; nothing changed") from None
                finally:
                    self._limits_pending = False
            self._sup.set_limits(new)
        where = f", saved to {self.limits_file}" if self.limits_file is not None else ""
        return f"soft limits [{lower:g}, {upper:g}] rad{where}"
