"""The true rig: flexible-joint plant, eqs. (8)-(9) of the paper, and its encoders.

State x = [theta, theta_dot, q, q_dot]: motor angle before the gear and link angle, rad and rad/s.

    J_m theta'' = u + Delta - tau / N_m,     Delta = -(motor friction)
    I_m q''     = Gamma_q + tau,             Gamma_q = load torque - (link friction)
    tau         = K_m (theta / N_m - q)      elastic torque on the link, eq. (3)

With end_stops set, Gamma_q also has the link's mechanical end stops: beyond one, a stiff
spring-damper pushes the link back (never pulls it: the contact force is clipped at zero).

The parameter types are the shared schema's (sdc_hil.schema.plant, .encoders: scenario and rig
files state them); the controller knows only its nominal model, core.model.JointParams, a type
of its own so the two are never confused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sdc_hil.schema.encoders import EncoderParams, VelocitySource
from sdc_hil.schema.plant import PlantParams
from sdc_hil.schema.values import finite_positive as _finite_positive
from sdc_hil.schema.values import require as _require

# Largest h*lambda on the negative real axis where classical RK4 is stable is about 2.785;
# keep a margin so the smoothed friction decays monotonically instead of ringing.
_RK4_REAL_LIMIT = 2.5
# Plant.advance_to: a remainder this close (relative to the sub-step) to 0 or to a whole
# sub-step is the rounding of duration / h, not a piece of its own.
_PIECE_TOLERANCE = 1e-9


def _as_state(x: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
    arr = np.asarray(x, dtype=float)
    _require(arr.shape == (4,), f"state must have shape (4,), got {arr.shape}")
    _require(bool(np.all(np.isfinite(arr))), f"state must be finite, got {arr}")
    return float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3])


class Plant:
    """Flexible joint integrated by classical RK4 with the inputs held (ZOH).

    :meth:`step` advances one period ts; :meth:`advance_to` any duration, so an input can
    switch at an arbitrary instant (the realtime emulator's command arrivals).
    """

    def __init__(
        self, params: PlantParams, ts: float, x0: Sequence[float] | np.ndarray | None = None
    ) -> None:
        _finite_positive("ts", ts)
        p = params
        h = ts / p.substeps
        # Near v = 0 the smoothed Coulomb term acts as a damper of rate F_c/(eps*J); explicit RK4
        # is only stable for h*rate below ~2.785, beyond it the rotor rings instead of sticking.
        for side, coulomb, viscous, inertia in (
            ("motor", p.coulomb_motor, p.viscous_motor, p.J_m),
            ("link", p.coulomb_link, p.viscous_link, p.I_m),
        ):
            rate = (coulomb / p.friction_smoothing + viscous) / inertia
            _require(
                h * rate <= _RK4_REAL_LIMIT,
                f"{side} friction too stiff for the integration step: h*rate = {h * rate:.3g} > "
                f"{_RK4_REAL_LIMIT} (h = {h:g} s); raise friction_smoothing or substeps",
            )
        if p.end_stops is not None:  # the stop is an oscillator of rate sqrt(k/I), damped c/I
            omega = math.sqrt(p.end_stop_stiffness / p.I_m)
            _require(
                h * omega <= 1.0 and h * p.end_stop_damping / p.I_m <= _RK4_REAL_LIMIT,
                f"end stops too stiff for the integration step: h*sqrt(k/I_m) = {h * omega:.3g}"
                f" (at most 1), h*c/I_m = {h * p.end_stop_damping / p.I_m:.3g} (h = {h:g} s); "
                "lower end_stop_stiffness or end_stop_damping, or raise substeps",
            )
        self.params = params
        self.ts = float(ts)
        self._h = h
        self._x0 = (0.0, 0.0, 0.0, 0.0) if x0 is None else _as_state(x0)
        self.reset()

    def reset(self, x0: Sequence[float] | np.ndarray | None = None) -> None:
        """Return to x0, or to the initial state given at construction; time restarts at 0."""
        if x0 is not None:
            self._x0 = _as_state(x0)
        self._th, self._thd, self._q, self._qd = self._x0
        self._origin = 0.0  # plant time of the last advance_to, exact
        self._steps = 0  # whole periods stepped since then

    @property
    def state(self) -> np.ndarray:
        return np.array([self._th, self._thd, self._q, self._qd])

    @property
    def time(self) -> float:
        """Simulated time, s.

        Counted in steps from the last :meth:`advance_to` target (0 if none), so it does not
        drift by summation: a plant only ever stepped has time ``steps * ts`` exactly.
        """
        return self._origin + self._steps * self.ts

    @property
    def elastic_torque(self) -> float:
        """K_m (theta/N_m - q): spring torque on the link, N m."""
        p = self.params
        return p.K_m * (self._th / p.N_m - self._q)

    def step(
        self,
        motor_torque: float,
        load_torque: float = 0.0,
        *,
        delay: float = 0.0,
        previous_torque: float = 0.0,
    ) -> None:
        """Advance by exactly ts; load_torque is the external torque on the link (in Gamma_q).

        With ``delay`` > 0 (at most ts) the motor torque is ``previous_torque`` for the first
        ``delay`` s of the period and ``motor_torque`` for the rest: the zero-order hold of a
        command that lands ``delay`` s after the sample. Each piece is integrated as
        :meth:`advance_to` does; delay 0 is the plain ZOH step, bit for bit.
        """
        if delay == 0.0:  # the 1 kHz path: no more work than a plain step
            self._integrate(motor_torque, load_torque, self.params.substeps, 0.0)
        else:
            d = float(delay)
            if not 0.0 <= d <= self.ts:
                raise ValueError(f"delay must be in [0, ts], got {delay!r}")
            self._integrate_for(previous_torque, load_torque, d)
            self._integrate_for(motor_torque, load_torque, self.ts - d)
        self._steps += 1

    def advance_to(self, t: float, motor_torque: float, load_torque: float = 0.0) -> None:
        """Integrate from :attr:`time` to plant time ``t`` with the torques held; time becomes t.

        Any duration: RK4 sub-steps of the nominal length ts/substeps, plus one shorter last
        piece for the remainder, so an input that switches at an arbitrary instant is integrated
        as a ZOH with its edge exactly there (not on the step grid). ``t`` equal to the current
        time changes nothing.
        """
        t = float(t)
        now = self.time
        _require(math.isfinite(t) and t >= now, f"t must be finite and >= time {now!r}, got {t!r}")
        self._integrate_for(motor_torque, load_torque, t - now)
        self._origin, self._steps = t, 0

    def _integrate_for(self, motor_torque: float, load_torque: float, duration: float) -> None:
        """Integrate ``duration`` s: whole sub-steps of h, then the remainder as one piece."""
        h = self._h
        n = int(duration / h)
        if duration - n * h > h * (1.0 - _PIECE_TOLERANCE):  # the division rounded down
            n += 1
        last = duration - n * h
        # A remainder within rounding noise of the division (|last| <= 1e-9 h) is not a piece:
        # a whole period split this way is integrated with exactly the nominal sub-steps.
        if abs(last) <= _PIECE_TOLERANCE * h:
            last = 0.0
        self._integrate(motor_torque, load_torque, n, last)

    def _integrate(self, motor_torque: float, load_torque: float, n: int, last: float) -> None:
        """n classical RK4 steps of h, then one of ``last`` s if it is > 0; torques held."""
        u = float(motor_torque)
        w = float(load_torque)
        _require(math.isfinite(u) and math.isfinite(w), f"torques must be finite: {u}, {w}")
        p = self.params
        # Plain floats on purpose: numpy's per-call overhead on 4-vectors would dominate at 1 kHz.
        K, N, inv_j, inv_i = p.K_m, p.N_m, 1.0 / p.J_m, 1.0 / p.I_m
        fcm, bm, fcl, bl = p.coulomb_motor, p.viscous_motor, p.coulomb_link, p.viscous_link
        inv_eps = 1.0 / p.friction_smoothing
        tanh = math.tanh
        lo, hi = p.end_stops if p.end_stops is not None else (-math.inf, math.inf)
        ks, cs = p.end_stop_stiffness, p.end_stop_damping

        def accel(th: float, thd: float, q: float, qd: float) -> tuple[float, float]:
            tau = K * (th / N - q)
            thdd = (u - tau / N - fcm * tanh(thd * inv_eps) - bm * thd) * inv_j
            stop = (min(0.0, -ks * (q - hi) - cs * qd) if q > hi
                    else max(0.0, ks * (lo - q) - cs * qd) if q < lo else 0.0)
            qdd = (w + tau + stop - fcl * tanh(qd * inv_eps) - bl * qd) * inv_i
            return thdd, qdd

        th, thd, q, qd = self._th, self._thd, self._q, self._qd
        for h, count in ((self._h, n), (last, 1 if last > 0.0 else 0)):
            h2 = 0.5 * h
            h6 = h / 6.0
            for _ in range(count):
                a1, b1 = accel(th, thd, q, qd)
                v2, r2 = thd + h2 * a1, qd + h2 * b1
                a2, b2 = accel(th + h2 * thd, v2, q + h2 * qd, r2)
                v3, r3 = thd + h2 * a2, qd + h2 * b2
                a3, b3 = accel(th + h2 * v2, v3, q + h2 * r2, r3)
                v4, r4 = thd + h * a3, qd + h * b3
                a4, b4 = accel(th + h * v3, v4, q + h * r3, r4)
                th += h6 * (thd + 2.0 * (v2 + v3) + v4)
                q += h6 * (qd + 2.0 * (r2 + r3) + r4)
                thd += h6 * (a1 + 2.0 * (a2 + a3) + a4)
                qd += h6 * (b1 + 2.0 * (b2 + b3) + b4)
        self._th, self._thd, self._q, self._qd = th, thd, q, qd


@dataclass(frozen=True)
class EncoderSample:
    """One reading of both encoders: the raw counts and what the drive reports from them."""

    motor_counts: int  # multi-turn, not wrapped, zero offset included
    link_counts: int
    theta: float  # motor_counts * resolution, rad
    theta_dot: float  # drive's velocity estimate, rad/s
    q: float
    q_dot: float

    def as_tuple(self) -> tuple[float, float, float, float]:
        return self.theta, self.theta_dot, self.q, self.q_dot


class Encoders:
    """Quantizing, optionally noisy position encoders plus the drive's velocity estimate.

    Positions are reported as counts + the zero offset (motor_zero_counts, link_zero_counts), as
    absolute encoders read wherever they were mounted. Velocity is the backward difference of
    consecutive measured positions over ts (the offset cancels), optionally low-pass filtered.
    The first sample after construction or reset() has no predecessor and reports 0.0 velocity
    (the filter, if any, also starts from 0).
    """

    def __init__(self, params: EncoderParams, ts: float, seed: int | None = None) -> None:
        _finite_positive("ts", ts)
        self.params = params
        self.ts = float(ts)
        self.seed = seed
        self.motor_resolution = 2.0 * math.pi / params.motor_counts_per_rev
        self.link_resolution = 2.0 * math.pi / params.link_counts_per_rev
        # Exact discretization of the first-order low-pass pole; 1.0 means no filter.
        fc = params.velocity_filter_hz
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * fc * ts) if fc > 0.0 else 1.0
        self.reset()

    def reset(self) -> None:
        """Forget the previous sample and restart the noise stream from the seed."""
        self._rng = np.random.default_rng(self.seed)
        self._prev: tuple[int, int] | None = None
        self._vel = (0.0, 0.0)

    def sample(self, state: Sequence[float] | np.ndarray) -> EncoderSample:
        """Read both encoders once (one noise draw): call once per sample period."""
        theta, q = float(state[0]), float(state[2])
        sigma = self.params.noise_counts
        cm_true = theta / self.motor_resolution
        cl_true = q / self.link_resolution
        if sigma > 0.0:
            nm, nl = self._rng.normal(0.0, sigma, 2).tolist()
            cm_true += nm
            cl_true += nl
        cm = round(cm_true) + self.params.motor_zero_counts
        cl = round(cl_true) + self.params.link_zero_counts
        if self.params.velocity_source is VelocitySource.TRACKING:
            nv = self.params.velocity_noise
            dm, dl = self._rng.normal(0.0, nv, 2).tolist() if nv > 0.0 else (0.0, 0.0)
            raw_m, raw_l = float(state[1]) + dm, float(state[3]) + dl
        elif self._prev is None:
            raw_m = raw_l = 0.0
        else:
            # Difference the integer counts: exact, so the estimate is a multiple of res/ts.
            raw_m = (cm - self._prev[0]) * self.motor_resolution / self.ts
            raw_l = (cl - self._prev[1]) * self.link_resolution / self.ts
        a = self._alpha
        if a < 1.0:
            vm = self._vel[0] + a * (raw_m - self._vel[0])
            vl = self._vel[1] + a * (raw_l - self._vel[1])
        else:
            vm, vl = raw_m, raw_l
        self._prev = (cm, cl)
        self._vel = (vm, vl)
        return EncoderSample(cm, cl, cm * self.motor_resolution, vm, cl * self.link_resolution, vl)

    def measure(self, state: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
        """(theta, theta_dot, q, q_dot) as the drive reports them; takes one sample()."""
        return self.sample(state).as_tuple()
