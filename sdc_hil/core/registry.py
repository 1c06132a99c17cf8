"""Named controllers: SDC-MPC, the paper's baselines and the Table 4 ablations."""

from __future__ import annotations

from collections.abc import Callable

from sdc_hil.schema.controller import ControllerSettings, Estimator, Margin
from sdc_hil.schema.limits import Limits
from sdc_hil.schema.scenario import Scenario, estimator, input_delay

from .controller import Controller
from .kalman import KalmanNoise
from .lqr import LqrCbfController
from .model import DiscreteModel, discretize
from .mpc import MpcController, MpcFeatures

# The last argument: the Kalman filter's noise, or None for the paper's DOB.
Factory = Callable[[DiscreteModel, ControllerSettings, Limits, KalmanNoise | None], Controller]


def _mpc(features: MpcFeatures) -> Callable[[str], Factory]:
    return lambda name: lambda m, s, lim, kf: MpcController(name, m, s, lim, features, kf)


_MPC_VARIANTS: dict[str, tuple[str, MpcFeatures]] = {
    "sdc_mpc": ("SDC-MPC (DOB + soft CBF + adaptive margin)", MpcFeatures()),
    "mpc": ("MPC (no DOB, no CBF)", MpcFeatures(dob=False, cbf=False)),
    "mpc_dob": ("MPC + DOB", MpcFeatures(dob=True, cbf=False)),
    "mpc_cbf": ("MPC + CBF (hard, no DOB)", MpcFeatures(dob=False, soft=False,
                                                         margin=Margin.NONE)),
    "robust_mpc": ("Robust MPC (fixed worst-case margin, hard)",
                   MpcFeatures(dob=False, soft=False, margin=Margin.FIXED)),
    "sdc_mpc_nomargin": ("SDC-MPC without the adaptive margin", MpcFeatures(margin=Margin.NONE)),
    "sdc_mpc_hard": ("SDC-MPC with a hard CBF (no slack)", MpcFeatures(soft=False)),
}

LABELS: dict[str, str] = {name: label for name, (label, _) in _MPC_VARIANTS.items()}
LABELS["lqr_cbf"] = "LQR + CBF"

SHORT: dict[str, str] = {
    "sdc_mpc": "SDC-MPC", "mpc": "MPC", "mpc_dob": "MPC + DOB", "mpc_cbf": "MPC + CBF",
    "robust_mpc": "Robust MPC", "sdc_mpc_nomargin": "SDC-MPC, no margin",
    "sdc_mpc_hard": "SDC-MPC, hard CBF", "lqr_cbf": "LQR + CBF",
}

FACTORIES: dict[str, Factory] = {
    name: _mpc(features)(name) for name, (_, features) in _MPC_VARIANTS.items()
}
FACTORIES["lqr_cbf"] = lambda m, s, lim, kf: LqrCbfController("lqr_cbf", m, s, lim, kf)


def make_controller(
    name: str, model: DiscreteModel, settings: ControllerSettings, limits: Limits,
    kalman: KalmanNoise | None = None,
) -> Controller:
    """The named controller; with `kalman`, estimating its state and disturbances with the
    Kalman filter of that noise instead of taking the measured velocities (and the DOB)."""
    try:
        factory = FACTORIES[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r}; choose from {', '.join(FACTORIES)}"
        ) from None
    return factory(model, settings, limits, kalman)


def scenario_controller(s: Scenario, name: str) -> Controller:
    """The named controller on the scenario's nominal model, limits and settings, predicting
    with the input delay the scenario's drive implies (or its controller says), with the
    estimator `scenario.estimator` resolves (the Kalman filter's noise from its encoders)."""
    model = discretize(s.nominal, s.ts, s.discretization, input_delay(s))
    kalman = (KalmanNoise.of(s.controller, s.encoders) if estimator(s) is Estimator.KALMAN
              else None)
    return make_controller(name, model, s.controller, s.limits, kalman)
