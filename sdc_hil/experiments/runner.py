"""Lockstep closed loop without a bus: simulated time, the true plant of firmware_sim.

Each sample: the encoders measure the plant, the controller computes a torque from that
measurement, the torque (saturated to the drive's bounds) is held over one period while the
plant integrates. This is the loop the CAN link later runs frame by frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.plant import Encoders, Plant
from sdc_hil.core.controller import Controller
from sdc_hil.errors import ConfigError
from sdc_hil.schema.load import LoadChannel
from sdc_hil.schema.scenario import Scenario, scenario_controller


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


def controller_of(s: Scenario, name: str) -> Controller:
    return scenario_controller(s, name)


def run(s: Scenario, name: str, seed: int) -> Trace:
    plant, enc, ctrl = plant_of(s), encoders_of(s, seed), controller_of(s, name)
    n = s.steps
    t = np.arange(n) * s.ts
    ref = s.reference(t)
    x = np.zeros((n, 4))
    u = np.zeros(n)
    d_hat = np.zeros((n, 2))
    slack, margin, step_time = np.zeros(n), np.zeros(n), np.zeros(n)
    info = ctrl.info
    for k in range(n):
        x[k] = plant.state
        torque = ctrl.step(np.asarray(enc.measure(x[k])), float(ref[k]))
        u[k] = drive_plant(plant, s, torque, float(t[k]))
        d_hat[k] = info.d_hat
        slack[k], margin[k], step_time[k] = info.slack, info.margin, info.step_time
    c = ctrl.counters
    return Trace(name, seed, t, ref, x, u, d_hat, slack, margin, step_time,
                 c.solver_failures, c.slack_steps)


def drive_plant(plant: Plant, s: Scenario, torque: float, t: float) -> float:
    """One plant step under the commanded torque, clipped to the scenario's torque bounds, and
    the scenario's load at time t; returns the torque applied (`sdc-hil bench` uses it too)."""
    torque = min(max(torque, s.limits.torque_min), s.limits.torque_max)
    load = s.disturbance.torque(t)
    if s.disturbance.channel is LoadChannel.LINK:
        plant.step(torque, load)
    else:
        plant.step(torque + load, 0.0)
    return torque
