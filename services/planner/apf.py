"""Artificial potential field (APF) planner: the paper's Fig. 13 baseline, behind the fuzzy core's interface.

Pure core: ``step(state, t_s, pose, ranges, goal, params) -> (state, RefOut)``
(see `services.planner.types`). Units: m, rad, s.

Method (Khatib's potential field on three sonar rays)
-----------------------------------------------------
- Attraction to the goal g from the robot position p: parabolic near the goal
  and conic beyond ``d_att``: F_att = k_att (g − p) within d_att, else
  k_att d_att (g − p)/|g − p| (continuous, magnitude ≤ k_att d_att).
- Repulsion: every sector reading d < min(max_range, rho0) is taken as an
  obstacle point on that sonar's axis, at (r + d) from the robot's centre.
  Each pushes the robot straight away from it with
  F_rep = k_rep (1/ρ − 1/rho0) / ρ², ρ = max(d, rho_min) the surface distance.
- The sum F gives the wanted heading θ_F = atan2(F) and, through |F|, the
  wanted speed: v* = v_max · min(1, |F| / (k_att d_att)), reduced by
  cos(θ_F − θ_d) (no driving while facing away; turning happens nearly in
  place, which the holonomic robot can do), by a front-distance ramp
  (0 at ``d_stop``, full at ``d_slow``) and by a braking profile that comes
  to rest at the goal.

Fairness with the fuzzy planner: the same limits shape the reference —
|θ̇_d| ≤ a_plan, |θ̈_d| ≤ alpha_plan, |v| ≤ v_max, |v̇| ≤ accel — and the
reference X_d advances at v along θ_d (eq. 11–12, docs/mathematics.md), so it is
continuous in position and heading with bounded derivatives.

Known failure modes, kept on purpose (this is the baseline, not a product)
---------------------------------------------------------------------------
- Local minima: where attraction and repulsion cancel (an obstacle or a wall
  square between robot and goal, a U-shaped trap, a concave corner) |F| → 0,
  the robot slows to a stop short of the goal and stays there.
- Goals near obstacles are unreachable (GNRON): the repulsion of an obstacle
  beside the goal outweighs the vanishing parabolic attraction.
- Oscillation in narrow passages and in front of obstacles, as the two side
  sonars take turns pushing; with the heading rate limit this shows up as
  weaving and stalling rather than as fast θ̇_d.
- Three readings give three points, placed on the sonar axes: obstacles in
  the gaps between the cones, and beside the robot beyond the ±45° cones,
  exert no force, so side contacts in clutter happen.

Modes: "track" while planning; "arrived" once the robot (its pose) is within
the goal's tolerance and the reference has come to rest (latched until the
goal changes); "stop" when `ranges` is None (stale): the reference brakes to
rest within the same limits; "hold" when `goal` is None: the same braking.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from services.common.limits import A_SAFE
from services.planner.types import GoalIn, Pose, RangesIn, RefOut

__all__ = ["ApfParams", "ApfParamsError", "ApfState", "force", "step"]



class ApfParamsError(ValueError):
    """APF parameters that cannot work (non-finite, non-positive, inconsistent)."""


@dataclass(frozen=True)
class ApfParams:
    """APF gains and the reference limits shared with the fuzzy planner.

    v_max : speed limit (m/s), ≤ 0.6 (Table I).
    a_plan : |θ̇_d| limit (rad/s), < a = π/6; default 0.8 a.
    alpha_plan : |θ̈_d| limit (rad/s²).
    accel : |v̇| limit (m/s²), also the arrival deceleration.
    robot_radius : footprint radius (m): sonar distances are from the surface.
    mount_angles : sonar axes (rad, left/front/right) relative to the heading.
    The field is dimensionless: k_att (1/m) scales the attraction, whose
    magnitude saturates at k_att · d_att beyond d_att (m, parabolic–conic switch);
    k_rep (m³) scales the repulsion, felt within rho0 (m) of an echo, with
    distances floored at rho_min (m).
    k_heading : heading loop gain (1/s): wanted θ̇_d = k_heading · heading error, limited.
    d_stop, d_slow : front-distance speed ramp (m): zero speed at d_stop, full at d_slow.
    dt_max : longest step integrated at once (s); a longer gap is treated as dt_max.
    """

    v_max: float = 0.5
    a_plan: float = 0.8 * A_SAFE
    alpha_plan: float = 1.0
    accel: float = 0.5
    robot_radius: float = 0.35
    mount_angles: tuple[float, float, float] = (math.pi / 4, 0.0, -math.pi / 4)
    k_att: float = 1.0
    d_att: float = 2.0
    k_rep: float = 0.4
    rho0: float = 1.0
    rho_min: float = 0.05
    k_heading: float = 1.5
    d_stop: float = 0.25
    d_slow: float = 1.0
    dt_max: float = 0.5

    def __post_init__(self):
        try:
            angles = tuple(float(a) for a in self.mount_angles)
        except (TypeError, ValueError):
            angles = ()
        if len(angles) != 3 or not all(math.isfinite(a) for a in angles):
            raise ApfParamsError(
                f"mount_angles must be three finite angles in rad, got {self.mount_angles!r}"
            )
        object.__setattr__(self, "mount_angles", angles)
        for f in fields(self):
            if f.name == "mount_angles":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ApfParamsError(f"APF parameter {f.name} must be a positive finite number, got {v!r}")
        if self.v_max > 0.6:
            raise ApfParamsError(f"APF v_max {self.v_max} m/s exceeds the robot's 0.6 m/s limit (Table I)")
        if self.a_plan >= A_SAFE:
            raise ApfParamsError(f"APF a_plan {self.a_plan} rad/s must stay below a = π/6 rad/s")
        if self.d_slow <= self.d_stop:
            raise ApfParamsError(f"APF d_slow ({self.d_slow} m) must exceed d_stop ({self.d_stop} m)")

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any]) -> ApfParams:
        """Parameters from a config mapping; unknown keys are rejected."""
        known = {f.name for f in fields(cls)}
        for k in m:
            if k not in known:
                raise ApfParamsError(f"unknown APF parameter '{k}' (known: {', '.join(sorted(known))})")
        return cls(**m)


@dataclass(frozen=True)
class ApfState:
    """Reference state: X_d = (x, y, theta) (m, m, rad), speed v (m/s) along theta, omega = θ̇_d (rad/s).

    ``ApfState()`` (initialized False) or None starts the reference at rest on the first pose.
    v_dot (m/s²), omega_dot (rad/s²): the accelerations of the last step.
    t : clock of the last step (s); arrived : latched for the goal `goal_xy`.
    force_heading, force_norm : the last field direction (rad) and magnitude, for diagnostics.
    """

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    v_dot: float = 0.0
    omega_dot: float = 0.0
    t: float = 0.0
    arrived: bool = False
    goal_xy: tuple[float, float] | None = None
    force_heading: float = 0.0
    force_norm: float = 0.0
    initialized: bool = False

    @classmethod
    def at(cls, pose: Pose, t_s: float) -> ApfState:
        """A reference at rest at `pose` at time `t_s`."""
        x, y, th = (float(c) for c in pose)
        return cls(x, y, th, t=float(t_s), force_heading=th, initialized=True)


def _wrap(a: float) -> float:
    """Angle wrapped to (−π, π]."""
    w = math.remainder(a, 2 * math.pi)
    return math.pi if w == -math.pi else w


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _finite(name: str, values, sizes: tuple[int, ...]) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"APF {name} must be a sequence of numbers, got {values!r}") from None
    if len(out) not in sizes or not all(math.isfinite(v) for v in out):
        raise ValueError(f"APF {name} must be {' or '.join(map(str, sizes))} finite numbers, got {values!r}")
    return out


def force(pose: Pose, ranges: RangesIn, goal: GoalIn, p: ApfParams) -> tuple[float, float]:
    """Total potential-field force (dimensionless 2-vector, world frame) at `pose`."""
    x, y, th = pose
    ex, ey = goal.x - x, goal.y - y
    dist = math.hypot(ex, ey)
    scale = p.k_att if dist <= p.d_att else p.k_att * p.d_att / dist
    fx, fy = scale * ex, scale * ey
    for d, a in zip((ranges.d_left, ranges.d_front, ranges.d_right), p.mount_angles, strict=True):
        if d >= ranges.max_range or d >= p.rho0:
            continue
        rho = max(d, p.rho_min)
        mag = p.k_rep * (1.0 / rho - 1.0 / p.rho0) / rho**2
        # Away from the echo point, i.e. against the sonar's axis.
        fx -= mag * math.cos(th + a)
        fy -= mag * math.sin(th + a)
    return fx, fy


def _ref(s: ApfState, mode: str) -> RefOut:
    c, sn = math.cos(s.theta), math.sin(s.theta)
    ax = s.v_dot * c - s.v * s.omega * sn
    ay = s.v_dot * sn + s.v * s.omega * c
    return RefOut(
        Xd=(s.x, s.y, s.theta),
        Xd_dot=(s.v * c, s.v * sn, s.omega),
        Xd_ddot=(ax, ay, s.omega_dot),
        mode=mode,
        theta_d_dot=s.omega,
        speed=s.v,
    )


def _advance(s: ApfState, dt: float, v_target: float, omega_target: float, p: ApfParams) -> ApfState:
    """Move the reference by dt under the rate, acceleration and speed limits."""
    omega_target = _clip(omega_target, -p.a_plan, p.a_plan)
    omega = s.omega + _clip(omega_target - s.omega, -p.alpha_plan * dt, p.alpha_plan * dt)
    omega = _clip(omega, -p.a_plan, p.a_plan)
    v_target = _clip(v_target, 0.0, p.v_max)
    v = s.v + _clip(v_target - s.v, -p.accel * dt, p.accel * dt)
    v = _clip(v, 0.0, p.v_max)
    theta = s.theta + 0.5 * (s.omega + omega) * dt
    v_mid, th_mid = 0.5 * (s.v + v), 0.5 * (s.theta + theta)
    return replace(
        s,
        x=s.x + v_mid * math.cos(th_mid) * dt,
        y=s.y + v_mid * math.sin(th_mid) * dt,
        theta=theta,
        v=v,
        omega=omega,
        v_dot=(v - s.v) / dt,
        omega_dot=(omega - s.omega) / dt,
    )


def _plan_ahead(s: ApfState, dt: float, v_target: float, omega_target: float, p: ApfParams) -> ApfState:
    """Report the accelerations planned for the NEXT interval, not those of the one just taken.

    The controller extrapolates Ẍ_d forward until the next sample; the last interval's θ̈_d,
    extrapolated past a turn rate already at its limit, would overshoot |θ̇_d| ≤ a_plan by
    α_plan·dt (it did: 0.42 became 0.58–0.61 rad/s at a 0.2 s period).
    """
    ahead = _advance(s, dt if dt > 0 else 0.05, v_target, omega_target, p)
    return replace(s, v_dot=ahead.v_dot, omega_dot=ahead.omega_dot)


def _omega_toward(err: float, p: ApfParams) -> float:
    """Wanted θ̇_d (rad/s) for a heading error (rad): proportional, capped, slow enough to stop on target."""
    mag = min(p.a_plan, p.k_heading * abs(err), math.sqrt(2.0 * p.alpha_plan * abs(err)))
    return math.copysign(mag, err)


def step(
    state: ApfState | None,
    t_s: float,
    pose: Pose,
    ranges: RangesIn | None,
    goal: GoalIn | None,
    params: ApfParams,
) -> tuple[ApfState, RefOut]:
    """One APF planning step at time `t_s` (s) from the measured `pose` (m, m, rad).

    `state` None (or ``ApfState()``) starts a reference at rest at `pose`.
    `ranges`: (D_L, D_F, D_R[, max_range]) in m, a `RangesIn`, or None (stale:
    brake to a "stop"); `goal`: (x, y[, tolerance]) in m, a `GoalIn`, or None
    (brake to a "hold"). Raises ValueError on non-finite inputs or when time
    runs backwards.
    """
    (t_s,) = _finite("time", (t_s,), (1,))
    pose = _finite("pose", pose, (3,))  # type: ignore[assignment]
    if ranges is not None:
        ranges = RangesIn(*_finite("ranges", ranges, (3, 4)))
        if min(ranges) < 0:
            raise ValueError(f"APF ranges must be >= 0 m, got {tuple(ranges)!r}")
    if goal is not None:
        goal = GoalIn(*_finite("goal", goal, (2, 3)))
        if not goal.tolerance > 0:
            raise ValueError(f"APF goal tolerance must be > 0 m, got {goal.tolerance!r}")
    if state is None or not state.initialized:
        state = ApfState.at(pose, t_s)
    dt = float(t_s) - state.t
    if dt < 0:
        raise ValueError(f"APF step time {t_s} s is before the previous step at {state.t} s")
    dt = min(dt, params.dt_max)

    if goal is None or ranges is None:
        mode = "hold" if goal is None else "stop"
        if dt > 0:
            state = replace(_advance(state, dt, 0.0, 0.0, params), t=float(t_s))
        state = _plan_ahead(state, dt, 0.0, 0.0, params)
        return state, _ref(state, mode)

    goal_xy = (float(goal.x), float(goal.y))
    if state.goal_xy != goal_xy:
        state = replace(state, goal_xy=goal_xy, arrived=False)

    x, y, _ = pose
    at_goal = math.hypot(goal.x - x, goal.y - y) <= goal.tolerance
    if state.arrived:
        # Latched: hold the reference at rest where it stopped.
        if dt > 0:
            state = replace(_advance(state, dt, 0.0, 0.0, params), t=float(t_s))
        state = _plan_ahead(state, dt, 0.0, 0.0, params)
        return state, _ref(state, "arrived")

    fx, fy = force(pose, ranges, goal, params)
    f_norm = math.hypot(fx, fy)
    th_f = math.atan2(fy, fx) if f_norm > 0 else state.theta
    err = _wrap(th_f - state.theta)

    v_target = params.v_max * min(1.0, f_norm / (params.k_att * params.d_att))
    v_target *= max(0.0, math.cos(err))
    v_target *= _clip((ranges.d_front - params.d_stop) / (params.d_slow - params.d_stop), 0.0, 1.0)
    # Brake so the reference comes to rest at the goal point.
    ref_dist = math.hypot(goal.x - state.x, goal.y - state.y)
    v_target = min(v_target, math.sqrt(2.0 * params.accel * ref_dist))
    omega_target = _omega_toward(err, params)
    if at_goal:
        v_target, omega_target = 0.0, 0.0

    if dt > 0:
        state = replace(_advance(state, dt, v_target, omega_target, params), t=float(t_s))
    state = replace(_plan_ahead(state, dt, v_target, omega_target, params), force_heading=th_f, force_norm=f_norm)
    if at_goal and state.v == 0.0 and abs(state.omega) < 1e-9:
        state = replace(state, arrived=True)
        return state, _ref(state, "arrived")
    return state, _ref(state, "track")
