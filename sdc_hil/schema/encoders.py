"""The rig's encoders and the drive's velocity estimate: one type for the scenario's
`encoders:`, the rig file's and firmware_sim.plant.Encoders."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from .values import finite_non_negative, require, whole_at_least


class VelocitySource(str, Enum):
    # The drive's own high-rate estimator (a PLL at 10-40 kHz on real drives), whose lag at the
    # 1 kHz sample is negligible: modelled as the true velocity plus Gaussian noise of std
    # velocity_noise. The high-gain MPC limit-cycles near the angle limits on "difference".
    TRACKING = "tracking"
    DIFFERENCE = "difference"  # backward difference of the sampled counts: lags half a sample


@dataclass(frozen=True)
class EncoderParams:
    """Defaults: the built-in scenarios' encoders (17-bit, half a count of noise, tracking)."""

    motor_counts_per_rev: int = 2**17
    link_counts_per_rev: int = 2**17
    noise_counts: float = 0.5  # std of Gaussian noise added in counts, before quantization
    velocity_filter_hz: float = 0.0  # first-order low-pass on the velocity estimate; 0 = none
    velocity_source: VelocitySource = VelocitySource.TRACKING
    velocity_noise: float = 0.02  # rad/s, std of the "tracking" estimate
    # Mounting offsets of absolute encoders: the counts reported at the true angle 0. A real
    # rig's zero is wherever the encoder disc sat on assembly; `sdc-hil calibrate zero` finds it.
    motor_zero_counts: int = 0
    link_zero_counts: int = 0

    @classmethod
    def ideal(cls) -> EncoderParams:
        """Noiseless counts, velocity by backward difference: what an emulated rig has unless
        its file says otherwise."""
        return cls(noise_counts=0.0, velocity_source=VelocitySource.DIFFERENCE,
                   velocity_noise=0.0)

    def __post_init__(self) -> None:
        try:  # a plain string from code is taken as its member
            object.__setattr__(self, "velocity_source", VelocitySource(self.velocity_source))
        except ValueError:
            raise ValueError(f"velocity_source must be 'difference' or 'tracking', got "
                             f"{self.velocity_source!r}") from None
        for name in ("motor_counts_per_rev", "link_counts_per_rev"):
            whole_at_least(name, getattr(self, name), 1)
        for name in ("noise_counts", "velocity_filter_hz", "velocity_noise"):
            finite_non_negative(name, getattr(self, name))
        for name, per_rev in (("motor_zero_counts", self.motor_counts_per_rev),
                              ("link_zero_counts", self.link_counts_per_rev)):
            value = getattr(self, name)
            require(
                isinstance(value, int) and not isinstance(value, bool) and abs(value) < per_rev,
                f"{name} must be an int within one revolution (|n| < {per_rev}), got {value!r}",
            )
