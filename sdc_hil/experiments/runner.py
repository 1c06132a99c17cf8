"""Lockstep closed loop without a bus: simulated time, the true plant of firmware_sim.

Each sample: the encoders measure the plant, the controller computes a torque from that
measurement, the torque (saturated to the drive's bounds) is held over one period while the
plant integrates. This is the loop the CAN link later runs frame by frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.plant import Encoders, Plant
from sdc_hil.core.registry import scenario_controller
from sdc_hil.errors import ConfigError
from sdc_hil.schema.load import LoadChannel
from sdc_hil.schema.scenario import Scenario


@dataclass(frozen=True)
class Trace:
    """One closed-loop run; arrays of length `steps`, sampled at the start of each period."""

    controller: str
    seed: int
    t: np.ndarray
    reference: np.ndarray
    x: np.ndarray  # true plant state (steps, 4)
    u: np.ndarray  # torque applied
    d_hat: np.ndarray  # (steps, 2)
    slack: np.ndarray
    margin: np.ndarray
    step_time: np.ndarray  # s, the controller's whole step
    solver_failures: int
    slack_steps: int


def plant_of(s: Scenario) -> Plant:
    try:
        return Plant(s.plant, s.ts, x0=s.plant.initial_state)
    except ValueError as exc:  # e.g. friction too stiff for this ts and substeps
        raise ConfigError(s.name, "plant", str(exc)) from None


def encoders_of(s: Scenario, seed: int) -> Encoders:
    return Encoders(s.encoders, s.ts, seed=seed)


def run(s: Scenario, name: str, seed: int) -> Trace:
    plant, enc, ctrl = plant_of(s), encoders_of(s, seed), scenario_controller(s, name)
    n = s.steps
    t = np.arange(n) * s.ts
    ref = s.reference(t)
    x = np.zeros((n, 4))
    u = np.zeros(n)
    d_hat = np.zeros((n, 2))
    slack, margin, step_time = np.zeros(n), np.zeros(n), np.zeros(n)
    info = ctrl.info
    held = 0.0  # the torque acting when the period begins (the drive's previous command)
    for k in range(n):
        x[k] = plant.state
        torque = ctrl.step(np.asarray(enc.measure(x[k])), float(ref[k]))
        u[k] = drive_plant(plant, s, torque, float(t[k]), held)
        held = u[k]
        d_hat[k] = info.d_hat
        slack[k], margin[k], step_time[k] = info.slack, info.margin, info.step_time
    c = ctrl.counters
    return Trace(name, seed, t, ref, x, u, d_hat, slack, margin, step_time,
                 c.solver_failures, c.slack_steps)


def drive_plant(plant: Plant, s: Scenario, torque: float, t: float, held: float = 0.0) -> float:
    """One period of the plant under the scenario's load at time t, with the torque command
    clipped to the scenario's torque bounds and applied as the scenario's drive applies it:
    `held` (the previous command) acts until it lands. Returns the clipped command (`sdc-hil
    bench` uses this too)."""
    torque = min(max(torque, s.limits.torque_min), s.limits.torque_max)
    load = s.disturbance.torque(t)
    link = s.disturbance.channel is LoadChannel.LINK
    delay = s.drive.input_delay(s.ts)
    if link:
        plant.step(torque, load, delay=delay, previous_torque=held)
    else:
        plant.step(torque + load, 0.0, delay=delay, previous_torque=held + load)
    return torque
