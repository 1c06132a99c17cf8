"""The identification run's excitation: rich in frequency, inside the angle limits.

A reference and a controller. The reference is a multisine (Schroeder phases, low crest
factor) spanning `range_fraction` of the limit range, faded in so it starts at the centre. The
controller is a gentle LQR of the nominal model on that reference plus a PRBS torque dither, which
excites the flexible mode (~50 Hz) that separates J_m, I_m and K_m; the sum goes through the
one-step CBF filter of the LQR + CBF baseline on limits tightened by `margin_fraction` of the
range, and is bounded by `torque_fraction` of the torque bounds. The dither is drawn from a
seeded generator, so a run is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from sdc_hil.core.controller import Controller, StepInfo
from sdc_hil.core.lqr import cbf_filter, lqr_gain
from sdc_hil.core.model import DiscreteModel, steady_state_map
from sdc_hil.schema.controller import ControllerSettings
from sdc_hil.schema.limits import Limits

from .file import Calibration, zeroed


@dataclass(frozen=True)
class ExcitationSettings:
    range_fraction: float = 0.6  # reference peak-to-peak over (y_max - y_min)
    margin_fraction: float = 0.1  # CBF limits moved inwards by this fraction of the range
    frequencies_hz: tuple[float, ...] = (0.2, 0.45, 0.8, 1.3, 1.9, 2.7, 3.6)
    fade_in_s: float = 1.0  # the multisine's amplitude ramps up over this
    dither_fraction: float = 0.1  # PRBS amplitude over the torque bound
    dither_hold: int = 4  # samples per PRBS bit: its spectrum falls off beyond fs / (2 hold)
    torque_fraction: float = 0.5  # of the torque bounds, the most the excitation commands
    # LQR weights of the excitation, far gentler than the controller's (q_angle 1e4, r 1e-2):
    # the nominal model may be wrong by a factor 2, and with the controller's velocity gain a
    # true J_m of half the nominal makes the loop chatter at Nyquist, most samples at the
    # torque bound. The reference is slow, it needs no bandwidth.
    q_angle: float = 1e3
    r: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.range_fraction < 1 - 2 * self.margin_fraction:
            raise ValueError("range_fraction must lie in (0, 1 - 2 margin_fraction)")
        if not 0 <= self.margin_fraction < 0.5:
            raise ValueError(f"margin_fraction must lie in [0, 0.5), got {self.margin_fraction}")
        if not self.frequencies_hz or min(self.frequencies_hz) <= 0:
            raise ValueError("frequencies_hz must be positive and not empty")
        if not 0 <= self.dither_fraction <= self.torque_fraction <= 1:
            raise ValueError("need 0 <= dither_fraction <= torque_fraction <= 1")
        if self.dither_hold < 1 or self.fade_in_s < 0:
            raise ValueError("dither_hold must be at least 1 and fade_in_s >= 0")
        if not (self.q_angle > 0 and self.r > 0):
            raise ValueError("q_angle and r must be positive")


class Multisine:
    """r(t) = centre + half span * fade(t) * sum sin(2 pi f_i t + phi_i) / peak."""

    def __init__(self, limits: Limits, settings: ExcitationSettings, seconds: float) -> None:
        f = np.asarray(settings.frequencies_hz, dtype=float)
        k = np.arange(1, len(f) + 1)
        self._w = 2 * math.pi * f
        self._phi = -math.pi * k * (k - 1) / len(f)  # Schroeder
        grid = np.arange(0.0, max(seconds, 1.0 / f.min()), 1e-3)
        peak = float(np.max(np.abs(np.sin(np.outer(grid, self._w) + self._phi).sum(axis=1))))
        self._centre = 0.5 * (limits.lower + limits.upper)
        self._gain = 0.5 * settings.range_fraction * (limits.upper - limits.lower) / peak
        self._fade = settings.fade_in_s

    def __call__(self, t: float) -> float:
        fade = 0.5 - 0.5 * math.cos(math.pi * min(t / self._fade, 1.0)) if self._fade else 1.0
        return self._centre + self._gain * fade * float(np.sin(self._w * t + self._phi).sum())


class ExcitationController(Controller):
    """LQR on the nominal model + PRBS dither, CBF-filtered on tightened limits.

    With `zero` the measurement is zeroed first (the offsets of `calibrate zero`).
    """

    model: DiscreteModel

    def __init__(self, model: DiscreteModel, settings: ControllerSettings, limits: Limits,
                 excitation: ExcitationSettings, cycles: int,
                 zero: Calibration | None = None) -> None:
        super().__init__("excitation", model.n)
        self.model, self.settings, self.zero = model, settings, zero
        margin = excitation.margin_fraction * (limits.upper - limits.lower)
        self.y_min, self.y_max = limits.lower + margin, limits.upper - margin
        self.u_min = excitation.torque_fraction * limits.torque_min
        self.u_max = excitation.torque_fraction * limits.torque_max
        self.K = lqr_gain(model, replace(settings, q_angle=excitation.q_angle, r=excitation.r))
        T = steady_state_map(model)
        self._x_bar_r = T[: model.n, model.n]
        self._u_bar_r = float(T[model.n, model.n])
        rng = np.random.default_rng(excitation.seed)
        bits = rng.choice((-1.0, 1.0), size=cycles // excitation.dither_hold + 1)
        amplitude = excitation.dither_fraction * min(-limits.torque_min, limits.torque_max)
        self.dither = amplitude * np.repeat(bits, excitation.dither_hold)[:cycles]

    def _compute(self, x: np.ndarray, reference: float, info: StepInfo) -> float:
        if self.zero is not None:
            zeroed(x, self.zero)
        m, s = self.model, self.settings
        k = (self.counters.steps - 1) % len(self.dither)
        u = (self._u_bar_r * reference - float(self.K @ (x - self._x_bar_r * reference))
             + float(self.dither[k]))
        info.status = "excitation"
        return cbf_filter(m, x, u, self.y_min, self.y_max, self.u_min, self.u_max, s.gamma1,
                          s.gamma2, info)
