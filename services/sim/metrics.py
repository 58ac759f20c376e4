"""Run metrics shared by the distributed run summary, `cushion report` and the in-process batch sim.

Pure accumulator (no I/O): feed it plant-state samples, and either the reference value
at each sample (`add`) or the reference samples as they arrive (`add_reference` +
`add_state`, evaluated with the controller's own `reference_at`, so the summary sees the
reference the controller tracked). `result()` gives plain floats/ints/None (JSON-ready).
`metrics_from` evaluates a whole recording (plant states and references by stamp) at once.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from services.common.limits import A_SAFE, REST_SPEED
from services.common.reference import RefSample, reference_at, wrap_angle

if TYPE_CHECKING:
    from schemas import PlantState, Reference, SimTruth


def _max_abs(u) -> float:
    """float(np.max(np.abs(u))) on Python floats: max is exact, so the same value; NaN wins, as in numpy."""
    a = u.tolist() if isinstance(u, np.ndarray) and u.ndim == 1 else [float(v) for v in np.ravel(u)]
    if len(a) == 3:  # the wheel forces: the per-tick case
        f0, f1, f2 = abs(a[0]), abs(a[1]), abs(a[2])
        f = max(f0, f1, f2)
        return math.nan if math.isnan(f0 + f1 + f2) else f  # a NaN makes the sum NaN (no inf − inf here)
    a = [abs(v) for v in a]
    f = max(a)
    return math.nan if math.isnan(sum(a)) else f


class RunMetrics:
    """Accumulates |θ̇| peaks and violations of |θ̇| ≤ a (a in rad/s), tracking RMSE,
    wheel-force peak, saturation and command-staleness counts."""

    def __init__(self, a: float = A_SAFE) -> None:
        if not (math.isfinite(a) and a > 0):
            raise ValueError(f"safe angular velocity a must be finite and > 0 rad/s, got {a!r}.")
        self.a = float(a)
        self.samples = 0
        self.max_abs_theta_dot = 0.0
        self.t_max_abs_theta_dot: float | None = None
        self.theta_dot_violations = 0
        self._sq = [0.0, 0.0, 0.0]
        self._n_err = 0
        self._final_error: float | None = None
        self.max_abs_wheel_force = 0.0
        self.t_max_abs_wheel_force: float | None = None
        self.saturated_steps = 0
        self.stale_steps = 0
        self.first_stale_t_s: float | None = None
        self._ref: RefSample | None = None
        self.t_first: float | None = None
        self.t_last: float | None = None

    def add_reference(self, ref: RefSample) -> None:
        """Remember the newest reference sample (older stamps are ignored)."""
        if self._ref is None or ref.stamp_ns >= self._ref.stamp_ns:
            self._ref = ref

    def add_state(
        self,
        t_s: float,
        X,
        Xdot,
        saturated: bool = False,
        cmd_stale: bool = False,
        u=None,
    ) -> None:
        """A plant-state sample at t_s (s); errors use the newest reference, if any."""
        Xd = None
        if self._ref is not None:
            Xd, _, _ = reference_at(self._ref, int(round(t_s * 1e9)))
        self.add(t_s, X, Xdot, Xd, saturated=saturated, cmd_stale=cmd_stale, u=u)

    def add(
        self,
        t_s: float,
        X,
        Xdot,
        Xd=None,
        saturated: bool = False,
        cmd_stale: bool = False,
        u=None,
    ) -> None:
        """A sample: state X, Ẋ, reference value Xd (None = no reference yet), the wheel
        forces u (N) applied from this sample on (optional), flags."""
        t_s = float(t_s)
        self.samples += 1
        if self.t_first is None:
            self.t_first = t_s
        self.t_last = t_s
        w = abs(float(Xdot[2]))
        if self.t_max_abs_theta_dot is None or w > self.max_abs_theta_dot:
            self.max_abs_theta_dot, self.t_max_abs_theta_dot = w, t_s
        if w > self.a:
            self.theta_dot_violations += 1
        if Xd is not None:
            ex = float(X[0]) - float(Xd[0])
            ey = float(X[1]) - float(Xd[1])
            eth = wrap_angle(float(X[2]) - float(Xd[2]))
            self._sq[0] += ex * ex
            self._sq[1] += ey * ey
            self._sq[2] += eth * eth
            self._n_err += 1
            self._final_error = math.hypot(ex, ey)
        if u is not None:
            f = _max_abs(u)
            if self.t_max_abs_wheel_force is None or f > self.max_abs_wheel_force:
                self.max_abs_wheel_force, self.t_max_abs_wheel_force = f, t_s
        if saturated:
            self.saturated_steps += 1
        if cmd_stale:
            self.stale_steps += 1
            if self.first_stale_t_s is None:
                self.first_stale_t_s = t_s

    def result(self) -> dict:
        """Plain, unrounded, JSON-serialisable summary."""
        n = self._n_err
        axes = ("x", "y", "theta")
        rmse = {k: (math.sqrt(s / n) if n else None) for k, s in zip(axes, self._sq, strict=True)}
        return {
            "a": self.a,
            "samples": self.samples,
            "t_first_s": self.t_first,
            "t_last_s": self.t_last,
            "max_abs_theta_dot": self.max_abs_theta_dot,
            "t_max_abs_theta_dot_s": self.t_max_abs_theta_dot,
            "theta_dot_violations": self.theta_dot_violations,
            "rmse": rmse,
            "error_samples": n,
            "final_error_m": self._final_error,
            "max_abs_wheel_force": self.max_abs_wheel_force,
            "t_max_abs_wheel_force_s": self.t_max_abs_wheel_force,
            "saturated_steps": self.saturated_steps,
            "stale_steps": self.stale_steps,
            "first_stale_t_s": self.first_stale_t_s,
        }


class WorldMetrics:
    """Navigation metrics of a world run, on top of RunMetrics: arrival, path, collisions, clearance, θ̇_d.

    Feed `add_state(t_s, X, Xdot, clearance, collision)` per plant state and
    `add_reference(theta_d_dot, mode)` per reference; `result()` merges with
    the RunMetrics result given. A collision event is a maximal run of ticks
    in collision. Arrival: the first state within `goal_tolerance` of the goal,
    moving slower than `rest_speed`, after the planner said "arrived".
    """

    def __init__(self, goal: tuple[float, float], goal_tolerance: float, rest_speed: float = 0.05):
        self.goal, self.tol, self.rest = (float(goal[0]), float(goal[1])), float(goal_tolerance), float(rest_speed)
        self.path_length_m = 0.0
        self.collision_ticks = 0
        self.collision_events = 0
        self.min_clearance_m: float | None = None
        self.max_abs_theta_d_dot = 0.0
        self.planner_arrived = False
        self.arrival_t_s: float | None = None
        self._last_xy: tuple[float, float] | None = None
        self._in_collision = False
        self.final_goal_distance_m: float | None = None

    def add_reference(self, theta_d_dot: float, mode: str) -> None:
        self.max_abs_theta_d_dot = max(self.max_abs_theta_d_dot, abs(float(theta_d_dot)))
        if mode == "arrived":
            self.planner_arrived = True

    def add_state(self, t_s: float, X, Xdot, clearance: float | None = None, collision: bool = False) -> bool:
        """Add one state; True once the robot has arrived (the run may end here). clearance and collision: the
        truth at this state where the caller knows it (in-process runs); a distributed run feeds `add_truth`."""
        x, y = float(X[0]), float(X[1])
        if self._last_xy is not None:
            self.path_length_m += math.hypot(x - self._last_xy[0], y - self._last_xy[1])
        self._last_xy = (x, y)
        self.add_truth(clearance, collision)
        d = math.hypot(x - self.goal[0], y - self.goal[1])
        self.final_goal_distance_m = d
        if (self.arrival_t_s is None and self.planner_arrived and d <= self.tol
                and math.hypot(float(Xdot[0]), float(Xdot[1])) < self.rest):
            self.arrival_t_s = float(t_s)
        return self.arrival_t_s is not None

    def add_truth(self, clearance: float | None, collision: bool) -> None:
        """Add one truth sample (`sim/truth`: footprint clearance in m, collision); collision ticks count these."""
        if clearance is not None:
            c = float(clearance)
            self.min_clearance_m = c if self.min_clearance_m is None else min(self.min_clearance_m, c)
        if collision:
            self.collision_ticks += 1
            if not self._in_collision:
                self.collision_events += 1
        self._in_collision = bool(collision)

    def result(self) -> dict:
        return {
            "reached_goal": self.arrival_t_s is not None and self.collision_ticks == 0,
            "arrived": self.arrival_t_s is not None,
            "arrival_t_s": self.arrival_t_s,
            "final_goal_distance_m": self.final_goal_distance_m,
            "path_length_m": self.path_length_m,
            "collision_ticks": self.collision_ticks,
            "collisions": self.collision_events,
            "min_clearance_m": self.min_clearance_m,
            "max_abs_theta_d_dot": self.max_abs_theta_d_dot,
        }


def metrics_from(states: Mapping[int, PlantState], refs: Mapping[int, Reference], a: float,
                 scenario=None, truths: Mapping[int, SimTruth] | None = None) -> tuple[dict, dict | None]:
    """Tracking (and, for a world `scenario`, navigation) metrics from recorded plant states and references,
    each keyed by its stamp (ns); a in rad/s. The run summary and `cushion report` both use it.

    Order-independent: each state is paired with the newest reference stamped at or before
    it, as the controller paired them. A world run is cut at the first arrival, so how long
    the twin ran on before the supervisor stopped it does not change the result.
    Collisions and clearance come from `truths` (`sim/truth` by stamp, up to the arrival): the
    plant's states carry only what the hardware knows (with `truths` None, recordings made before
    the split: the deprecated PlantState fields). Without truth samples (the real robot) the
    navigation's `collisions_observed` is False, its clearance None and its collision counts 0.
    """
    m = RunMetrics(a)
    w = WorldMetrics(scenario.goal, scenario.goal_tolerance, REST_SPEED) if scenario is not None else None
    ref_stamps = sorted(refs)
    t0 = min(states) if states else 0  # wall-clock stamps are epoch ns
    j, r = 0, None
    for t in sorted(states):
        s = states[t]
        while j < len(ref_stamps) and ref_stamps[j] <= t:
            r = refs[ref_stamps[j]]
            if w is not None:
                w.add_reference(r.Xd_dot[2], r.mode)
            j += 1
        Xd = None
        if r is not None:
            Xd, _, _ = reference_at(RefSample(r.stamp_ns, np.array(r.Xd), np.array(r.Xd_dot),
                                              np.array(r.Xd_ddot), r.next_ns, r.mode), t)
        m.add((t - t0) / 1e9, np.array(s.X), np.array(s.Xdot), Xd, saturated=s.saturated, cmd_stale=s.cmd_stale,
              u=np.array(s.u_applied))
        old = truths is None  # a recording from before the split: the truth rode on the state
        if w is not None and w.add_state((t - t0) / 1e9, s.X, s.Xdot, s.clearance if old else None,
                                         s.collision if old else False):
            arrived_ns = t
            break
    else:
        arrived_ns = None
    if w is None:
        return m.result(), None
    for t in sorted(truths or ()):
        if arrived_ns is not None and t > arrived_ns:
            break
        w.add_truth(truths[t].clearance, truths[t].collision)
    nav = w.result()
    nav["collisions_observed"] = bool(truths) if truths is not None else any(s.clearance is not None
                                                                             for s in states.values())
    return m.result(), nav
