"""Room checker and random room generator."""

import math

import numpy as np
import pytest

from twin.rooms import find_path, generate_rooms, solvable
from twin.world import Box, Circle, World


def door_world(door: float) -> World:
    """A 10 × 6 m room cut at x = 5 by a 0.2 m wall with a door of width `door` (m) centred at y = 3."""
    lo, hi = 3.0 - door / 2, 3.0 + door / 2
    return World(10.0, 6.0, (Box((5.0, lo / 2), (0.2, lo)), Box((5.0, (6.0 + hi) / 2), (0.2, 6.0 - hi))))


def sampled_min_clearance(world: World, path: np.ndarray, step: float = 0.01) -> float:
    pts = [path[0]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * k / n for k in range(1, n + 1))
    pts = np.array(pts)
    return float(world.clearance(pts[:, 0], pts[:, 1]).min())


def test_door_threshold():
    # A door needs 2 (r + c) = 1.7 m for r = 0.35 m and c = 0.5 m; the grid test may lose up to
    # √2 · resolution, but the door's centre line y = 3 lies on the 5 cm grid here.
    assert solvable(door_world(1.8), (2.0, 3.0), (8.0, 3.0), clearance=0.5, robot_radius=0.35)
    assert not solvable(door_world(1.68), (2.0, 3.0), (8.0, 3.0), clearance=0.5, robot_radius=0.35)
    # the same door is fine for a smaller clearance
    assert solvable(door_world(1.68), (2.0, 3.0), (8.0, 3.0), clearance=0.3, robot_radius=0.35)


def test_path_is_certified_and_shortest_ish():
    w = World(8.0, 6.0, (Circle((4.0, 3.0), 1.0), Box((2.0, 4.5), (1.0, 1.0))))
    path = find_path(w, (1.0, 3.0), (7.0, 3.0), clearance=0.5)
    assert path is not None
    np.testing.assert_allclose(path[[0, -1]], [[1.0, 3.0], [7.0, 3.0]], atol=1e-12)
    assert sampled_min_clearance(w, path) >= 0.5 - 1e-9  # m
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    # Around a disc inflated to 1.85 m: the detour is < 9 m (straight line 6 m, semicircle bound ≈ 8.6 m).
    assert 6.0 < length < 9.0


def test_endpoint_clearance_required():
    w = World(8.0, 6.0)
    assert not solvable(w, (0.6, 3.0), (7.0, 3.0), clearance=0.5)  # start only 0.25 m from the wall
    assert solvable(w, (0.6, 3.0), (7.0, 3.0), clearance=0.2)
    path = find_path(w, (2.0, 3.0), (2.0, 3.0))
    assert path is not None and len(path) == 2


def test_generator_deterministic_and_valid():
    a = generate_rooms(8, seed=11)
    b = generate_rooms(8, seed=11)
    assert a == b
    assert generate_rooms(3, seed=11) == a[:3]  # room i depends only on (seed, i)
    assert generate_rooms(3, seed=12) != a[:3]
    for s in a:
        assert s.room == (8.0, 6.0)
        assert 2 <= len(s.obstacles) <= 6
        assert math.dist(s.start[:2], s.goal) >= 4.0
        w = s.world()
        assert w.clearance(*s.start[:2]) >= 0.5 and w.clearance(*s.goal) >= 0.5
        path = find_path(w, s.start[:2], s.goal, clearance=0.5)
        assert path is not None and sampled_min_clearance(w, path) >= 0.5 - 1e-9
        assert -math.pi <= s.start[2] < math.pi
    assert len({s.name for s in a}) == len(a)


def test_generator_fixed_endpoints_and_options():
    rooms = generate_rooms(4, seed=2, endpoints="fixed", obstacles=(3, 3), sensor_noise=0.01)
    for s in rooms:
        assert s.start[:2] == (1.0, 1.0) and s.goal == (7.0, 5.0)
        assert s.start[2] == pytest.approx(math.atan2(4.0, 6.0), abs=1e-12)
        assert len(s.obstacles) == 3 and s.sensor_noise == 0.01
    with pytest.raises(ValueError, match="endpoints must be"):
        generate_rooms(1, seed=0, endpoints="corner")
    with pytest.raises(ValueError, match="obstacles must be a range"):
        generate_rooms(1, seed=0, obstacles=(4, 2))
