"""Planner core (services/planner/core.py): rate limits, stopping, arrival, reference consistency.

The closed-loop tests use a kinematic robot in the test (Ẋ = Ẋ_d + K (X_d − X), Euler at
50 ms) and ray-cast ultrasonics against axis-aligned boxes (three rays per 30° cone, the
sector reading its minimum). Tolerances: rate limits hold to 1e-9 (relative); geometric
outcomes are stated at each assert.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner.core import MODES, PlannerParams, PlannerState, goal_angle_deg, step
from services.planner.fuzzy import FuzzySystem

P = PlannerParams()
RADIUS = 0.35  # m, robot footprint
MAX_RANGE = 4.0  # m
DT = 0.05  # s
TOL = 1e-9


def _rules_all(consequent: str) -> FuzzySystem:
    """The default system with every rule's consequent replaced (a planner that cannot dodge)."""
    text = FuzzySystem.default_text()
    text = re.sub(r'("(?:LB|LS|Z|RS|RB)",\s*)"T[A-Z]+"', rf'\1"{consequent}"', text)
    return FuzzySystem.from_text(text, f"all-{consequent}")


# -- a small world: room walls and boxes (xmin, ymin, xmax, ymax) ----------------------------


def _ray_box(ox, oy, dx, dy, box) -> float:
    """Distance along a unit ray to an axis-aligned box (slab method); inf if missed."""
    t0, t1 = -math.inf, math.inf
    for o, d, lo, hi in ((ox, dx, box[0], box[2]), (oy, dy, box[1], box[3])):
        if abs(d) < 1e-12:
            if not lo <= o <= hi:
                return math.inf
            continue
        a, b = (lo - o) / d, (hi - o) / d
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    if t1 < max(t0, 0.0):
        return math.inf
    return max(t0, 0.0)


def _ray_room(ox, oy, dx, dy, room) -> float:
    ts = []
    for o, d, hi in ((ox, dx, room[0]), (oy, dy, room[1])):
        if d > 1e-12:
            ts.append((hi - o) / d)
        elif d < -1e-12:
            ts.append(-o / d)
    return min(ts)


def sense(pose, boxes, room) -> tuple[float, float, float]:
    """(D_L, D_F, D_R) [m] from the robot's surface: sectors at +45°, 0°, −45°, 30° cones."""
    x, y, th = pose
    out = []
    for centre in (math.radians(45), 0.0, math.radians(-45)):
        best = math.inf
        for off in (math.radians(-15), 0.0, math.radians(15)):
            a = th + centre + off
            dx, dy = math.cos(a), math.sin(a)
            t = min([_ray_room(x, y, dx, dy, room)] + [_ray_box(x, y, dx, dy, b) for b in boxes])
            best = min(best, t)
        out.append(min(max(best - RADIUS, 0.0), MAX_RANGE))
    return out[0], out[1], out[2]


def clearance(x, y, boxes, room) -> float:
    """Distance [m] from the footprint to the nearest wall or box (negative = collision)."""
    d = min(x, y, room[0] - x, room[1] - y)
    for b in boxes:
        dx = max(b[0] - x, 0.0, x - b[2])
        dy = max(b[1] - y, 0.0, y - b[3])
        d = min(d, math.hypot(dx, dy))
    return d - RADIUS


def simulate(start, goal, boxes=(), room=(12.0, 10.0), t_end=90.0, fuzzy=None, params=P, k=4.0):
    """Closed loop with the kinematic robot; returns a dict of per-step arrays and the last mode."""
    pose = np.array(start, dtype=float)
    state = PlannerState()
    keys = ("t", "x", "y", "xd", "yd", "thd", "v", "om", "acc", "alpha", "mode", "blocked", "clear", "df")
    log = {k_: [] for k_ in keys}
    for i in range(int(round(t_end / DT)) + 1):
        t = i * DT
        rng = sense(tuple(pose), boxes, room)
        state, ref = step(state, t, tuple(pose), rng, goal, params, fuzzy=fuzzy)
        for key, val in (("t", t), ("x", pose[0]), ("y", pose[1]), ("xd", ref.Xd[0]), ("yd", ref.Xd[1]),
                         ("thd", ref.Xd[2]), ("v", ref.speed), ("om", ref.theta_d_dot), ("acc", state.acc),
                         ("alpha", state.alpha), ("mode", ref.mode), ("blocked", ref.blocked),
                         ("clear", clearance(pose[0], pose[1], boxes, room)), ("df", rng[1])):
            log[key].append(val)
        if ref.mode == "arrived" and ref.speed == 0.0 and ref.theta_d_dot == 0.0:
            break
        xd, xd_dot = np.array(ref.Xd), np.array(ref.Xd_dot)
        pose = pose + DT * (xd_dot + k * (xd - pose))
    return {k_: (np.array(v) if k_ != "mode" else v) for k_, v in log.items()}


def _first_block(log) -> tuple[int, int]:
    """Indices where the front first became blocked and where it was clear again."""
    start = int(np.argmax(log["blocked"]))
    assert log["blocked"][start], "the front was never blocked"
    after = np.flatnonzero(~log["blocked"][start:])
    return start, start + int(after[0]) if after.size else len(log["t"])


def _assert_limits(log, params=P):
    assert np.max(np.abs(log["om"])) <= params.a_plan * (1 + TOL)
    assert np.max(np.abs(np.diff(log["om"]))) <= params.alpha_plan * DT * (1 + TOL)
    assert np.max(np.abs(np.diff(log["v"]))) <= params.accel_max * DT * (1 + TOL)
    assert np.min(log["v"]) >= 0.0 and np.max(log["v"]) <= params.v_max * (1 + TOL)


# -- closed loop --------------------------------------------------------------------------------


@pytest.mark.parametrize("start, goal", [((1.0, 1.0, math.pi / 4), (9.0, 4.0, 0.3)),
                                         ((6.0, 5.0, 0.0), (2.0, 5.0, 0.3)),  # goal right behind
                                         ((2.0, 8.0, -2.0), (10.0, 8.5, 0.2))])
def test_reaches_goal_in_free_space(start, goal):
    log = simulate(start, goal)
    assert log["mode"][-1] == "arrived"
    assert log["v"][-1] == 0.0 and log["om"][-1] == 0.0
    # Stopped within the tolerance plus the braking overshoot of the tracking lag (0.15 m).
    assert math.hypot(log["x"][-1] - goal[0], log["y"][-1] - goal[1]) <= goal[2] + 0.15
    assert np.min(log["clear"]) > 0.0
    assert log["t"][-1] < 60.0
    _assert_limits(log)


def test_stops_before_a_wall_in_front():
    # A planner whose rules never turn drives straight at a wall across the room: it must come
    # to rest at D_F ≈ front_stop_m, braking within its bounds, and then turn in place (left:
    # the rules give A_D = 0 and D_L = D_R, the paper's tie) instead of stalling.
    wall = (5.0, 0.0, 5.5, 10.0)
    log = simulate((1.0, 5.0, 0.0), (9.0, 5.0, 0.3), boxes=(wall,), t_end=30.0, fuzzy=_rules_all("TZ"))
    stop, end = _first_block(log)
    assert set(log["mode"]) == {"track"}  # blocked is not a controlled stop: the turn is tracked
    assert abs(log["thd"][stop]) < 1e-9  # it came straight at the wall
    assert log["x"][stop] == pytest.approx(5.0 - RADIUS - P.front_stop_m, abs=0.05)
    assert log["v"][stop] < 0.05  # m/s: it braked on the way in
    # Until it has turned away (front clear again); after that these rules, which never
    # steer, drive it along the wall into a side contact: not what this test is about.
    assert np.any(log["v"][stop:end] < 1e-9)  # at rest, turning in place
    assert np.min(log["df"][:end]) >= P.front_stop_m - 0.05  # the robot lags the reference a little
    assert np.min(log["clear"][:end]) >= P.front_stop_m - 0.05
    assert np.max(log["om"][stop:end]) > 0.1  # rad/s: escaping to the left
    assert np.min(log["om"][stop:end]) >= -1e-12
    assert np.min(np.diff(log["v"])) >= -P.accel_max * DT * (1 + TOL)
    _assert_limits(log)


def test_default_rules_turn_away_from_a_wall_early():
    # A wall across the room with the goal behind it: the fuzzy rules turn well before the
    # braking curve would stop the robot, slowing down in the turn, and never come close.
    wall = (5.0, 0.0, 5.5, 10.0)
    log = simulate((1.0, 5.0, 0.0), (9.0, 5.0, 0.3), boxes=(wall,), t_end=40.0)
    assert np.min(log["clear"]) > 0.3  # m
    assert np.min(log["v"][100:]) < 0.5 * P.speed  # slowed for a turn
    _assert_limits(log)


def test_turns_in_place_when_blocked():
    # Starting 0.3 m from a wall (inside front_stop_m): no translation, turn in place (left on
    # the tie) until the front is clear, then go on; never touch the wall.
    wall = (5.0, 0.0, 5.5, 10.0)
    x0 = 5.0 - RADIUS - 0.3
    log = simulate((x0, 5.0, 0.0), (9.0, 5.0, 0.3), boxes=(wall,), t_end=20.0)
    assert log["blocked"][0] and log["mode"][0] == "track"
    stopped = log["blocked"]
    assert np.max(np.abs(log["v"][stopped])) < 0.05  # m/s: at most creeping
    assert np.max(log["om"][stopped]) == pytest.approx(P.a_plan, rel=1e-9)  # turning left, at the limit
    assert not stopped[-1] and np.max(log["x"]) < x0 + 0.05
    assert np.min(log["clear"]) > 0.25  # m
    _assert_limits(log)


def test_avoids_an_obstacle_and_arrives():
    box = (4.0, 4.0, 4.8, 6.0)
    log = simulate((1.0, 5.0, 0.0), (9.0, 5.0, 0.3), boxes=(box,))
    assert log["mode"][-1] == "arrived"
    assert np.min(log["clear"]) > 0.05  # m
    _assert_limits(log)


def test_keeps_the_curvature_the_fuzzy_output_asks_for():
    # Every rule says TRB: the robot circles. In steady state |θ̇_d| = a_plan and the speed is
    # slowed so that the radius is the one A_D asks for: R = v·T / rad(A_D).
    log = simulate((6.0, 5.0, 0.0), (100.0, 5.0, 0.3), room=(200.0, 200.0), t_end=20.0,
                   fuzzy=_rules_all("TRB"))
    state, ref = PlannerState(), None
    pose = (log["x"][-1], log["y"][-1], log["thd"][-1])
    assert np.all(np.abs(log["om"][-40:]) == pytest.approx(P.a_plan, rel=1e-9))
    # The A_D behind the last speed: replay one decision on the final pose.
    state, ref = step(state, 0.0, pose, (4.0, 4.0, 4.0), (100.0, 5.0, 0.3), P, fuzzy=_rules_all("TRB"))
    radius_asked = P.speed * P.period_s / math.radians(ref.a_d_deg)
    radius_driven = log["v"][-1] / abs(log["om"][-1])
    assert radius_driven == pytest.approx(radius_asked, rel=0.1)  # A_D varies a little with A_F
    assert radius_driven < P.speed / P.a_plan  # tighter than the constant-speed turn


def test_stale_ranges_brake_to_rest_without_turning():
    state, t = PlannerState(), 0.0
    goal = (20.0, 3.0, 0.3)
    pose = (0.0, 0.0, 0.0)
    for _ in range(100):  # get going at full speed
        state, ref = step(state, t, pose, (4.0, 4.0, 4.0), goal, P)
        pose, t = ref.Xd, t + DT
    assert ref.speed > 0.4
    speeds, rates = [], []
    for _ in range(60):
        state, ref = step(state, t, pose, None, goal, P)
        pose, t = ref.Xd, t + DT
        speeds.append(ref.speed)
        rates.append(ref.theta_d_dot)
        assert ref.mode == "stop"
    assert speeds[-1] == 0.0 and rates[-1] == 0.0
    assert np.min(np.diff(speeds)) >= -P.accel_max * DT * (1 + TOL)


def test_hold_without_goal_and_restart_on_new_goal():
    state, t = PlannerState(), 0.0
    pose = (1.0, 2.0, 0.3)
    for _ in range(20):
        state, ref = step(state, t, pose, (4.0, 4.0, 4.0), None, P)
        t += DT
        assert ref.mode == "hold" and ref.Xd == pose and ref.Xd_dot == (0.0, 0.0, 0.0)
    # Arrive, then a new goal makes it track again.
    state, ref = step(state, t, pose, (4.0, 4.0, 4.0), (1.1, 2.0, 0.3), P)
    assert ref.mode == "arrived"
    state, ref = step(state, t + DT, pose, (4.0, 4.0, 4.0), (5.0, 2.0, 0.3), P)
    assert ref.mode == "track"


def _decide(ranges, a_f_deg=0.0, params=P, state=None):
    """One fuzzy decision for a robot at the origin facing +x with the goal 5 m away at A_F."""
    goal = (5 * math.cos(math.radians(-a_f_deg)), 5 * math.sin(math.radians(-a_f_deg)), 0.3)
    state, ref = step(state or PlannerState(), 0.0, (0.0, 0.0, 0.0), ranges, goal, params)
    assert ref.a_f_deg == pytest.approx(a_f_deg, abs=1e-9)
    return ref.a_d_deg, state


def test_ties_turn_away_from_the_nearer_side():
    # Everything near, goal straight ahead: the table says left (rules 36-40); the planner
    # turns away from the nearer side by the crisp distances, left when they are equal.
    assert _decide((0.3, 0.3, 0.5))[0] > 20.0
    assert _decide((0.5, 0.3, 0.3))[0] < -20.0
    assert _decide((0.3, 0.3, 0.3))[0] < -20.0
    assert _decide((0.3, 0.3, 0.5), params=PlannerParams(mirror_ties=False))[0] < -20.0
    # The mirrored answer is exactly the negated mirror of the table.
    fz = FuzzySystem.default()
    assert _decide((0.3, 0.3, 0.5), 10.0)[0] == pytest.approx(-fz.infer(0.5, 0.3, 0.3, -10.0), abs=1e-12)
    # Both sides clear: the table's own choice stands (goal side, left on a tie).
    assert _decide((3.0, 0.5, 3.5), 30.0)[0] == pytest.approx(fz.infer(3.0, 0.5, 3.5, 30.0), abs=1e-12)


def test_tie_side_has_hysteresis():
    _, state = _decide((0.3, 0.3, 0.3))
    assert state.tie == -1
    # Right farther by less than tie_hysteresis_m: still left.
    a_d, state = _decide((0.3, 0.3, 0.3 + 0.5 * P.tie_hysteresis_m), state=replace(state, t_fuzzy=-1.0))
    assert state.tie == -1 and a_d < 0
    a_d, state = _decide((0.3, 0.3, 0.3 + 2 * P.tie_hysteresis_m), state=replace(state, t_fuzzy=-1.0))
    assert state.tie == 1 and a_d > 0


def test_accepts_the_shared_input_types():
    from services.planner.types import GoalIn, RangesIn

    a, _ = step(PlannerState(), 0.0, (0.0, 0.0, 0.0), RangesIn(1.0, 0.5, 2.0, 4.0), GoalIn(3.0, 1.0, 0.3), P)
    b, _ = step(PlannerState(), 0.0, (0.0, 0.0, 0.0), (1.0, 0.5, 2.0), (3.0, 1.0, 0.3), P)
    assert a == b


def test_goal_angle_convention():
    assert goal_angle_deg((0.0, 0.0, 0.0), (1.0, -1.0)) == pytest.approx(45.0)  # right = positive
    assert goal_angle_deg((0.0, 0.0, math.pi / 2), (-1.0, 1.0)) == pytest.approx(-45.0)
    assert abs(goal_angle_deg((0.0, 0.0, 0.0), (-1.0, 0.0))) == pytest.approx(180.0)


def test_bad_inputs_and_params():
    with pytest.raises(ValueError, match="pose must be 3 finite numbers"):
        step(PlannerState(), 0.0, (0.0, math.nan, 0.0), None, None, P)
    with pytest.raises(ValueError, match="time went backwards"):
        s, _ = step(PlannerState(), 1.0, (0.0, 0.0, 0.0), None, None, P)
        step(s, 0.5, (0.0, 0.0, 0.0), None, None, P)
    with pytest.raises(ValueError, match="tolerance must be > 0"):
        step(PlannerState(), 0.0, (0.0, 0.0, 0.0), None, (1.0, 1.0, 0.0), P)
    P.validate()
    with pytest.raises(ValueError, match="brake"):
        PlannerParams(brake=1.0).validate()
    with pytest.raises(ValueError, match="a_plan must be a finite number"):
        PlannerParams(a_plan=math.inf).validate()
    with pytest.raises(ValueError, match="speed must be > 0"):
        PlannerParams(speed=0.0).validate()


# -- properties: the limits hold whatever the inputs do -------------------------------------

_dist = st.floats(0.0, 6.0)
_event = st.tuples(
    st.floats(0.0, 0.3),                                            # dt [s] (0 = a repeated call)
    st.one_of(st.none(), st.tuples(_dist, _dist, _dist)),           # ranges or stale
    st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.5, 0.5)),  # pose offset
    st.sampled_from(["keep", "keep", "keep", "new", "none"]),       # goal event
    st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(0.05, 1.0)),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(_event, min_size=1, max_size=60))
def test_rate_limits_always_hold(events):
    state, t = PlannerState(), 0.0
    goal = (5.0, 1.0, 0.3)
    prev = None
    for dt, rng, off, goal_ev, new_goal in events:
        t += dt
        if goal_ev == "new":
            goal = new_goal
        elif goal_ev == "none":
            goal = None
        # The robot sits near its reference, off by a tracking error.
        base = (state.x, state.y, state.theta) if state.initialized else (0.0, 0.0, 0.0)
        pose = (base[0] + off[0], base[1] + off[1], base[2] + off[2])
        state, ref = step(state, t, pose, rng, goal, P)
        vals = ref.Xd + ref.Xd_dot + ref.Xd_ddot + (ref.speed, ref.theta_d_dot)
        assert all(math.isfinite(v) for v in vals)
        assert ref.mode in MODES
        assert abs(ref.theta_d_dot) <= P.a_plan * (1 + TOL)
        assert 0.0 <= ref.speed <= P.v_max * (1 + TOL)
        assert abs(ref.Xd_ddot[2]) <= P.alpha_plan * (1 + TOL)
        assert abs(state.acc) <= P.accel_max * (1 + TOL)
        assert math.hypot(ref.Xd_dot[0], ref.Xd_dot[1]) == pytest.approx(ref.speed, abs=1e-12)
        if prev is not None:
            s0, r0 = prev
            h = t - s0.t
            assert abs(ref.theta_d_dot - r0.theta_d_dot) <= P.alpha_plan * h * (1 + TOL) + 1e-15
            assert abs(ref.speed - r0.speed) <= P.accel_max * h * (1 + TOL) + 1e-15
            # Continuous: position and heading move by at most what the speed bounds allow.
            assert abs(ref.Xd[2] - r0.Xd[2]) <= P.a_plan * h * (1 + TOL) + 1e-15
            assert math.hypot(ref.Xd[0] - r0.Xd[0], ref.Xd[1] - r0.Xd[1]) <= P.v_max * h * (1 + TOL) + 1e-15
        prev = (state, ref)
