"""APF baseline planner: reaches goals in free space within the shared reference limits."""

import math
from dataclasses import replace

import pytest

from services.planner.apf import ApfParams, ApfParamsError, ApfState, force, step
from services.planner.types import GoalIn, RangesIn, RefOut
from twin.ultrasonic import RangerArray
from twin.world import Box, World

CLEAR = RangesIn(4.0, 4.0, 4.0, 4.0)


def simulate(world: World, start, goal: GoalIn, params: ApfParams, dt=0.05, t_end=120.0):
    """Kinematic closed loop: the robot tracks the reference exactly; sonars see the world at its pose."""
    arr = RangerArray.default()
    pose, state, t, log = start, None, 0.0, []
    while t <= t_end:
        r = arr.measure(world, *pose)
        state, ref = step(state, t, pose, RangesIn(r.d_left, r.d_front, r.d_right, r.max_range), goal, params)
        log.append((t, state, ref))
        pose = ref.Xd
        if ref.mode == "arrived":
            break
        t += dt
    return log


@pytest.mark.parametrize("start,goal", [((2.0, 2.0, 0.0), (9.0, 8.0)), ((9.0, 2.0, math.pi / 2), (2.0, 3.0))])
def test_reaches_goal_in_free_space_within_limits(start, goal):
    world = World(11.0, 10.0)
    p = ApfParams()
    dt = 0.05
    log = simulate(world, start, GoalIn(*goal, 0.3), p, dt=dt)
    t_end, last, ref = log[-1]
    assert ref.mode == "arrived", f"not arrived after {t_end} s"
    assert math.dist(ref.Xd[:2], goal) <= 0.3
    assert ref.Xd_dot == (0.0, 0.0, 0.0)
    straight = math.dist(start[:2], goal)
    assert t_end < straight / p.v_max + 30.0  # turning at a_plan and braking cost well under 30 s here
    prev = None
    for _, s, r in log:
        assert abs(r.theta_d_dot) <= p.a_plan + 1e-12  # rad/s
        assert abs(r.Xd_ddot[2]) <= p.alpha_plan + 1e-9  # rad/s²
        assert 0.0 <= s.v <= p.v_max + 1e-12  # m/s
        assert abs(s.v_dot) <= p.accel + 1e-9  # m/s²
        assert r.theta_d_dot == r.Xd_dot[2]
        assert world.clearance(r.Xd[0], r.Xd[1]) > 0
        if prev is not None:  # continuous reference: no jump larger than v_max · dt
            assert math.dist(prev.Xd[:2], r.Xd[:2]) <= p.v_max * dt + 1e-12
            assert abs(r.Xd[2] - prev.Xd[2]) <= p.a_plan * dt + 1e-12
        prev = r


def test_arrival_is_latched_and_new_goal_restarts():
    p = ApfParams()
    world = World(11.0, 10.0)
    log = simulate(world, (2.0, 2.0, 0.0), GoalIn(5.0, 2.0, 0.3), p)
    t, s, ref = log[-1]
    assert ref.mode == "arrived"
    s2, ref2 = step(s, t + 1.0, ref.Xd, CLEAR, GoalIn(5.0, 2.0, 0.3), p)
    assert ref2.mode == "arrived" and ref2.Xd == ref.Xd
    s3, ref3 = step(s2, t + 1.1, ref.Xd, CLEAR, GoalIn(8.0, 2.0, 0.3), p)
    assert ref3.mode == "track" and not s3.arrived


def test_stale_ranges_brake_to_stop_and_no_goal_holds():
    p = ApfParams()
    s = replace(ApfState.at((3.0, 3.0, 0.0), 0.0), v=0.5, omega=0.3)
    t, dt = 0.0, 0.05
    while s.v > 0 or s.omega != 0:
        t += dt
        s, ref = step(s, t, (s.x, s.y, s.theta), None, GoalIn(9.0, 3.0), p)
        assert ref.mode == "stop"
        assert abs(ref.Xd_ddot[2]) <= p.alpha_plan + 1e-9 and abs(s.v_dot) <= p.accel + 1e-9
    # braking from 0.5 m/s at 0.5 m/s² takes 1 s (one step of slack for the discretisation)
    assert t <= 0.5 / p.accel + dt + 1e-9
    s, ref = step(s, t + 0.1, (s.x, s.y, s.theta), CLEAR, None, p)
    assert ref.mode == "hold" and ref.Xd_dot == (0.0, 0.0, 0.0)


def test_first_step_starts_at_rest_at_the_pose():
    s, ref = step(None, 10.0, (1.0, 2.0, 0.5), CLEAR, GoalIn(5.0, 5.0), ApfParams())
    assert isinstance(ref, RefOut) and ref.Xd == (1.0, 2.0, 0.5) and ref.Xd_dot == (0.0, 0.0, 0.0)
    assert ref.mode == "track" and s.t == 10.0
    with pytest.raises(ValueError, match="before the previous step"):
        step(s, 9.0, (1.0, 2.0, 0.5), CLEAR, GoalIn(5.0, 5.0), ApfParams())


def test_plain_tuples_and_default_state_match_the_typed_inputs():
    """Same call shapes as the fuzzy core: tuples for ranges and goal, a default-constructed state."""
    p = ApfParams()
    typed = step(None, 0.0, (1.0, 2.0, 0.3), RangesIn(4.0, 1.2, 0.8, 4.0), GoalIn(6.0, 5.0, 0.3), p)
    plain = step(ApfState(), 0.0, (1.0, 2.0, 0.3), (4.0, 1.2, 0.8), (6.0, 5.0, 0.3), p)
    assert typed == plain
    s, ref = plain
    s, ref = step(s, 0.1, (1.0, 2.0, 0.3), (4.0, 1.2, 0.8), (6.0, 5.0), p)
    assert ref.mode == "track" and ref.speed == s.v > 0
    for bad in ((math.nan, 1.0, 1.0), (1.0, 1.0), (-0.1, 1.0, 1.0)):
        with pytest.raises(ValueError, match="APF ranges"):
            step(s, 0.2, (1.0, 2.0, 0.3), bad, (6.0, 5.0), p)
    with pytest.raises(ValueError, match="APF goal tolerance"):
        step(s, 0.2, (1.0, 2.0, 0.3), (4.0, 4.0, 4.0), (6.0, 5.0, 0.0), p)
    with pytest.raises(ValueError, match="APF pose"):
        step(s, 0.2, (1.0, math.inf, 0.3), (4.0, 4.0, 4.0), (6.0, 5.0), p)


def test_force_directions():
    p = ApfParams()
    goal = GoalIn(10.0, 0.0)
    fx, fy = force((0.0, 0.0, 0.0), CLEAR, goal, p)
    assert (fx, fy) == pytest.approx((p.k_att * p.d_att, 0.0), abs=1e-12)  # conic: constant magnitude
    fx2, _ = force((0.0, 0.0, 0.0), RangesIn(4.0, 0.3, 4.0), goal, p)
    assert fx2 < 0  # a near front echo outweighs the goal: pushed back
    _, fy3 = force((0.0, 0.0, 0.0), RangesIn(0.4, 4.0, 4.0), goal, p)
    assert fy3 < 0  # an echo on the left pushes to the right


def test_local_minimum_is_the_documented_failure():
    """A wall square between robot and goal traps the APF: it stops short, without collision."""
    world = World(14.0, 10.0, (Box((7.0, 5.0), (0.4, 6.0)),))
    p = ApfParams()
    log = simulate(world, (2.0, 5.0, 0.0), GoalIn(12.0, 5.0, 0.3), p, dt=0.1, t_end=60.0)
    _, s, ref = log[-1]
    assert ref.mode == "track"  # never arrives
    assert min(world.clearance(r.Xd[0], r.Xd[1]) for _, _, r in log) > 0
    assert s.x < 7.0 and s.v < 0.05  # stalled in front of the wall


def test_params_validated():
    with pytest.raises(ApfParamsError, match="exceeds the robot's 0.6 m/s"):
        ApfParams(v_max=0.7)
    with pytest.raises(ApfParamsError, match="below a = π/6"):
        ApfParams(a_plan=0.6)
    with pytest.raises(ApfParamsError, match="k_rep must be a positive finite"):
        ApfParams(k_rep=float("nan"))
    with pytest.raises(ApfParamsError, match="unknown APF parameter 'gain'"):
        ApfParams.from_mapping({"gain": 1.0})
    assert ApfParams.from_mapping({"v_max": 0.4}).v_max == 0.4
