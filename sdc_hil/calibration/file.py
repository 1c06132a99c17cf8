"""The calibration file: the identified nominal model and the encoder zero offsets of one rig.

YAML, built and validated by :func:`sdc_hil.schema.loader.build` (one-line ConfigError naming
file, key and reason), written atomically. The controller uses it as its nominal model
(:func:`apply_calibration`) and subtracts the zero offsets from every measurement
(:func:`zeroed`). The friction estimates are recorded for the operator: the nominal model (15)
has no friction term, the disturbance observer takes it up.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import yaml

from sdc_hil.bus.frames import POSITION
from sdc_hil.errors import ConfigError
from sdc_hil.fileio import write_text_atomic
from sdc_hil.schema.loader import build, load_yaml
from sdc_hil.schema.nominal import JointParams
from sdc_hil.schema.scenario import Scenario

METHODS = ("nominal", "zero", "identify", "zero+identify")


@dataclass(frozen=True)
class Fit:
    """How well the least-squares fit of `calibrate identify` explained the excitation run."""

    residual_rms: float  # N m, of the stacked torque equations
    condition_number: float  # of the column-scaled regressor
    samples: int  # intervals used (after the zero-phase filter and decimation)
    rel_stderr_J_m: float
    rel_stderr_I_m: float
    rel_stderr_K_m: float

    def __post_init__(self) -> None:
        for name in ("residual_rms", "condition_number", "rel_stderr_J_m", "rel_stderr_I_m",
                     "rel_stderr_K_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if self.samples < 1:
            raise ValueError(f"samples must be at least 1, got {self.samples}")


@dataclass(frozen=True)
class Calibration:
    """A rig's calibrated nominal model (SI units) and encoder zeros, with provenance."""

    J_m: float  # motor inertia, kg m^2 (the controller's J_0)
    I_m: float  # link inertia, kg m^2
    K_m: float  # joint stiffness, N m/rad
    N_m: float = 1.0  # gear ratio: known, not identified
    coulomb_motor: float = 0.0  # N m
    viscous_motor: float = 0.0  # N m s/rad
    coulomb_link: float = 0.0
    viscous_link: float = 0.0
    motor_zero_rad: float = 0.0  # motor encoder reading at theta = 0
    link_zero_rad: float = 0.0  # link encoder reading at q = 0
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    method: str = "nominal"  # which steps produced it: one of METHODS
    scenario: str = ""  # the scenario whose nominal model and limits were used
    excitation_s: float = 0.0  # length of the identification run, s
    fit: Fit | None = None  # None unless identified

    def __post_init__(self) -> None:
        for name in ("J_m", "I_m", "K_m", "N_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and positive, got {value!r}")
        for name in ("coulomb_motor", "viscous_motor", "coulomb_link", "viscous_link",
                     "excitation_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        for name in ("motor_zero_rad", "link_zero_rad"):
            check_zero(name, getattr(self, name))
        try:
            datetime.fromisoformat(self.created)
        except ValueError:
            raise ValueError(f"created must be an ISO 8601 time, got {self.created!r}") from None
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if ("identify" in self.method) != (self.fit is not None):
            raise ValueError("fit must be given exactly when the method includes identify")

    @classmethod
    def nominal_of(cls, s: Scenario) -> Calibration:
        """The scenario's nominal model, zero offsets 0: what `calibrate zero` starts from."""
        n = s.nominal
        return cls(J_m=n.J_0, I_m=n.I_m, K_m=n.K_m, N_m=n.N_m, scenario=s.name)

    def with_steps(self, step: str, **changes: object) -> Calibration:
        """A copy with `changes` from the step "zero" or "identify", provenance updated."""
        done = {m for m in self.method.split("+") if m != "nominal"} | {step}
        method = "+".join(m for m in ("zero", "identify") if m in done)
        created = datetime.now(UTC).isoformat(timespec="seconds")
        return replace(self, method=method, created=created, **changes)  # type: ignore[arg-type]


def check_zero(name: str, value: float) -> None:
    """A zero offset is an encoder reading (at the zero pose): finite and one the position
    frames can carry (+-102943 rad), not -1e308 rad ("-inf counts")."""
    if not (math.isfinite(value) and abs(value) <= POSITION.maximum):
        raise ValueError(f"{name} must be a finite encoder reading within "
                         f"+-{POSITION.maximum:.1f} rad, got {value!r}")


def load_calibration(path: str | Path) -> Calibration:
    """A calibration file; raises ConfigError naming the file, the key and the reason. Every
    value is checked on load (Calibration's own checks: finite, in range)."""
    data, source = load_yaml(path)
    return build(Calibration, data, source)


def write_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write atomically: a reader (the daemon at start) sees the old file or the new one."""
    header = (f"# sdc-hil calibration ({cal.method}, {cal.created}); "
              "load with sdc_hil.calibration.file.load_calibration\n")
    return write_text_atomic(path, header + yaml.safe_dump(asdict(cal), sort_keys=False))


def apply_calibration(s: Scenario, cal: Calibration) -> Scenario:
    """The scenario with its nominal model replaced by the calibrated one. Refused when the
    gear ratio differs, or when an angle within the scenario's limits would be a reading the
    encoders cannot give with these zero offsets."""
    if not math.isclose(cal.N_m, s.nominal.N_m, rel_tol=1e-9):
        raise ConfigError(s.name, "nominal.N_m", f"gear ratio {s.nominal.N_m:g} differs from "
                          f"the calibration's {cal.N_m:g}: calibrated on another rig?")
    reach = max(abs(s.limits.lower), abs(s.limits.upper))
    for name, zero, gear in (("motor_zero_rad", cal.motor_zero_rad, cal.N_m),
                             ("link_zero_rad", cal.link_zero_rad, 1.0)):
        if abs(zero) + gear * reach > POSITION.maximum:
            raise ConfigError(s.name, f"calibration {name}", f"{zero:g} rad puts the limits "
                              f"[{s.limits.lower:g}, {s.limits.upper:g}] beyond the encoder's "
                              f"range (+-{POSITION.maximum:.1f} rad)")
    return replace(s, nominal=JointParams(J_0=cal.J_m, I_m=cal.I_m, K_m=cal.K_m, N_m=cal.N_m))


def zeroed(x: np.ndarray, cal: Calibration) -> np.ndarray:
    """Subtract the zero offsets from a measurement [theta, theta_dot, q, q_dot] in place.

    Every cycle: two float subtractions, no allocation. Returns x.
    """
    x[0] -= cal.motor_zero_rad
    x[2] -= cal.link_zero_rad
    return x


def zero_offsets(cal: Calibration) -> np.ndarray:
    """The offsets as a vector to subtract from [theta, theta_dot, q, q_dot] (loop's `zero`)."""
    return np.array([cal.motor_zero_rad, 0.0, cal.link_zero_rad, 0.0])
