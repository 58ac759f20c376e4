"""A reference in the gains' rate-limited class, for the tests that confirm a certificate in simulation."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.gains.bounds import finite


@dataclass(frozen=True)
class RateLimitedPath:
    """A reference in the rate-limited class: heading θ0 → θ1 with |θ̇_d| ≤ a_plan, |θ̈_d| ≤ alpha_plan.

    Duck-compatible with services.common.paths.PiecewisePath (`sample(t)`, `duration`,
    `name`), so services.sim.batch.simulate and services.reference.core.ReferenceSource can
    run it. The reference holds for t_hold (s); then the heading follows a trapezoidal (for short moves triangular) rate
    profile while, if v > 0, the position moves from `start` along the fixed direction
    `travel` (rad; the robot is holonomic) with the speed ramping 0 → v (m/s) → 0 at acc
    (m/s²), so |ẍ_d|, |ÿ_d| ≤ acc; both end at rest by `t_move` and the pose then holds for
    t_settle (s). Every switching time lies on a grid of grid_s (s), so a 2nd-order
    extrapolation from samples on that grid (the controller's `reference_at`) is exact;
    to keep that the rate and accelerations used (`rate`, `accel`, `lin_accel`) are at most
    the bounds. After `duration` the final pose is held ("arrived").
    """

    theta0: float
    theta1: float
    a_plan: float
    alpha_plan: float
    t_hold: float = 0.5
    t_settle: float = 1.0
    start: tuple[float, float] = (0.0, 0.0)
    travel: float = 0.0
    v: float = 0.0
    acc: float = 0.5
    grid_s: float = 0.005
    name: str = "rate-limited"
    _profile: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for nm in ("theta0", "theta1", "travel"):
            finite(nm, getattr(self, nm))
        for nm in ("a_plan", "alpha_plan", "grid_s", "acc"):
            finite(nm, getattr(self, nm), 0.0, strict=True)
        for nm in ("t_hold", "t_settle", "v"):
            finite(nm, getattr(self, nm), 0.0)
        g = self.grid_s

        def up(t: float) -> float:
            return math.ceil(t / g - 1e-9) * g

        dist = abs(self.theta1 - self.theta0)
        t0 = up(self.t_hold)
        if dist == 0.0:
            ta = tc = rate = accel = 0.0
        elif dist >= self.a_plan**2 / self.alpha_plan:
            ta = up(self.a_plan / self.alpha_plan)
            tc = up(dist / self.a_plan - ta)
            rate = dist / (ta + tc)
            accel = rate / ta
        else:
            ta, tc = up(math.sqrt(dist / self.alpha_plan)), 0.0
            accel = dist / (ta * ta)
            rate = accel * ta
        tv = up(self.v / self.acc) if self.v > 0 else 0.0
        lin = self.v / tv if tv > 0 else 0.0
        t_move = max(2 * ta + tc, 2 * tv)
        object.__setattr__(self, "_profile", (t0, ta, tc, rate, accel, tv, lin, t_move))

    @property
    def rate(self) -> float:
        """Peak |θ̇_d| used (rad/s), ≤ a_plan."""
        return self._profile[3]

    @property
    def accel(self) -> float:
        """|θ̈_d| used (rad/s²), ≤ alpha_plan."""
        return self._profile[4]

    @property
    def lin_accel(self) -> float:
        """Speed change rate used (m/s²), ≤ acc."""
        return self._profile[6]

    @property
    def t_move(self) -> float:
        """Path time (s) by which heading and position are at rest."""
        return self._profile[0] + self._profile[7]

    @property
    def duration(self) -> float:
        return self.t_move + self.t_settle

    def _heading(self, u: float) -> tuple[float, float, float]:
        _, ta, tc, rate, accel = self._profile[:5]
        if u <= 0 or ta == 0:  # ta == 0 only for θ1 == θ0
            return 0.0, 0.0, 0.0
        if u < ta:
            return 0.5 * accel * u * u, accel * u, accel
        if u < ta + tc:
            return 0.5 * accel * ta * ta + rate * (u - ta), rate, 0.0
        if u < 2 * ta + tc:
            v = u - ta - tc
            return 0.5 * accel * ta * ta + rate * tc + rate * v - 0.5 * accel * v * v, rate - accel * v, -accel
        return accel * ta * ta + rate * tc, 0.0, 0.0

    def _position(self, u: float) -> tuple[float, float, float]:
        tv, lin, T = self._profile[5], self._profile[6], self._profile[7]
        if tv == 0 or u <= 0:
            return 0.0, 0.0, 0.0
        if u < tv:
            return 0.5 * lin * u * u, lin * u, lin
        if u < T - tv:
            return 0.5 * lin * tv * tv + self.v * (u - tv), self.v, 0.0
        total = self.v * (T - tv)
        if u < T:
            r = T - u
            return total - 0.5 * lin * r * r, lin * r, -lin
        return total, 0.0, 0.0

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(X_d, Ẋ_d, Ẍ_d, mode) at path time t (s), like PiecewisePath.sample."""
        mode = "hold" if t < 0 else ("arrived" if t >= self.duration else "track")
        u = min(t, self.duration) - self._profile[0]
        h, w, al = self._heading(u)
        sgn = math.copysign(1.0, self.theta1 - self.theta0)
        s, sd, sdd = self._position(u)
        c, sn = math.cos(self.travel), math.sin(self.travel)
        Xd = np.array([self.start[0] + c * s, self.start[1] + sn * s, self.theta0 + sgn * h])
        return Xd, np.array([c * sd, sn * sd, sgn * w]), np.array([c * sdd, sn * sdd, sgn * al]), mode
