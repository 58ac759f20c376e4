"""The paper's fixed reference paths (eqs. 11–13, 28) as piecewise-linear paths.

The robot is holonomic, and the paper uses one angle θ_i both as the direction of travel
and as the heading θ_d the robot must face: X_d advances at speed v along θ_i while
θ_d = θ_i. θ_d is piecewise constant, so at each corner it STEPS (θ̇_d = 0 between
corners; the step is instantaneous and deliberately not smoothed: that is the situation
the paper's gains face). Units: m, rad, s.

Printed errata in eq. (13), read here as the evident intent: y_d on the 2nd segment has
v(t − t2) where v(t − t1) is meant, and the sums write v·t1 + v·t2 + … with t_i meaning
segment durations (eq. 28 does it with durations 24, 11, 10 s).

The reference source publishes these paths; the twin's scenario catalogue and the simulators
start a run on them.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class PiecewisePath:
    """Straight segments at constant speed v (m/s) with headings θ_i (rad) for durations (s)."""

    start: tuple[float, float]
    headings: tuple[float, ...]
    durations: tuple[float, ...]
    v: float
    name: str = ""

    def __post_init__(self) -> None:
        if len(self.start) != 2 or not all(math.isfinite(float(c)) for c in self.start):
            raise ValueError(f"path start must be 2 finite coordinates (m), got {self.start!r}.")
        if len(self.headings) == 0 or len(self.headings) != len(self.durations):
            raise ValueError(
                f"path needs as many headings as durations (≥ 1), got {len(self.headings)} and "
                f"{len(self.durations)}."
            )
        if not all(math.isfinite(float(h)) for h in self.headings):
            raise ValueError(f"path headings must be finite (rad), got {self.headings!r}.")
        if not all(math.isfinite(float(d)) and float(d) > 0 for d in self.durations):
            raise ValueError(f"path segment durations must be finite and > 0 s, got {self.durations!r}.")
        if not (math.isfinite(float(self.v)) and float(self.v) >= 0):
            raise ValueError(f"path speed v must be finite and >= 0 m/s, got {self.v!r}.")

    @cached_property
    def _t_starts(self) -> list[float]:
        t, out = 0.0, []
        for d in self.durations:
            out.append(t)
            t += float(d)
        return out

    @cached_property
    def _p_starts(self) -> list[tuple[float, float]]:
        x, y = float(self.start[0]), float(self.start[1])
        out = []
        for h, d in zip(self.headings, self.durations, strict=True):
            out.append((x, y))
            x += math.cos(h) * self.v * d
            y += math.sin(h) * self.v * d
        out.append((x, y))
        return out

    @property
    def duration(self) -> float:
        """Total time (s) until the reference arrives at its end pose."""
        return math.fsum(float(d) for d in self.durations)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(X_d, Ẋ_d, Ẍ_d, mode) at path time t (s).

        Positions are continuous (piecewise linear); Ẋ_d steps at corners and θ_d steps
        with θ̇_d = 0; Ẍ_d = 0 everywhere because the impulses at corners are not
        representable. Segment i covers t_i ≤ t < t_{i+1}. For t ≥ duration the final pose
        is held with zero velocity, mode "arrived"; before t = 0 the start pose is held,
        mode "hold".
        """
        zero = np.zeros(3)
        if t < 0:
            x, y = self._p_starts[0]
            return np.array([x, y, float(self.headings[0])]), zero, zero.copy(), "hold"
        if t >= self.duration:
            x, y = self._p_starts[-1]
            return np.array([x, y, float(self.headings[-1])]), zero, zero.copy(), "arrived"
        i = bisect.bisect_right(self._t_starts, t) - 1
        h = float(self.headings[i])
        x0, y0 = self._p_starts[i]
        s = t - self._t_starts[i]
        c, sn = math.cos(h), math.sin(h)
        Xd = np.array([x0 + c * self.v * s, y0 + sn * self.v * s, h])
        return Xd, np.array([c * self.v, sn * self.v, 0.0]), zero, "track"


def eq28(v: float = 0.5) -> PiecewisePath:
    """Experiment path of eq. (28): 65 s from (0, 0); headings π/4, 0.921, 0.701, 0.806 rad
    for 24, 11, 10, 20 s; v = 0.5 m/s (Sec. III-D)."""
    return PiecewisePath(
        start=(0.0, 0.0),
        headings=(math.pi / 4, 0.921, 0.701, 0.806),
        durations=(24.0, 11.0, 10.0, 20.0),
        v=v,
        name="eq28",
    )


def eq28_room(v: float = 0.1) -> PiecewisePath:
    """Eq. (28) scaled to fit the roof camera's 8 × 6 m room: the same headings and durations at
    v = 0.1 m/s, from (1.0, 0.8) m, so it spans x 1.0–5.5 m, y 0.8–5.5 m. At the paper's 0.5 m/s
    eq. (28) covers 22.6 × 23.3 m, which no single roof camera over a room sees (the marker would
    be ~6 px wide); the θ steps at the corners, which set |θ̇|, are unchanged."""
    return replace(eq28(v), start=(1.0, 0.8), name="eq28-room")


def eq13_step(v: float = 0.5) -> PiecewisePath:
    """First corner of eq. (13): heading π/4, then 0.136 rad (a 0.649 rad step).

    The paper gives neither t1 nor t2; we take 10 s + 10 s: long enough for the slow
    θ mode of the safe gains (≈ 0.48 1/s) to settle before and after the step.
    """
    return PiecewisePath(
        start=(0.0, 0.0), headings=(math.pi / 4, 0.136), durations=(10.0, 10.0), v=v, name="eq13-step"
    )


@dataclass(frozen=True)
class ShuttlePath:
    """Back and forth along one line at heading θ (rad), smoothly: s(t) = A (1 − cos ωt) for `periods` periods.

    A (m), ω (rad/s): speed up to A ω, acceleration up to A ω² (the defaults: 0.5 m/s, 1 m/s²); the heading is
    constant (θ̇_d = 0). Not in the paper: a path whose acceleration never stays zero for long, so the robot's
    mass is observable from its motion (the shadow twin learns the load from it; on eq. (28)'s straight
    stretches at constant speed the force is zero and the mass is not observable). Starts and ends at rest.
    """

    start: tuple[float, float] = (0.0, 0.0)
    heading: float = math.pi / 4
    A: float = 0.25
    omega: float = 2.0
    periods: int = 3
    name: str = "shuttle"

    @property
    def duration(self) -> float:
        return self.periods * 2.0 * math.pi / self.omega

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(X_d, Ẋ_d, Ẍ_d, mode) at path time t (s), as PiecewisePath.sample."""
        c, sn = math.cos(self.heading), math.sin(self.heading)
        zero = np.zeros(3)
        if t < 0 or t >= self.duration:
            Xd = np.array([self.start[0], self.start[1], self.heading])
            return Xd, zero, zero.copy(), "hold" if t < 0 else "arrived"
        w = self.omega
        pos, vel, acc = self.A * (1.0 - math.cos(w * t)), self.A * w * math.sin(w * t), self.A * w * w * math.cos(w * t)
        return (np.array([self.start[0] + c * pos, self.start[1] + sn * pos, self.heading]),
                np.array([c * vel, sn * vel, 0.0]), np.array([c * acc, sn * acc, 0.0]), "track")


def shuttle() -> ShuttlePath:
    """The shuttle path (ShuttlePath's defaults): 0.25 m out and back along π/4, three times in 9.4 s."""
    return ShuttlePath()


PATHS = {"eq28": eq28, "eq13-step": eq13_step, "eq28-room": eq28_room, "shuttle": shuttle}


def get_path(name: str) -> PiecewisePath | ShuttlePath:
    """Path by name from PATHS; ValueError naming the known ones otherwise."""
    try:
        return PATHS[name]()
    except KeyError:
        raise ValueError(f"unknown path {name!r}; known: {', '.join(sorted(PATHS))}.") from None


def initial_state(path: PiecewisePath | ShuttlePath) -> tuple[np.ndarray, np.ndarray]:
    """(X(0), Ẋ(0)): the robot starts ON the path, X(0) = X_d(0), Ẋ(0) = Ẋ_d(0).

    This is the V(0) = 0, θ̇(0) = 0 of docs/mathematics.md. It only matters for x, y: the θ axis starts
    at θ_d(0) with θ̇ = 0 either way, and the axes are decoupled (B is inverted exactly),
    so max |θ̇| is the same when starting at rest; starting at rest would instead add a
    0.5 m/s velocity error at t = 0 that dominates the x/y RMSE and peak wheel force.
    """
    Xd, Xd_dot, _, _ = path.sample(0.0)
    return Xd.copy(), Xd_dot.copy()
