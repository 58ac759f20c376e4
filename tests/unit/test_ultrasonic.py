"""Simulated ultrasonic rangers: cones, surface distances, sectors, noise and dropouts."""

import math

import numpy as np
import pytest

from twin.ultrasonic import RangerArray, RangerConfig
from twin.world import Box, Circle, World

R = 0.35  # m, footprint radius
ATOL = 1e-9  # m, noise-free readings are exact ray casts


def front_only(**kw) -> RangerArray:
    return RangerArray((RangerConfig(0.0, "front", **kw),))


def test_surface_distances_in_a_room():
    w = World(10.0, 10.0, robot_radius=R)
    arr = RangerArray.default()
    r = arr.measure(w, 7.0, 5.0, 0.0)
    assert r.d_front == pytest.approx(3.0 - R, abs=ATOL)  # perpendicular ray inside the cone
    # left sonar (+45°, cone 30°..60°): the nearest of its 7 rays, analytically
    angles = np.radians(np.linspace(30, 60, 7))
    expected_left = min(min(3.0 / math.cos(a), 5.0 / math.sin(a)) for a in angles) - R
    assert r.d_left == pytest.approx(min(expected_left, 4.0), abs=ATOL)
    assert r.d_right == pytest.approx(min(expected_left, 4.0), abs=ATOL)  # mirror image
    assert r.max_range == 4.0 and r.dropouts == 0
    far = arr.measure(w, 2.0, 5.0, 0.0)
    assert far.d_front == 4.0  # 7.65 m to the wall: no echo reads max_range


def test_cone_catches_off_axis_obstacle_and_misses_outside():
    # A 0.2 m disc 2 m away; it spans ±5.7° around its bearing. Cone ±15°, rays every 5°.
    big = 40.0
    for bearing_deg, seen in ((12.0, True), (-12.0, True), (25.0, False), (-25.0, False)):
        b = math.radians(bearing_deg)
        w = World(big, big, (Circle((20 + 2 * math.cos(b), 20 + 2 * math.sin(b)), 0.2),), robot_radius=R)
        d = front_only().measure(w, 20.0, 20.0, 0.0).d_front
        if seen:
            # at least the true nearest surface distance, and within the coarse 5° ray spacing of it
            assert 2.0 - 0.2 - R - ATOL <= d <= 2.0 - 0.2 - R + 0.05
        else:
            assert d == 4.0
    # a single-ray ranger misses the off-axis disc that the 7-ray cone catches
    w = World(big, big, (Circle((20 + 2 * math.cos(0.2), 20 + 2 * math.sin(0.2)), 0.2),), robot_radius=R)
    assert front_only(n_rays=1).measure(w, 20.0, 20.0, 0.0).d_front == 4.0


def test_heading_rotates_the_sensors():
    w = World(20.0, 20.0, (Box((10.0, 14.0), (8.0, 1.0)),), robot_radius=R)
    up = RangerArray.default().measure(w, 10.0, 10.0, math.pi / 2)
    assert up.d_front == pytest.approx(3.5 - R, abs=ATOL)
    side = RangerArray.default().measure(w, 10.0, 10.0, 0.0)
    assert side.d_front == 4.0 and side.d_left < 4.0  # the box is now on the left


def test_sector_reports_minimum_of_its_rangers():
    # A 0.2 m disc at bearing 22.5°, 3 m away: it spans 18.7°..26.3°, in the gap between the
    # front (±15°) and left (30°..60°) cones of the three default sonars.
    b = math.radians(22.5)
    w = World(20.0, 20.0, (Circle((10 + 3 * math.cos(b), 10 + 3 * math.sin(b)), 0.2),), robot_radius=R)
    three = RangerArray.default().measure(w, 10.0, 10.0, 0.0)
    assert (three.d_left, three.d_front, three.d_right) == (4.0, 4.0, 4.0)
    # Two rangers per sector fanned over 30°: the front pair points at ±15° and only its +15° one sees
    # the disc (so does the left pair's +30° one); each sector reports the minimum of its pair.
    six = RangerArray.default(per_sector=2, spread=math.radians(30))
    assert len(six.rangers) == 6
    r = six.measure(w, 10.0, 10.0, 0.0)
    assert r.d_front == pytest.approx(3.0 - 0.2 - R, abs=0.05)  # 5° ray spacing
    assert r.d_left == pytest.approx(3.0 - 0.2 - R, abs=0.05) and r.d_right == 4.0
    alone = RangerArray((RangerConfig(-math.radians(15), "front"),)).measure(w, 10.0, 10.0, 0.0)
    assert alone.d_front == 4.0  # the other front ranger alone sees nothing


def test_min_range_and_cap():
    w = World(10.0, 10.0, (Box((5.4, 5.0), (0.4, 2.0)),), robot_radius=R)
    r = front_only(min_range=0.02).measure(w, 5.0, 5.0, 0.0)  # box face 0.2 m from the robot centre
    assert r.d_front == 0.02  # the footprint overlaps the box: reads the blind-zone minimum
    long = RangerArray((RangerConfig(0.0, "front", max_range=8.0),))
    assert long.measure(World(20.0, 20.0), 1.0, 10.0, 0.0).d_front == 5.0  # clipped to [0, 5]


def test_noise_is_seeded_and_has_the_stated_spread():
    w = World(10.0, 10.0, robot_radius=R)
    arr = RangerArray.default(noise_std=0.05)
    a = [arr.measure(w, 7.0, 5.0, 0.0, np.random.default_rng(42)) for _ in range(2)]
    assert a[0] == a[1]
    assert arr.measure(w, 7.0, 5.0, 0.0, np.random.default_rng(43)) != a[0]
    rng = np.random.default_rng(0)
    fronts = np.array([arr.measure(w, 7.0, 5.0, 0.0, rng).d_front for _ in range(2000)])
    assert fronts.mean() == pytest.approx(3.0 - R, abs=0.005)  # 5 standard errors of the mean
    assert fronts.std() == pytest.approx(0.05, rel=0.1)
    with pytest.raises(ValueError, match="needs a random generator"):
        arr.measure(w, 7.0, 5.0, 0.0)


def test_dropouts_are_counted():
    w = World(10.0, 10.0, robot_radius=R)
    r = RangerArray.default(dropout_prob=1.0).measure(w, 7.0, 5.0, 0.0, np.random.default_rng(1))
    assert (r.d_left, r.d_front, r.d_right, r.dropouts) == (4.0, 4.0, 4.0, 3)
    arr = RangerArray.default(dropout_prob=0.3)
    rng = np.random.default_rng(5)
    counts = [arr.measure(w, 7.0, 5.0, 0.0, rng).dropouts for _ in range(2000)]
    assert np.mean(counts) / 3 == pytest.approx(0.3, abs=0.02)  # ≈ 3.5 binomial standard errors


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="sector must be one of"):
        RangerConfig(0.0, "back")
    with pytest.raises(ValueError, match="min_range < max_range"):
        RangerConfig(0.0, "front", min_range=5.0, max_range=4.0)
    with pytest.raises(ValueError, match="dropout_prob"):
        RangerConfig(0.0, "front", dropout_prob=1.5)
    with pytest.raises(ValueError, match="at least one ranger"):
        RangerArray(())


def _reference_measure(arr: RangerArray, world: World, x, y, theta, rng):
    """The array's measurement as the all-numpy code computed it before the scalar rewrite (the oracle)."""
    r = world.robot_radius
    reach = float(arr._max.max()) + r
    hits = world.ray_cast(np.array([[x, y]]), theta + arr._body_angles, reach)  # the general ray path
    cast = np.where(hits < reach, hits - r, np.inf)
    per = np.full(len(arr.rangers), np.inf)
    np.minimum.at(per, arr._owner, cast)
    d = np.clip(per, arr._min, arr._max)
    echo = d < arr._max
    noise = rng.standard_normal(len(d)) * arr._std
    dropped = rng.random(len(d)) < arr._pdrop
    d = np.where(echo, np.clip(d + noise, arr._min, arr._max), d)
    d = np.where(dropped, arr._max, d)
    cap = float(min(arr._max.max(), 5.0))
    sectors = [float(min(d[idx].min(), 5.0)) if len(idx) else cap for idx in arr._sector_idx]
    return (*sectors, cap, int(dropped.sum()))


@pytest.mark.parametrize("per_sector, noise, drop", [(1, 0.0, 0.0), (1, 0.05, 0.0), (3, 0.1, 0.2), (2, 0.0, 0.5)])
def test_measure_is_bit_identical_to_the_numpy_reference(per_sector, noise, drop):
    world = World(8.0, 6.0, (Box((4.0, 3.0), (1.0, 2.0)), Circle((2.0, 1.5), 0.5), Circle((6.5, 4.5), 0.8)),
                  robot_radius=R)
    arr = RangerArray.default(noise_std=noise, dropout_prob=drop, per_sector=per_sector)
    poses = np.random.default_rng(7).uniform([0.2, 0.2, -4.0], [7.8, 5.8, 4.0], size=(200, 3))
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    for x, y, th in poses:
        got = arr.measure(world, x, y, th, rng_a)
        want = _reference_measure(arr, world, x, y, th, rng_b)
        assert (got.d_left, got.d_front, got.d_right, got.max_range, got.dropouts) == want
        assert all(type(v) is float for v in (got.d_left, got.d_front, got.d_right, got.max_range))


def test_left_only_array_reads_the_cap_in_empty_sectors():
    arr = RangerArray((RangerConfig(math.pi / 4, "left", max_range=3.0),))
    r = arr.measure(World(10.0, 10.0, robot_radius=R), 5.0, 5.0, 0.0)
    assert r.d_front == r.d_right == r.max_range == 3.0
