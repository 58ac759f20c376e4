"""In-process world closed loop (services/sim/worldsim.py): outcomes, determinism and the order of operations.

Scenarios are short (≤ 60 s of sim time) so the module runs in a few seconds. Tolerances:
comparisons of the recorded pipeline with a re-computation are exact (same code, same
inputs); the rest state uses the simulator's own REST_SPEED (0.05 m/s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.limits import A_SAFE, REST_SPEED
from services.sim.worldsim import WorldSimError, check_settings, simulate_world
from twin.scenario import Scenario
from twin.ultrasonic import RangerArray, RangerConfig
from twin.world import Box, Circle

A = A_SAFE

FREE = Scenario("free", (12.0, 10.0), (3.0, 3.0, 0.0), (8.0, 6.0), (), time_limit=40.0)
# One box square on the straight line from start to goal; the goal is far from every wall.
BLOCKED = Scenario("blocked", (14.0, 10.0), (2.0, 5.0, 0.0), (11.0, 5.0), (Box((6.5, 5.0), (1.0, 1.5)),),
                   time_limit=60.0)
NOISY = Scenario("noisy", (12.0, 10.0), (3.0, 3.0, 0.3), (8.0, 7.0), (Box((5.5, 5.0), (0.8, 0.8)),),
                 time_limit=6.0, sensor_noise=0.05, seed=7)


def test_free_room_reaches_goal_without_collision_within_a():
    r = simulate_world(FREE, "fuzzy")
    m = r.metrics
    assert m["reached_goal"] and m["arrived"] and m["stop_reason"] == "arrived"
    assert m["arrival_t_s"] == m["time_s"]
    assert m["collisions"] == 0 and m["collision_ticks"] == 0 and m["min_clearance_m"] > 0.5
    assert m["max_abs_theta_dot"] <= A and m["theta_dot_violations"] == 0
    assert m["max_abs_theta_d_dot"] <= A
    # The run stops at the first tick that meets the arrival rule, and records it.
    assert m["time_s"] == pytest.approx(r.t[-1], abs=1e-12) and m["time_s"] < FREE.time_limit
    assert math.dist(r.X[-1, :2], FREE.goal) <= FREE.goal_tolerance
    assert math.hypot(*r.Xdot[-1, :2]) < REST_SPEED
    assert r.plan_modes[-1] == "arrived"
    # Driven path: at least the straight line, not much more in an empty room (5 %).
    straight = math.dist(FREE.start[:2], FREE.goal)
    assert straight - FREE.goal_tolerance <= m["path_length_m"] <= 1.05 * straight
    assert m["path_length_m"] == pytest.approx(float(np.hypot(*np.diff(r.X[:, :2], axis=0).T).sum()), rel=1e-12)


def test_free_room_apf_reaches_goal():
    m = simulate_world(FREE, "apf", record=False).metrics
    assert m["reached_goal"] and m["collisions"] == 0


def test_obstacle_in_the_way_is_avoided():
    r = simulate_world(BLOCKED, "fuzzy")
    m = r.metrics
    assert m["reached_goal"]
    assert m["collisions"] == 0 and m["min_clearance_m"] > 0.0
    assert r.clearance.min() == m["min_clearance_m"]
    # It went around: the footprint centre left the box's y-band (half height 0.75 m + 0.35 m).
    assert np.max(np.abs(r.X[:, 1] - 5.0)) > 0.75 + 0.35
    assert m["theta_dot_violations"] == 0


def test_runs_are_deterministic_and_the_seed_matters():
    a = simulate_world(NOISY, "fuzzy")
    b = simulate_world(NOISY, "fuzzy")
    for name in ("t", "X", "Xdot", "Xd", "u", "ranges", "plan_Xd"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.metrics == b.metrics
    other = Scenario(**{**{k: getattr(NOISY, k) for k in ("name", "room", "start", "goal", "obstacles",
                                                           "time_limit", "sensor_noise")}, "seed": 8})
    c = simulate_world(other, "fuzzy")
    assert not np.array_equal(a.ranges, c.ranges)


def test_order_of_operations():
    r = simulate_world(NOISY, "fuzzy")
    world = NOISY.world()
    dt = 0.005
    # Ranger grid every 50 ms, planner grid every 200 ms, both from t = 0, on the tick times.
    assert np.allclose(r.range_t, np.arange(len(r.range_t)) * 0.05, atol=1e-12, rtol=0)
    assert np.allclose(r.plan_t, np.arange(len(r.plan_t)) * 0.2, atol=1e-12, rtol=0)
    # t = 0: measured at the start pose, the first reference stamped 0 starts at rest on the robot.
    assert r.range_t[0] == 0.0 and np.array_equal(r.range_pose[0], NOISY.start)
    assert r.plan_t[0] == 0.0 and np.array_equal(r.plan_pose[0], NOISY.start)
    assert np.array_equal(r.plan_Xd[0], NOISY.start) and np.array_equal(r.Xd[0], NOISY.start)
    assert np.array_equal(r.plan_Xd_dot[0], np.zeros(3))
    # Each reading was taken at the plant state of its tick ...
    ticks = np.rint(r.range_t / dt).astype(int)
    assert np.array_equal(r.range_pose, r.X[ticks])
    # ... by RangerArray.measure with one generator seeded with scenario.seed, drawn only by it, in order.
    rng = np.random.default_rng(NOISY.seed)
    arr = RangerArray.default(noise_std=NOISY.sensor_noise)
    again = [arr.measure(world, *pose, rng) for pose in r.range_pose]
    assert np.array_equal(r.ranges, [[g.d_left, g.d_front, g.d_right] for g in again])
    # The planner used the true pose and the reading of the same tick.
    same = np.rint(r.plan_t / 0.05).astype(int)
    assert np.array_equal(r.plan_ranges, r.ranges[same])
    assert np.array_equal(r.plan_pose, r.X[np.rint(r.plan_t / dt).astype(int)])
    # The controller tracked the newest sample: at a planner tick the tracked Xd is the sample itself.
    assert np.array_equal(r.Xd[np.rint(r.plan_t / dt).astype(int)], r.plan_Xd)
    assert len(r.t) == round(NOISY.time_limit / dt) + 1 and r.metrics["stop_reason"] == "time_limit"


def test_record_false_gives_the_same_metrics():
    full = simulate_world(NOISY, "apf")
    lean = simulate_world(NOISY, "apf", record=False)
    assert lean.X is None and lean.metrics == full.metrics


def test_collisions_are_counted_and_spoil_the_goal():
    # Sonars that look backwards see nothing ahead: the robot drives straight on and its footprint
    # sweeps over a post 0.35 m beside the line (the centre stays outside it, so the rays stay valid;
    # the wall behind is 2.65 m from the surface, too far to make the rules steer).
    blind = RangerArray(tuple(RangerConfig(math.pi, sector) for sector in ("left", "front", "right")))
    post = Scenario("post", (14.0, 10.0), (3.0, 5.0, 0.0), (11.0, 5.0), (Circle((7.0, 5.35), 0.2),), time_limit=40.0)
    r = simulate_world(post, "fuzzy", rangers=blind)
    m = r.metrics
    inside = r.clearance <= 0.0
    assert m["collisions"] == 1 and m["collision_ticks"] == int(inside.sum()) > 0
    assert m["min_clearance_m"] == r.clearance.min() < 0.0
    assert not m["reached_goal"]  # WorldMetrics: reached = arrived with no collision
    first = int(np.argmax(inside))
    assert np.max(np.abs(r.X[: first + 1, 1] - 5.0)) < 0.05  # it had not swerved before the contact


def test_front_blocked_robot_turns_in_place():
    # Facing a wall 0.3 m away (inside the 0.4 m front stop), the goal behind: turn, then go.
    sc = Scenario("facing-wall", (10.0, 8.0), (9.3, 4.0, 0.0), (3.0, 4.0), (), time_limit=20.0)
    # The planner keeps mode "track" while it turns in place ("stop" would make the controller
    # brake and ignore the turn: the robot would never turn), so the robot turns and goes.
    r = simulate_world(sc, "fuzzy")
    assert r.metrics["controller_stop_ticks"] == 0
    assert abs(r.X[-1, 2] - r.X[0, 2]) > 1.0  # rad: it turned away from the wall
    assert r.metrics["reached_goal"] and r.metrics["theta_dot_violations"] == 0


def test_bad_settings():
    with pytest.raises(WorldSimError, match="unknown planner"):
        simulate_world(FREE, "astar")
    with pytest.raises(WorldSimError, match="multiple of the ranger period"):
        check_settings(planner_period_s=0.125)
    with pytest.raises(WorldSimError, match="whole number of ns"):
        check_settings(ranger_hz=30)
    with pytest.raises(WorldSimError, match="control_hz"):
        check_settings(control_hz=7)
    assert check_settings() == (5_000_000, 50_000_000, 200_000_000)


def test_node_schedule_calls_every_50_ms_and_decides_every_200_ms():
    r = simulate_world(NOISY, "fuzzy", planner_period_s=0.05, time_limit=2.0)
    assert np.allclose(np.diff(r.plan_t), 0.05, atol=1e-12, rtol=0)
    assert np.array_equal(r.plan_ranges, r.ranges)  # a fresh reading at every call
    assert r.metrics["planner_steps"] == 41 and r.metrics["readings"] == 41


# -- the fuzzy core's perceived ranges (services/planner/core.py: perceived_ranges), in closed loop --

def _fuzzy(sc: Scenario, **kw):
    from services.planner.core import PlannerParams

    return simulate_world(sc, "fuzzy", record=False, planner_params=PlannerParams(speed=sc.speed, **kw)).metrics


def test_goal_in_a_corner_is_reached_because_echoes_beyond_it_are_ignored():
    # Goal 1 m from two walls (0.65 m surface clearance): the walls behind it read "N".
    sc = Scenario("goal-in-corner", (8.0, 6.0), (2.0, 2.0, 0.5), (7.0, 5.0), (), time_limit=40.0)
    m = _fuzzy(sc)
    assert m["reached_goal"] and m["time_s"] < 20.0 and m["theta_dot_violations"] == 0
    off = _fuzzy(sc, goal_gate_margin_m=-1.0)  # the gate off: the goal is orbited, never reached
    assert not off["arrived"] and off["final_goal_distance_m"] > 0.5


def test_side_echo_in_the_swept_corridor_is_avoided():
    # A post ahead-left whose edge lies 0.05 m inside the footprint's straight sweep.
    sc = Scenario("side-post", (12.0, 6.0), (2.0, 3.0, 0.0), (10.0, 3.0), (Circle((5.0, 3.6), 0.2),),
                  time_limit=40.0)
    m = _fuzzy(sc)
    assert m["reached_goal"] and m["collisions"] == 0 and m["min_clearance_m"] > 0.05
    off = _fuzzy(sc, corridor_margin_m=-1.0)  # rules 1-3 keep straight (TZ) and the footprint clips it
    assert off["collisions"] == 1 and off["min_clearance_m"] < 0.0


def test_perceived_ranges_geometry():
    from services.planner.core import PlannerParams, perceived_ranges

    p = PlannerParams()
    pose = (0.0, 0.0, 0.0)
    # Goal 2 m ahead, wall 3 m ahead: beyond the goal (≥ ρ + 0.1), so the front reads clear (4 m).
    assert perceived_ranges(pose, (4.0, 3.0, 4.0), (2.0, 0.0), p) == (4.0, 4.0, 4.0)
    # 2.05 m is not beyond 2 m + 0.1 m margin: kept; a goal 30° off the front axis gates nothing.
    assert perceived_ranges(pose, (4.0, 2.05, 4.0), (2.0, 0.0), p) == (4.0, 2.05, 4.0)
    assert perceived_ranges(pose, (4.0, 3.0, 4.0), (2.0, -2.0 * math.tan(math.radians(30))), p)[1] == 3.0
    # The left sector holds the goal at +45°: its far echo is ignored, the front's is not.
    assert perceived_ranges(pose, (3.0, 1.0, 4.0), (1.0, 1.0), p) == (4.0, 1.0, 4.0)
    # Side echo at D = 0.1 m: lateral (0.45) sin 45° = 0.318 < 0.45, so it is 0.318 - sqrt(0.45² - 0.318²) ahead.
    lat = 0.45 * math.sin(math.pi / 4)
    ahead = lat - math.sqrt(0.45**2 - lat**2)
    dl, df, dr = perceived_ranges(pose, (0.1, 4.0, 4.0), None, p)
    assert (dl, dr) == (0.1, 4.0) and df == pytest.approx(ahead, abs=1e-12)
    # A side echo outside the corridor (D = 0.3 m: lateral 0.46 m ≥ 0.45 m) leaves D_F alone; so does "off".
    assert perceived_ranges(pose, (4.0, 2.0, 0.3), None, p) == (4.0, 2.0, 0.3)
    assert perceived_ranges(pose, (0.1, 4.0, 4.0), None, PlannerParams(corridor_margin_m=-1.0))[1] == 4.0
    for bad in ({"side_angle_deg": 90.0}, {"robot_radius_m": 0.0}, {"corridor_margin_m": math.nan}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            PlannerParams(**bad).validate()
