"""Typed, frozen parameter objects for the controllers (validated where they are built)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

# The controllers by name (core/registry.py builds them): SDC-MPC, the paper's baselines and
# the ablations. Named here so a scenario file is checked where it is read.
CONTROLLERS = ("sdc_mpc", "mpc", "mpc_dob", "mpc_cbf", "robust_mpc", "sdc_mpc_nomargin",
               "sdc_mpc_hard", "lqr_cbf")


class Margin(str, Enum):
    NONE = "none"
    ADAPTIVE = "adaptive"  # disturbance-aware, driven by the observer (cbf.AdaptiveMargin)
    FIXED = "fixed"  # worst-case tightening of a robust MPC


class Estimator(str, Enum):
    """Where the velocities and the disturbance estimate come from (core/observer.py,
    core/kalman.py)."""

    DOB = "dob"  # the paper's DOB (20) on the measured state, velocities from the drive
    KALMAN = "kalman"  # Kalman filter on the disturbance-augmented model, positions only


@dataclass(frozen=True)
class ControllerSettings:
    """Controller tuning: the paper's N = 10, Q = 1e4, p = -100, but R = 1e-2 (see r).

    The weights are in joint units, so one set works for any gear ratio N_m (for N_m = 1
    they are the paper's): angles and velocities at the joint (theta / N_m, q), torque at the
    joint (N_m u). A rig with the same joint-side dynamics at another gear ratio gets the same
    closed loop.
    """

    horizon: int = 10
    q_angle: float = 1e4  # weight on the tracked joint angle error, 1/rad^2
    # Small weight on both joint-side velocities theta_dot / N_m and q_dot, 1/(rad/s)^2;
    # assumed, the paper gives none (docs/controller.md, "Assumptions").
    q_velocity: float = 1e-2
    # Input weight on the joint torque N_m u, 1/(N m)^2. The paper's 1e-3 limit-cycles near
    # the angle limits on the emulated rig (docs/controller.md, "Assumptions"); 1e-2 keeps the
    # same tracking.
    r: float = 1e-2
    # Input weight (joint torque, 1/(N m)^2) when the controller tracks the link angle
    # (limits.output link or both). The motor angle is then free in the cost but for its
    # velocity, and with 1e-2 the optimizer spent the torque from bound to bound every cycle
    # while riding a link limit under load (docs/controller.md, "Link-side limits").
    r_link: float = 1e-1
    pole: float = -100.0  # DOB continuous pole, 1/s
    # The link channel's own pole (d2, the load side), 1/s; None: `pole` for both channels, as
    # the paper. Faster is what a load step needs at 500 Hz (docs/controller.md, "500 Hz").
    pole_link: float | None = None
    gamma1: float = 0.5  # CBF rates in (0, 1] (the paper's rho_1, rho_2)
    gamma2: float = 0.5
    # 1/s: the rate of the link angle's fourth-order barrier (core/cbf.py), per second so it
    # does not depend on ts. Above the flexible mode (~330 rad/s): a slower rate lets the mode's
    # ripple dominate the fourth difference of q and the rows become infeasible (measured in
    # docs/controller.md, "Link-side limits").
    link_rate: float = 800.0
    # Multiplies the disturbance-aware margin on the link rows (on top of margin_scale): the
    # link feels a model error through the flexible mode, later than the 10-step horizon sees
    # it; 1.0 let the link cross a sine's clipped peaks by ~1 mrad (docs/controller.md).
    link_margin_scale: float = 1.5
    slack_linear: float = 1e6  # exact-penalty weight of the CBF slack, per rad
    slack_quadratic: float = 1e8  # per rad^2
    margin_scale: float = 1.0  # multiplies the disturbance-aware margin
    margin_cap: float = 0.05  # rad: the margin never tightens a limit by more than this
    robust_d1_max: float = 0.0  # rad/s^2: worst-case |d1| for the fixed-margin robust MPC
    robust_d2_max: float = 0.0  # rad/s^2: worst-case |d2|
    solver_eps: float = 1e-8
    solver_max_iter: int = 100
    # s from the sample to when its torque acts; None: what the drive's timing implies (one
    # period for a synchronous drive, its latency for one that applies torque on receipt)
    input_delay_s: float | None = None
    # None: kalman where the velocities are the encoders' difference quotients or the encoders
    # are noisier than a count, else dob (scenario.estimator; docs/controller.md, "Estimator")
    estimator: Estimator | None = None
    # The Kalman filter's measurement noise: quantization (a count^2 / 12) plus Gaussian noise of
    # the encoders' noise_counts, but at least this std in counts (docs/controller.md,
    # "Estimator": a filter trusting finer counts than this made the loop cross the limit).
    kalman_min_noise_counts: float = 5.0
    # Its process noise, std per sample: on both velocities (rad/s, model error) and on the
    # disturbances' random walks (rad/s^2).
    kalman_velocity_noise: float = 1.0e-3
    kalman_d1_noise: float = 20.0
    kalman_d2_noise: float = 20.0

    def __post_init__(self) -> None:
        if self.estimator is not None:
            try:  # a plain string from code is taken as its member
                object.__setattr__(self, "estimator", Estimator(self.estimator))
            except ValueError:
                raise ValueError(f"estimator must be 'dob' or 'kalman', got "
                                 f"{self.estimator!r}") from None
        if self.horizon < 1:
            raise ValueError(f"horizon N must be at least 1, got {self.horizon}")
        if not self.pole < 0:
            raise ValueError(f"pole must be negative (a stable observer), got {self.pole}")
        if self.pole_link is not None and not (
                math.isfinite(self.pole_link) and self.pole_link < 0):
            raise ValueError(f"pole_link must be negative (a stable observer), got "
                             f"{self.pole_link}")
        for name in ("r", "r_link"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} (input weight) must be positive, got "
                                 f"{getattr(self, name)}")
        for name in ("q_angle", "q_velocity", "slack_linear", "slack_quadratic",
                     "margin_scale", "link_margin_scale", "margin_cap", "robust_d1_max",
                     "robust_d2_max"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        for name in ("kalman_min_noise_counts", "kalman_velocity_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and non-negative, got {value}")
        for name in ("kalman_d1_noise", "kalman_d2_noise"):  # 0: that disturbance never learnt
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and positive, got {value}")
        if self.input_delay_s is not None and not (
                math.isfinite(self.input_delay_s) and self.input_delay_s >= 0):
            raise ValueError(f"input_delay_s must be finite and >= 0, got {self.input_delay_s}")
        if not (math.isfinite(self.link_rate) and self.link_rate > 0):
            raise ValueError(f"link_rate must be finite and positive, got {self.link_rate}")
        for name in ("gamma1", "gamma2"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in (0, 1], got {getattr(self, name)}")
