"""Run `calibrate zero` and `calibrate identify` against a drive on the bus or emulated here.

zero: the drive stays disabled (DISABLE with 0 N m answers every SYNC, which also keeps its
command watchdog fed) while the positions are read for a while at rest; the mean readings are
the encoder zeros, so the present pose becomes the angle `at`. It refuses when the joint moves
or the readings scatter more than an encoder at rest does.

identify: the fixed-rate control loop (loop.ControlLoop) runs the excitation for `seconds`,
then least squares on the zeroed record gives the model.

With an emulated rig, firmware_sim's drive emulator runs in this process on its own thread
over a python-can virtual bus, in lockstep (one plant step per SYNC), as `sdc-hil run
--emulate` does: the one path from here into firmware_sim, imported only then.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from sdc_hil.bus.frames import COUNTER_FIRST, POSITION, ControlWord, FrameIds, next_counter
from sdc_hil.bus.link import ControllerLink
from sdc_hil.bus.session import BusChannel, DriveSession, InProcess
from sdc_hil.core.model import discretize
from sdc_hil.runtime.foreground import Interrupted, ctrl_c_sets, run_in_foreground
from sdc_hil.runtime.loop import ControlLoop, LoopResult, LoopSettings
from sdc_hil.schema.scenario import Scenario, input_delay

from .excitation import ExcitationController, ExcitationSettings, Multisine
from .file import Calibration, Fit, apply_calibration, check_zero
from .identify import CalibrationError, Identified, IdentifyOptions, identify

if TYPE_CHECKING:
    from sdc_hil.bus.emulated import RigConfig

COUNT = POSITION.scale  # rad per encoder count, as the frames carry positions


@dataclass(frozen=True)
class Target:
    """The drive: on a bus, or firmware_sim emulating the rig `emulate` here (lockstep)."""

    interface: str = "socketcan"
    channel: str = "vcan0"
    node_id: int = 1
    emulate: RigConfig | None = None
    lockstep: bool = False  # unpaced cycles, for a lockstep emulator on the bus

    @property
    def paced(self) -> bool:
        return self.emulate is None and not self.lockstep


@dataclass(frozen=True)
class ZeroLimits:
    """When `calibrate zero` refuses."""

    max_speed: float = 0.05  # rad/s, |mean velocity| of either encoder
    max_drift_counts: float = 10.0  # mean of the last quarter against the first
    max_scatter_counts: float = 5.0  # std of the readings about their trend
    min_valid_fraction: float = 0.9  # of the cycles, with feedback in time


@dataclass(frozen=True)
class ZeroReading:
    motor_zero_rad: float
    link_zero_rad: float
    samples: int
    scatter_counts: tuple[float, float]  # motor, link


@dataclass(frozen=True)
class IdentifyRun:
    calibration: Calibration
    identified: Identified
    loop: LoopResult
    y_range: tuple[float, float]  # the measured joint angle theta / N_m over the run, rad
    true_x: np.ndarray | None  # (n, 4) the emulated plant's true states, if emulated


def _session(target: Target) -> DriveSession:
    if target.emulate is None:
        return DriveSession(BusChannel(target.interface, target.channel),
                            FrameIds(target.node_id))
    from sdc_hil.bus.emulated import LOCKSTEP_WATCHDOG_S, EmulatedDrive

    rig = target.emulate
    rig = replace(rig, drive=replace(rig.drive, watchdog_s=LOCKSTEP_WATCHDOG_S))
    return DriveSession(InProcess(), FrameIds(rig.node_id), emulate=EmulatedDrive(rig))


async def _read_at_rest(link: ControllerLink, cycles: int, period_s: float,
                        paced: bool, stop: asyncio.Event | None = None,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """`cycles` samples with the drive disabled: (x (n, 4), valid (n,)). Interrupted if `stop`
    is set meanwhile (checked every sample: a cancel could be lost, see foreground.py)."""
    x = np.full((cycles, 4), np.nan)
    valid = np.zeros(cycles, dtype=bool)
    counter = COUNTER_FIRST
    start = time.monotonic()
    for i in range(cycles):
        if stop is not None and stop.is_set():
            raise Interrupted(f"interrupted after {i} of {cycles} samples: nothing written, "
                              "the drive stayed disabled")
        if paced:
            await asyncio.sleep(max(start + i * period_s - time.monotonic(), 0.0))
        link.send_sync(counter)
        fb = await link.feedback(counter, 0.6 * period_s if paced else 1.0)
        link.send_torque(0.0, ControlWord.DISABLE, counter)
        if fb is not None:
            x[i], valid[i] = fb.x, True
        counter = next_counter(counter)
    return x, valid


def zero_from_readings(x: np.ndarray, valid: np.ndarray, N_m: float, at: float = 0.0,
                       limits: ZeroLimits | None = None) -> ZeroReading:
    """The zero offsets from readings at rest; raises CalibrationError if not at rest."""
    lim = limits or ZeroLimits()
    n = len(x)
    good = x[valid]
    if len(good) < max(lim.min_valid_fraction * n, 8):
        raise CalibrationError(f"only {len(good)} of {n} feedback samples arrived: is the drive "
                               "answering on this bus?")
    speed = np.abs(good[:, [1, 3]].mean(axis=0))
    quarter = len(good) // 4
    drift = np.abs(good[-quarter:, [0, 2]].mean(axis=0) - good[:quarter, [0, 2]].mean(axis=0))
    if speed.max() > lim.max_speed or drift.max() > lim.max_drift_counts * COUNT:
        raise CalibrationError(f"the joint is moving (mean speed {speed.max():.3g} rad/s, drift "
                               f"{drift.max() / COUNT:.0f} counts): hold it still and try again")
    k = np.arange(len(good))
    scatter = [float(np.std(good[:, j] - np.polyval(np.polyfit(k, good[:, j], 1), k))) / COUNT
               for j in (0, 2)]
    if max(scatter) > lim.max_scatter_counts:
        raise CalibrationError(f"the readings are noisy ({max(scatter):.1f} counts rms, limit "
                               f"{lim.max_scatter_counts:g}): vibration, or a bad encoder?")
    mean = good.mean(axis=0)
    # At rest the spring is relaxed: theta = N_m q, so both encoders read the angle `at`.
    motor, link = float(mean[0] - N_m * at), float(mean[2] - at)
    for name, value in (("motor zero", motor), ("link zero", link)):
        try:  # the file's own check, on the value derived, before anything is written
            check_zero(name, value)
        except ValueError as exc:
            raise CalibrationError(f"{exc} (pose at {at:g} rad)") from None
    return ZeroReading(motor, link, len(good), (scatter[0], scatter[1]))


def measure_zero(target: Target, s: Scenario, seconds: float = 0.5, at: float = 0.0,
                 limits: ZeroLimits | None = None) -> ZeroReading:
    """Read the encoders at rest for `seconds`, the drive disabled; see zero_from_readings.
    The pose `at` must lie within the scenario's limits (checked before the bus is opened)."""
    if not (math.isfinite(at) and s.limits.lower <= at <= s.limits.upper):
        raise CalibrationError(f"the pose at {at:g} rad is outside {s.name}'s limits "
                               f"[{s.limits.lower:g}, {s.limits.upper:g}] rad (the angle is in "
                               "rad, not degrees)")
    cycles = max(int(round(seconds / s.ts)), 8)

    async def read() -> tuple[np.ndarray, np.ndarray]:
        stop = asyncio.Event()
        async with _session(target) as drive:
            with ctrl_c_sets(stop):
                return await _read_at_rest(drive.link, cycles, s.ts, target.paced, stop)

    x, valid = asyncio.run(read())
    return zero_from_readings(x, valid, s.nominal.N_m, at, limits)


def run_identify(target: Target, s: Scenario, base: Calibration, seconds: float = 10.0,
                 excitation: ExcitationSettings | None = None,
                 options: IdentifyOptions | None = None) -> IdentifyRun:
    """The excitation run on `base`'s model and zeros, then least squares: `base` updated."""
    exc = excitation or ExcitationSettings()
    model_s = apply_calibration(s, base)
    cycles = int(round(seconds / s.ts))
    limits = s.limits
    delay = input_delay(s)
    if target.emulate is not None and s.controller.input_delay_s is None:
        delay = target.emulate.drive.input_delay(s.ts)  # the emulated rig's own drive timing
    model = discretize(model_s.nominal, s.ts, s.discretization, delay)
    ctrl = ExcitationController(model, s.controller, limits, exc, cycles, zero=base)
    reference = Multisine(limits, exc, seconds)
    settings = LoopSettings(period_s=s.ts, lockstep=not target.paced)

    async def excite() -> tuple[LoopResult, np.ndarray | None]:
        async with _session(target) as drive:
            result = await run_in_foreground(
                ControlLoop(drive.link, ctrl, reference, settings, cycles))
        emulated = drive.emulated
        return result, (emulated.emulator.trace().x if emulated is not None else None)

    result, true_x = asyncio.run(excite())
    if result.fault is not None:
        raise CalibrationError(f"the excitation run ended in a safe stop at cycle "
                               f"{result.fault_cycle}: {result.fault}")
    n = result.cycles
    rec = result.record
    x = rec.x[:n].copy()
    x[:, 0] -= base.motor_zero_rad
    x[:, 2] -= base.link_zero_rad
    found = identify(x, rec.u[:n], s.ts, base.N_m, rec.valid[:n], options, delay)
    fit = Fit(residual_rms=found.residual_rms, condition_number=found.condition_number,
              samples=found.samples, rel_stderr_J_m=found.rel_stderr("J_m"),
              rel_stderr_I_m=found.rel_stderr("I_m"), rel_stderr_K_m=found.rel_stderr("K_m"))
    cal = base.with_steps(
        "identify", J_m=found.J_m, I_m=found.I_m, K_m=found.K_m,
        coulomb_motor=found.coulomb_motor, viscous_motor=found.viscous_motor,
        coulomb_link=found.coulomb_link, viscous_link=found.viscous_link,
        excitation_s=n * s.ts, fit=fit, scenario=s.name)
    y = x[rec.valid[:n], 0] / base.N_m
    y_range = (float(y.min()), float(y.max())) if len(y) else (math.nan, math.nan)
    return IdentifyRun(cal, found, result, y_range, true_x)
