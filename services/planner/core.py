"""Pure core of the fuzzy planner (paper Section III, eq. 10; docs/mathematics.md, docs/fuzzy.md).

One function, `step(state, t_s, pose, ranges, goal, params)`, turns the robot's pose, the
three ultrasonic distances and the goal into a reference X_d, Ẋ_d, Ẍ_d for the controller.
It is called at any rate (the node: at each ranges message or at the reference rate; the
batch simulator: every tick); the fuzzy decision itself runs once per planner period T.

What it does, and why:

- Heading (eq. 10, rate-limited). Every T the fuzzy system gives A_D [deg, positive = turn
  right] from D_L, D_F, D_R and A_F (the goal's bearing from the robot's forward direction,
  positive to the right), and the target heading becomes θ_target = θ_d − rad(A_D) (θ
  counter-clockwise). Applied literally, θ_d would jump by A_D each period (planned |θ̇_d| of
  several rad/s, docs/mathematics.md), so θ_d instead moves toward θ_target with |θ̇_d| ≤ a_plan and
  |θ̈_d| ≤ α_plan (a time-optimal second-order limiter). The next decision re-bases on the
  θ_d actually reached, as eq. (10) does, so a turn that is not finished is not stored up.

- Speed that keeps the curvature the fuzzy output asks for. A_D over one period at the
  nominal speed v asks for a turn of radius R = v·T / |rad(A_D)|. Driving at speed v' along
  radius R needs θ̇ = v'/R, so with |θ̇_d| ≤ a_plan the path keeps radius R only if
  v' ≤ a_plan·R = v · a_plan·T / |rad(A_D)|. Hence v_turn = v · min(1, a_plan·T / |rad(A_D)|).
  Without this the rate-limited robot swings wide (R ≥ v / a_plan ≈ 1.2 m at 0.5 m/s) and
  hits what it was turning away from (docs/fuzzy.md).

- Ties. The rule table turns left when it cannot tell which side is nearer (the paper's
  "left when the left obstacle is equidistant or further"; rules 23 and 36-40). The
  planner can tell, from the crisp D_L and D_R: when the right side is the farther (with
  hysteresis) and a side is really near (< tie_near_m), it evaluates the mirrored input
  (D_R, D_F, D_L, −A_F) and negates the result.
  The table is mirror-symmetric apart from those rules, so this changes only the ties, into
  "turn away from the nearer side" (docs/fuzzy.md).

- Front obstacle. The speed is capped by the braking curve v ≤ sqrt(2·b·(D_F − d_stop)), b
  the planning deceleration, so the reference comes to rest at D_F = d_stop from any speed
  within the bound; there the robot stops translating (RefOut.blocked) and may still turn in
  place at |θ̇_d| ≤ a_plan (the robot is holonomic), which is what the fuzzy rules for a near
  front obstacle ask for. Rules can balance out (A_D ≈ 0 with the front blocked), so while
  blocked the turn is at least escape_turn_deg per period, in one direction kept until the
  front is clear: the fuzzy one when decisive, else toward the farther side by the crisp
  distances, left on a tie (the paper's tie rule).

- What the rules see (`perceived_ranges`). The rules know distances, not geometry, so two
  facts are put into the distances before they reach them (measured in the closed loop,
  services/sim/worldsim.py, 300 random 8 × 6 m rooms: 195 → 299 goals, 21 → 0 rooms with a collision):
  an echo BEYOND the goal does not block it (in the sector the goal lies in, ±22.5°, a
  reading ≥ ρ + goal_gate_margin_m reads max_range_m; without this a goal near a wall is
  orbited forever, since the wall behind it is always "N"), and a SIDE echo inside the
  corridor the footprint sweeps going straight is an obstacle AHEAD (its lateral offset
  (r + D) sin 45° < r + corridor_margin_m: D_F becomes at most its distance along the path;
  without this the paper's rules 1-3 keep straight, TZ, with a side obstacle however near,
  and the footprint clips it).

- Arrival. v ≤ sqrt(2·b·ρ), ρ the distance from the robot to the goal, so the approach
  decelerates at most at b; within the goal's tolerance the reference brakes to rest, stops
  turning and holds (mode "arrived"), until a different goal arrives.

- Reference. Between calls the speed v and the turn rate θ̇_d change at the accelerations
  chosen at the previous call (bounded by accel_max and α_plan), X_d advances along θ_d, so
  X_d is continuous in position and heading and Ẋ_d, Ẍ_d are its derivatives:
  Ẋ_d = [v cos θ_d, v sin θ_d, θ̇_d], Ẍ_d = [v̇ cos θ_d − v θ̇_d sin θ_d, v̇ sin θ_d + v θ̇_d cos θ_d, θ̈_d].
  θ_d is not wrapped (a wrap would be a jump); the controller wraps its error.

Modes (services/planner/types.py): "hold" (no goal: come to rest and hold), "track" (also
while blocked in front and turning in place: RefOut.blocked says so), "stop" (no valid
ranges, `ranges=None`: the reference brakes to rest without turning, and the controller
makes its controlled stop), "arrived".

Units: m, s, rad, unless a name says _deg. Pure: numpy and the fuzzy core only, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from services.common.limits import A_SAFE

from .fuzzy import FuzzySystem

Mode = str  # "track" | "arrived" | "stop" | "hold"
MODES = ("track", "arrived", "stop", "hold")

_EPS_T = 1e-9  # s: a fuzzy update due "now" must not be missed by a rounding of t


@dataclass(frozen=True)
class PlannerParams:
    """Planner parameters; the defaults follow the paper and docs/mathematics.md and docs/fuzzy.md.

    Not checked on construction (the service config loader calls `validate()`, which turns
    a bad value into one clear line); call `validate()` when building one by hand.

    speed [m/s]        nominal speed v along the path (paper: 0.5)
    v_max [m/s]        hard cap on the planned speed (Table I: 0.6)
    a_plan [rad/s]     bound on the planned |θ̇_d|, below the safe a = π/6 (0.8·a, docs/mathematics.md)
    alpha_plan [rad/s²] bound on the planned |θ̈_d|
    accel_max [m/s²]   bound on the planned |v̇| (speeding up and braking)
    brake [m/s²]       deceleration the braking curves plan with (front obstacle, arrival);
                       at most accel_max, so the reference can follow them with margin
    period_s [s]       planner period T: the fuzzy decision of eq. (10) runs once per T
    front_stop_m [m]   D_F at which translation stops (turning in place is still allowed)
    escape_turn_deg [deg] least turn per period while blocked, so balanced rules cannot stall
    clear_margin_m [m] the escape direction is kept until D_F > front_stop_m + clear_margin_m
    tie_hysteresis_m [m] the farther side changes only when the other is farther by this much
    tie_near_m [m]     ties are resolved by the crisp distances only when a side is nearer than
                       this; otherwise the rules' own choice (goal side, left on a tie) stands.
                       0.6 m did best on random 8 x 6 m rooms in a kinematic test harness
                       (fewer collisions and more goals than 1.0 m, 2.2 m or never)
    mirror_ties        resolve the rule table's left-on-a-tie rules by the crisp distances
                       (False: use the rules as they are)
    dt_guess_s [s]     call interval assumed before two calls have been seen
    robot_radius_m [m] footprint radius r (the sonars measure from its surface)
    side_angle_deg [deg] mounting angle of the side sonars (left +, right −)
    max_range_m [m]    the sonars' "no echo" reading
    goal_gate_margin_m [m] an echo this much beyond the goal (in the goal's sector) is ignored;
                       negative disables the gate
    corridor_margin_m [m] a side echo within r + this of the straight path counts as ahead;
                       negative disables the projection
    """

    speed: float = 0.5
    v_max: float = 0.6
    a_plan: float = 0.8 * A_SAFE
    alpha_plan: float = 1.0
    accel_max: float = 0.5
    brake: float = 0.3
    period_s: float = 0.2
    front_stop_m: float = 0.4
    escape_turn_deg: float = 30.0
    clear_margin_m: float = 0.1
    tie_hysteresis_m: float = 0.1
    tie_near_m: float = 0.6
    mirror_ties: bool = True
    dt_guess_s: float = 0.05
    robot_radius_m: float = 0.35
    side_angle_deg: float = 45.0
    max_range_m: float = 4.0
    goal_gate_margin_m: float = 0.1
    corridor_margin_m: float = 0.1

    def validate(self) -> None:
        """Raise ValueError (one sentence) if a parameter is out of range."""
        for name in ("speed", "v_max", "a_plan", "alpha_plan", "accel_max", "brake", "period_s",
                     "front_stop_m", "escape_turn_deg", "clear_margin_m", "tie_hysteresis_m", "tie_near_m",
                     "dt_guess_s", "robot_radius_m", "side_angle_deg", "max_range_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"planner parameter {name} must be a finite number, got {v!r}.")
            if v < 0 or (v == 0 and name not in ("front_stop_m", "clear_margin_m", "tie_hysteresis_m")):
                raise ValueError(f"planner parameter {name} must be > 0, got {v!r}.")
        if self.speed > self.v_max:
            raise ValueError(f"planner speed {self.speed} m/s exceeds v_max {self.v_max} m/s.")
        if self.brake > self.accel_max:
            raise ValueError(f"planner brake {self.brake} m/s² exceeds accel_max {self.accel_max} m/s².")
        if not isinstance(self.mirror_ties, bool):
            raise ValueError(f"planner mirror_ties must be true or false, got {self.mirror_ties!r}.")
        for name in ("goal_gate_margin_m", "corridor_margin_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"planner parameter {name} must be a finite number, got {v!r}.")
        if not self.side_angle_deg < 90.0:
            raise ValueError(f"planner side_angle_deg must be below 90, got {self.side_angle_deg!r}.")
        if self.escape_turn_deg > 45.0:
            raise ValueError(f"planner escape_turn_deg must be at most 45, got {self.escape_turn_deg!r}.")


@dataclass(frozen=True)
class PlannerState:
    """Everything the planner remembers between calls (immutable; `step` returns a new one).

    Reference at time t [s]: position x, y [m], heading theta [rad, unwrapped], speed v [m/s],
    turn rate omega [rad/s]; acc [m/s²] and alpha [rad/s²] are the accelerations planned for
    the interval after t. theta_target [rad] is where the heading is going; t_fuzzy [s] the
    time of the last fuzzy decision, with its a_f_deg, a_d_deg and speed cap v_turn [m/s].
    goal is the goal being tracked (x, y, tolerance) or None; arrived latches at the goal.
    escape is the turn-in-place direction while blocked (A_D sign: -1 left, +1 right, 0 none);
    tie the farther side by the crisp distances (-1 left, +1 right, 0 not yet known).
    """

    initialized: bool = False
    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    acc: float = 0.0
    alpha: float = 0.0
    theta_target: float = 0.0
    t_fuzzy: float = -math.inf
    a_f_deg: float = 0.0
    a_d_deg: float = 0.0
    v_turn: float = math.inf
    goal: tuple[float, float, float] | None = None
    arrived: bool = False
    escape: int = 0
    tie: int = 0
    dt_last: float = 0.0


@dataclass(frozen=True)
class RefOut:
    """The reference at the call's time: Xd [m, m, rad], Xd_dot [m/s, m/s, rad/s],
    Xd_ddot [m/s², m/s², rad/s²], the mode, θ̇_d [rad/s] (= Xd_dot[2]), the speed v [m/s]
    the last fuzzy decision (A_F, A_D in degrees), the escape direction (see PlannerState) and
    whether the front is blocked (D_F <= front_stop_m: no translation, turning in place allowed)."""

    Xd: tuple[float, float, float]
    Xd_dot: tuple[float, float, float]
    Xd_ddot: tuple[float, float, float]
    mode: Mode
    theta_d_dot: float
    speed: float
    a_f_deg: float
    a_d_deg: float
    escape: int = 0
    blocked: bool = False


def goal_angle_deg(pose: tuple[float, float, float], goal_xy: tuple[float, float]) -> float:
    """A_F [deg]: bearing of the goal from the robot's forward direction, positive = goal to the right."""
    x, y, th = pose
    rel = math.atan2(goal_xy[1] - y, goal_xy[0] - x) - th
    rel = math.atan2(math.sin(rel), math.cos(rel))  # wrap to (-π, π]
    return -math.degrees(rel)


def perceived_ranges(
    pose: tuple[float, float, float],
    ranges: tuple[float, float, float],
    goal_xy: tuple[float, float] | None,
    params: PlannerParams,
) -> tuple[float, float, float]:
    """(D_L, D_F, D_R) [m] as the rules and the braking curve see them (module docstring).

    1. Goal gate: in each sector whose axis (left +side_angle, front 0, right −side_angle)
       is within half the angle between sectors of the goal's bearing, a reading ≥ ρ +
       goal_gate_margin_m (ρ = robot-centre-to-goal distance) lies beyond the goal and reads
       max_range_m.
    2. Corridor: a side reading D (after the gate, below max_range_m) puts an echo at
       lateral offset (r + D) sin(side) and along-track (r + D) cos(side) from the centre;
       if the lateral offset is below r + corridor_margin_m the echo is in the straight
       path, and D_F ≤ along − sqrt((r + m)² − lateral²) (≥ 0), the along-track gap from
       the swept disc to it.
    """
    p = params
    d = [float(v) for v in ranges]
    side = math.radians(p.side_angle_deg)
    axes = (side, 0.0, -side)
    if goal_xy is not None and p.goal_gate_margin_m >= 0:
        x, y, th = pose
        rho = math.hypot(goal_xy[0] - x, goal_xy[1] - y)
        rel = math.atan2(goal_xy[1] - y, goal_xy[0] - x) - th
        rel = math.atan2(math.sin(rel), math.cos(rel))
        half = 0.5 * side
        for i, axis in enumerate(axes):
            if abs(rel - axis) <= half and d[i] >= rho + p.goal_gate_margin_m:
                d[i] = max(d[i], p.max_range_m)
    if p.corridor_margin_m >= 0:
        r, reach = p.robot_radius_m, p.robot_radius_m + p.corridor_margin_m
        for i in (0, 2):
            if d[i] >= p.max_range_m:
                continue
            lat = (r + d[i]) * math.sin(side)
            if lat < reach:
                ahead = (r + d[i]) * math.cos(side) - math.sqrt(reach * reach - lat * lat)
                d[1] = min(d[1], max(0.0, ahead))
    return d[0], d[1], d[2]


def _ramp(v0: float, a: float, dt: float, lo: float, hi: float) -> tuple[float, float]:
    """Value and integral after dt of v(τ) = clip(v0 + a τ, lo, hi) (v0 within [lo, hi])."""
    v_free = v0 + a * dt
    if lo <= v_free <= hi or a == 0.0:
        return min(max(v_free, lo), hi), (v0 + 0.5 * a * dt) * dt
    bound = hi if v_free > hi else lo
    t_hit = (bound - v0) / a  # in [0, dt]
    return bound, (v0 + 0.5 * a * t_hit) * t_hit + bound * (dt - t_hit)


def _clip(v: float, lim: float) -> float:
    return min(max(v, -lim), lim)


def _check(name: str, values, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"planner {name} must be {n} numbers, got {values!r}.") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"planner {name} must be {n} finite numbers, got {values!r}.")
    return out


def step(
    state: PlannerState,
    t_s: float,
    pose: tuple[float, float, float],
    ranges: tuple[float, float, float] | None,
    goal: tuple[float, float, float] | None,
    params: PlannerParams,
    *,
    fuzzy: FuzzySystem | None = None,
) -> tuple[PlannerState, RefOut]:
    """Advance the planner to time t_s [s] and return (new state, reference at t_s).

    pose = (x m, y m, θ rad) of the robot; ranges = (D_L, D_F, D_R) [m] (a RangesIn with its
    max_range also works) or None when they are stale (the robot is then braked to rest);
    goal = (x m, y m, tolerance m) or None (hold). fuzzy: the steering system (default: the
    packaged one). ValueError on non-finite inputs or a time earlier than the last call's.
    """
    t_s = _check("time", (t_s,), 1)[0]
    pose = _check("pose", pose, 3)  # type: ignore[assignment]
    # A 4th value (RangesIn.max_range, services/planner/types.py) is not needed here.
    rng = None if ranges is None else _check("ranges", tuple(ranges)[:3], 3)
    g = None if goal is None else _check("goal", goal, 3)
    if g is not None and not g[2] > 0:
        raise ValueError(f"planner goal tolerance must be > 0 m, got {g[2]!r}.")
    if rng is not None and min(rng) < 0:
        raise ValueError(f"planner ranges must be >= 0 m, got {ranges!r}.")
    p = params
    fz = FuzzySystem.default() if fuzzy is None else fuzzy

    s = state
    if not s.initialized:
        # Start at rest on the robot, so the first reference has no jump.
        s = PlannerState(initialized=True, t=t_s, x=pose[0], y=pose[1], theta=pose[2],
                         theta_target=pose[2], dt_last=p.dt_guess_s)
    dt = t_s - s.t
    if dt < 0:
        raise ValueError(f"planner time went backwards: {t_s} s after {s.t} s.")

    # 1. Advance the reference over [s.t, t_s] with the accelerations chosen last time.
    x, y, th, v, om = s.x, s.y, s.theta, s.v, s.omega
    if dt > 0:
        om1, dth = _ramp(om, s.alpha, dt, -p.a_plan, p.a_plan)
        v1, ds = _ramp(v, s.acc, dt, 0.0, p.v_max)
        th_mid = th + 0.5 * dth  # heading at mid-interval: second-order accurate arc
        x, y = x + ds * math.cos(th_mid), y + ds * math.sin(th_mid)
        th, v, om = th + dth, v1, om1
    dt_next = dt if dt > 0 else (s.dt_last or p.dt_guess_s)

    # 2. Decide where to go next.
    goal_changed = g != s.goal
    arrived = s.arrived and not goal_changed
    t_fuzzy = -math.inf if goal_changed else s.t_fuzzy
    theta_target, a_f, a_d, v_turn = s.theta_target, s.a_f_deg, s.a_d_deg, s.v_turn
    if goal_changed:
        v_turn = math.inf
    steer = True
    blocked = False
    escape = s.escape if not goal_changed else 0
    tie = s.tie
    if g is None:
        mode, v_des, steer = "hold", 0.0, False
    elif rng is None:
        mode, v_des, steer = "stop", 0.0, False
    else:
        rho = math.hypot(g[0] - pose[0], g[1] - pose[1])
        if arrived or rho <= g[2]:
            arrived = True
            mode, v_des, steer = "arrived", 0.0, False
        else:
            d_l, d_f, d_r = perceived_ranges(pose, rng, (g[0], g[1]), p)
            blocked = d_f <= p.front_stop_m
            # The farther side by the crisp distances, left when equal (the paper's tie rule),
            # with hysteresis so that a corridor does not flip it every period.
            if tie == 0:
                tie = 1 if d_r > d_l else -1
            elif tie < 0 and d_r > d_l + p.tie_hysteresis_m:
                tie = 1
            elif tie > 0 and d_l > d_r + p.tie_hysteresis_m:
                tie = -1
            if d_f > p.front_stop_m + p.clear_margin_m:
                escape = 0
            if t_s - t_fuzzy >= p.period_s - _EPS_T:
                a_f = goal_angle_deg(pose, (g[0], g[1]))
                if tie > 0 and p.mirror_ties and min(d_l, d_r) < p.tie_near_m:
                    # The right side is the farther: ask the mirrored question, so the rules'
                    # "left on a tie" becomes "away from the nearer side" (docs/fuzzy.md).
                    a_d = -fz.infer(d_r, d_f, d_l, -a_f)
                else:
                    a_d = fz.infer(d_l, d_f, d_r, a_f)
                a_turn = a_d
                if blocked:
                    # Rules can balance out (e.g. Z -> left against RS -> right): a robot that
                    # cannot translate must still turn. Keep one direction until the front is
                    # clear: the fuzzy one if it is decisive, else the farther side.
                    if escape == 0:
                        if abs(a_d) >= 0.5 * p.escape_turn_deg:
                            escape = 1 if a_d > 0 else -1
                        else:
                            escape = tie
                    a_turn = escape * max(p.escape_turn_deg, escape * a_d)
                theta_target = th - math.radians(a_turn)  # eq. (10), re-based on the θ_d reached
                turn = abs(math.radians(a_turn))
                v_turn = p.speed * min(1.0, p.a_plan * p.period_s / turn) if turn > 0 else p.speed
                t_fuzzy = t_s
            v_front = math.sqrt(2.0 * p.brake * max(0.0, d_f - p.front_stop_m))
            v_goal = math.sqrt(2.0 * p.brake * rho)
            v_des = min(p.speed, p.v_max, v_turn, v_front, v_goal)
            # Still "track" while blocked: the reference (turning in place) must be followed;
            # "stop" tells the controller to brake and is kept for missing inputs.
            mode = "track"
    if not steer:
        theta_target = th  # stop turning (smoothly, at α_plan)
        escape = 0

    # Heading: time-optimal approach of θ_target under |θ̇| ≤ a_plan, |θ̈| ≤ α_plan; the
    # |e|/dt term lands on the target instead of chattering around it.
    e = theta_target - th
    if steer:
        om_des = math.copysign(min(p.a_plan, math.sqrt(2.0 * p.alpha_plan * abs(e)), abs(e) / dt_next), e)
    else:
        om_des = 0.0
    alpha = _clip((om_des - om) / dt_next, p.alpha_plan)
    acc = _clip((v_des - v) / dt_next, p.accel_max)

    new = replace(s, t=t_s, x=x, y=y, theta=th, v=v, omega=om, acc=acc, alpha=alpha,
                  theta_target=theta_target, t_fuzzy=t_fuzzy, a_f_deg=a_f, a_d_deg=a_d, v_turn=v_turn,
                  goal=g, arrived=arrived, escape=escape, tie=tie, dt_last=dt_next)
    c, sn = math.cos(th), math.sin(th)
    out = RefOut(
        Xd=(x, y, th),
        Xd_dot=(v * c, v * sn, om),
        Xd_ddot=(acc * c - v * om * sn, acc * sn + v * om * c, alpha),
        mode=mode,
        theta_d_dot=om,
        speed=v,
        a_f_deg=a_f,
        a_d_deg=a_d,
        escape=escape,
        blocked=blocked,
    )
    return new, out


__all__ = ["MODES", "PlannerParams", "PlannerState", "RefOut", "goal_angle_deg", "perceived_ranges", "step"]
