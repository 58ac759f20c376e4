"""Worlds: signed distances, clearance, collisions and exact ray casts (tolerances stated per test)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.world import Box, Circle, World, WorldError

ATOL = 1e-9  # m, analytic answers are exact up to rounding


def sphere_trace(world: World, origin, angle: float, max_range: float) -> float:
    """Independent oracle for the first hit: march along the ray by the (exact) signed distance."""
    ox, oy = origin
    dx, dy = math.cos(angle), math.sin(angle)
    t = 0.0
    for _ in range(10_000):
        d = world.signed_distance(ox + t * dx, oy + t * dy)
        if d < 1e-10 or t >= max_range:
            return min(t, max_range)
        t += d
    raise AssertionError("sphere tracing did not converge")


def test_signed_distance_analytic():
    w = World(8.0, 6.0, (Box((4.0, 3.0), (1.0, 2.0)), Circle((2.0, 2.0), 0.5)))
    assert w.signed_distance(4.0, 3.0) == pytest.approx(-0.5, abs=ATOL)  # box centre: half width inside
    assert w.signed_distance(5.5, 3.0) == pytest.approx(1.0, abs=ATOL)  # 1 m right of the box face
    assert w.signed_distance(5.5, 5.0) == pytest.approx(1.0, abs=ATOL)  # nearest: top wall 1 m, box corner √2
    assert w.signed_distance(2.0, 3.0) == pytest.approx(0.5, abs=ATOL)  # 0.5 above the circle
    assert w.signed_distance(0.2, 4.0) == pytest.approx(0.2, abs=ATOL)  # left wall
    assert w.signed_distance(-0.3, 4.0) == pytest.approx(-0.3, abs=ATOL)  # outside the room
    # box corner: exact Euclidean distance, not the max-norm
    far = World(20.0, 20.0, (Box((10.0, 10.0), (2.0, 2.0)),))
    assert far.signed_distance(14.0, 15.0) == pytest.approx(5.0, abs=ATOL)


def test_clearance_and_collision():
    w = World(8.0, 6.0, (Circle((4.0, 3.0), 1.0),), robot_radius=0.35)
    assert w.clearance(4.0, 5.0) == pytest.approx(1.0 - 0.35, abs=ATOL)
    assert w.clearance(4.0, 4.2) == pytest.approx(0.2 - 0.35, abs=ATOL)
    assert w.collides(4.0, 4.2) and not w.collides(4.0, 5.0)
    assert w.collides(4.0, 4.35)  # touching counts: clearance exactly 0
    assert w.collides(0.3, 1.0)  # footprint crosses the wall
    assert w.clearance(4.0, 5.0, radius=0.5) == pytest.approx(0.5, abs=ATOL)
    xs = np.array([4.0, 4.0, 0.3])
    ys = np.array([5.0, 4.2, 1.0])
    np.testing.assert_array_equal(w.collides(xs, ys), [False, True, True])
    assert w.clearance(xs[:, None], ys[None, :]).shape == (3, 3)


def test_signed_distance_is_1_lipschitz():
    rng = np.random.default_rng(3)
    w = World(8.0, 6.0, (Box((3.0, 2.0), (1.2, 0.7)), Circle((6.0, 4.0), 0.6), Box((2.0, 5.0), (2.0, 0.4))))
    p = rng.uniform([0, 0], [8, 6], size=(2000, 2))
    q = p + rng.normal(scale=0.3, size=p.shape)
    diff = np.abs(w.signed_distance(p[:, 0], p[:, 1]) - w.signed_distance(q[:, 0], q[:, 1]))
    assert np.all(diff <= np.linalg.norm(p - q, axis=1) + 1e-12)


def test_ray_cast_walls_and_cap():
    w = World(8.0, 6.0)
    got = w.ray_cast((4.0, 3.0), np.array([0.0, math.pi / 2, math.pi, -math.pi / 2, math.atan2(3, 4)]), 100.0)
    np.testing.assert_allclose(got, [4.0, 3.0, 4.0, 3.0, 5.0], atol=ATOL)
    assert w.ray_cast((4.0, 3.0), 0.0, 2.5) == pytest.approx(2.5, abs=ATOL)
    assert w.ray_cast((-1.0, 3.0), 0.0, 10.0) == 0.0  # starting outside the room


def test_ray_cast_box_and_circle_analytic():
    w = World(20.0, 20.0, (Box((10.0, 10.0), (2.0, 4.0)), Circle((4.0, 15.0), 1.0)))
    assert w.ray_cast((5.0, 10.0), 0.0, 50.0) == pytest.approx(4.0, abs=ATOL)  # hits x = 9
    assert w.ray_cast((10.0, 2.0), math.pi / 2, 50.0) == pytest.approx(6.0, abs=ATOL)  # hits y = 8
    assert w.ray_cast((5.0, 12.0), 0.0, 50.0) == pytest.approx(4.0, abs=ATOL)  # grazing the top edge y = 12
    assert w.ray_cast((5.0, 12.5), 0.0, 50.0) == pytest.approx(15.0, abs=ATOL)  # passes above, hits the wall
    assert w.ray_cast((10.0, 10.0), 1.0, 50.0) == 0.0  # starting inside the box
    assert w.ray_cast((4.0, 10.0), math.pi / 2, 50.0) == pytest.approx(4.0, abs=ATOL)  # circle bottom y = 14
    assert w.ray_cast((4.0, 18.0), math.pi / 2, 50.0) == pytest.approx(2.0, abs=ATOL)  # circle behind: wall
    # tangent to the circle at x = 5: a touching ray hits at the tangent point
    assert w.ray_cast((5.0, 10.0), math.pi / 2, 50.0) == pytest.approx(5.0, abs=1e-6)


def test_ray_cast_vectorised_origins():
    w = World(8.0, 6.0, (Circle((4.0, 3.0), 1.0),))
    origins = np.array([[1.0, 3.0], [7.0, 3.0], [4.0, 0.5]])
    angles = np.array([0.0, math.pi, math.pi / 2])
    np.testing.assert_allclose(w.ray_cast(origins, angles, 10.0), [2.0, 2.0, 1.5], atol=ATOL)
    fan = w.ray_cast((1.0, 3.0), np.linspace(-1, 1, 11), 10.0)
    assert fan.shape == (11,)


@settings(max_examples=150, deadline=None)
@given(
    cx=st.floats(3.0, 17.0),
    cy=st.floats(3.0, 17.0),
    w=st.floats(0.2, 3.0),
    h=st.floats(0.2, 3.0),
    ox=st.floats(0.5, 19.5),
    oy=st.floats(0.5, 19.5),
    angle=st.floats(-math.pi, math.pi),
)
def test_ray_cast_box_matches_sphere_tracing(cx, cy, w, h, ox, oy, angle):
    world = World(20.0, 20.0, (Box((cx, cy), (w, h)),))
    if world.signed_distance(ox, oy) < 1e-3:
        return  # origin inside or on the box: covered by the analytic test
    got = world.ray_cast((ox, oy), angle, 30.0)
    assert got == pytest.approx(sphere_trace(world, (ox, oy), angle, 30.0), abs=1e-6)


@settings(max_examples=150, deadline=None)
@given(
    cx=st.floats(3.0, 17.0),
    cy=st.floats(3.0, 17.0),
    r=st.floats(0.1, 2.5),
    dist=st.floats(0.05, 8.0),
    bearing=st.floats(-math.pi, math.pi),
    aim=st.floats(-0.9, 0.9),
)
def test_ray_cast_circle_exact(cx, cy, r, dist, bearing, aim):
    """A ray from distance D + r off the centre, aimed `aim` × the tangent angle off-centre: closed form."""
    world = World(20.0, 20.0, (Circle((cx, cy), r),))
    ox, oy = cx + (r + dist) * math.cos(bearing), cy + (r + dist) * math.sin(bearing)
    if not (0 < ox < 20 and 0 < oy < 20):
        return
    half = math.asin(r / (r + dist))  # tangent half-angle seen from the origin
    off = aim * half
    angle = bearing + math.pi + off
    # law of cosines: |o + t u − c| = r with |o − c| = R, angle `off` between u and c − o
    big_r = r + dist
    expected = big_r * math.cos(off) - math.sqrt(r * r - (big_r * math.sin(off)) ** 2)
    expected = min(expected, sphere_trace(World(20.0, 20.0), (ox, oy), angle, 30.0))  # a wall may come first
    assert world.ray_cast((ox, oy), angle, 30.0) == pytest.approx(expected, abs=1e-7)


def test_invalid_geometry_rejected():
    with pytest.raises(WorldError, match="box size must be positive"):
        Box((1.0, 1.0), (0.0, 1.0))
    with pytest.raises(WorldError, match="circle radius"):
        Circle((1.0, 1.0), -0.1)
    with pytest.raises(WorldError, match="finite"):
        Box((math.nan, 1.0), (1.0, 1.0))
    with pytest.raises(WorldError, match="room size"):
        World(0.0, 5.0)
    with pytest.raises(WorldError, match="max_range"):
        World(5.0, 5.0).ray_cast((1.0, 1.0), 0.0, 0.0)
    assert issubclass(WorldError, ValueError)


def _random_world(rng: np.random.Generator) -> World:
    boxes = [Box((float(rng.uniform(0, 10)), float(rng.uniform(0, 8))), (float(rng.uniform(0.2, 3)),
                                                                          float(rng.uniform(0.2, 3))))
             for _ in range(int(rng.integers(0, 5)))]
    circles = [Circle((float(rng.uniform(0, 10)), float(rng.uniform(0, 8))), float(rng.uniform(0.1, 1.5)))
               for _ in range(int(rng.integers(0, 5)))]
    return World(10.0, 8.0, tuple(boxes + circles))


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_ray_fan_fast_path_is_bit_identical_to_the_general_path(seed):
    """A fan from one point (the sonars' call) takes `World._fan`; an (1, 2) origin the general path."""
    rng = np.random.default_rng(seed)
    world = _random_world(rng)
    # Inside the room (sometimes inside an obstacle), outside it, and on its edges.
    ox, oy = rng.choice([rng.uniform(-1, 11), rng.uniform(0, 10), 0.0, 10.0]), rng.uniform(-1, 9)
    angles = float(rng.uniform(-10, 10)) + np.linspace(-0.3, 0.3, int(rng.integers(1, 22)))
    reach = float(rng.uniform(0.5, 15))
    fast = world.ray_cast((ox, oy), angles, reach)
    general = world.ray_cast(np.array([[ox, oy]]), angles, reach)
    assert fast.shape == general.shape == angles.shape
    np.testing.assert_array_equal(fast, general)


def test_axis_parallel_fan_uses_the_general_path():
    w = World(10.0, 6.0, (Box((5.0, 3.0), (2.0, 2.0)),))
    got = w.ray_cast((1.0, 3.0), np.array([0.0, math.pi / 2, 0.1]), 20.0)
    np.testing.assert_allclose(got[:2], [3.0, 3.0], atol=ATOL)
    np.testing.assert_array_equal(got, w.ray_cast(np.array([[1.0, 3.0]]), np.array([0.0, math.pi / 2, 0.1]), 20.0))
