"""Random rooms for batch sweeps, and the room checker ("solvable with clearance c").

Definition used everywhere in this project
------------------------------------------
A scene is *solvable with clearance c* when there is a path from the start
position to the goal position along which the robot's footprint (a disc of
radius r) keeps a clearance ≥ c (metres) from every obstacle and wall, i.e.
the footprint centre stays at distance ≥ r + c from every obstacle and wall,
at every point of the path, start and goal included.

`find_path` decides a sufficient version of this on a grid: nodes at
``resolution`` spacing over [0, w] × [0, h] (5 cm by default), 8-connected,
plus the exact start and goal points joined to the grid nodes within two
cells of them. An edge a–b of length L is admitted only when
(f(a) + f(b) − L) / 2 ≥ c, where f is the footprint clearance. f is
1-Lipschitz (an exact distance field minus r), so that bound holds at every
point of the segment: every admitted polyline is certified, not sampled.
The test is conservative by at most about √2 · resolution (7 cm at 5 cm): a
scene whose best path has clearance between c and c + √2 · resolution may be
called unsolvable; a scene called solvable always is.

`generate_rooms(n, seed)` draws 8 × 6 m rooms with 2–6 boxes and discs and
keeps only solvable ones (re-drawing the rest), deterministically per seed:
room i is drawn from its own generator seeded with (seed, i), so a longer
list starts with the shorter one.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from twin.scenario import Scenario
from twin.world import DEFAULT_ROBOT_RADIUS, Box, Circle, World

__all__ = ["find_path", "generate_rooms", "solvable", "DEFAULT_CLEARANCE"]

DEFAULT_CLEARANCE = 0.5  # m, the "solvable with 0.5 m clearance"
_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))  # (di, dj) half of the 8-neighbourhood; edges are undirected


def find_path(
    world: World,
    start_xy,
    goal_xy,
    clearance: float = DEFAULT_CLEARANCE,
    robot_radius: float | None = None,
    resolution: float = 0.05,
) -> np.ndarray | None:
    """Shortest certified grid path (N × 2 array of points in m, start first, goal last), or None.

    Every point of the returned polyline has footprint clearance ≥ `clearance`
    (m) for a footprint of `robot_radius` (m; default the world's). See the
    module docstring for the exact definition and its conservatism.
    """
    if not resolution > 0:
        raise ValueError(f"resolution must be positive, got {resolution!r}")
    r = world.robot_radius if robot_radius is None else float(robot_radius)
    c = float(clearance)
    s = np.asarray(start_xy, dtype=float)[:2]
    g = np.asarray(goal_xy, dtype=float)[:2]
    if world.clearance(*s, radius=r) < c or world.clearance(*g, radius=r) < c:
        return None
    if np.hypot(*(g - s)) <= 1e-12:
        return np.array([s, g])

    nx = int(math.floor(world.width / resolution)) + 1
    ny = int(math.floor(world.height / resolution)) + 1
    xs = np.arange(nx) * resolution
    ys = np.arange(ny) * resolution
    f = world.clearance(xs[None, :], ys[:, None], radius=r)  # (ny, nx)
    ids = np.arange(nx * ny).reshape(ny, nx)

    rows, cols, wts = [], [], []
    for di, dj in _NEIGHBOURS:
        length = resolution * math.hypot(di, dj)
        i0, i1 = max(0, -di), ny - max(0, di)
        j0, j1 = max(0, -dj), nx - max(0, dj)
        fa = f[i0:i1, j0:j1]
        fb = f[i0 + di : i1 + di, j0 + dj : j1 + dj]
        ok = (fa + fb - length) / 2 >= c
        rows.append(ids[i0:i1, j0:j1][ok])
        cols.append(ids[i0 + di : i1 + di, j0 + dj : j1 + dj][ok])
        wts.append(np.full(int(ok.sum()), length))

    # The start and goal join the grid nodes within two cells by the same certified edge test.
    s_id, g_id = nx * ny, nx * ny + 1
    for pid, p in ((s_id, s), (g_id, g)):
        ci, cj = int(round(p[1] / resolution)), int(round(p[0] / resolution))
        ii, jj = np.meshgrid(
            np.arange(max(0, ci - 2), min(ny, ci + 3)),
            np.arange(max(0, cj - 2), min(nx, cj + 3)),
            indexing="ij",
        )
        ii, jj = ii.ravel(), jj.ravel()
        length = np.hypot(xs[jj] - p[0], ys[ii] - p[1])
        fp = world.clearance(p[0], p[1], radius=r)
        ok = (fp + f[ii, jj] - length) / 2 >= c
        rows.append(np.full(int(ok.sum()), pid))
        cols.append(ids[ii, jj][ok])
        wts.append(np.maximum(length[ok], 1e-9))
    # A direct start–goal segment, when certified, covers scenes too small for the grid.
    direct = float(np.hypot(*(g - s)))
    if (world.clearance(*s, radius=r) + world.clearance(*g, radius=r) - direct) / 2 >= c:
        rows.append(np.array([s_id]))
        cols.append(np.array([g_id]))
        wts.append(np.array([direct]))

    n = nx * ny + 2
    graph = coo_matrix(
        (np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    dist, pred = dijkstra(graph, directed=False, indices=s_id, return_predecessors=True)
    if not np.isfinite(dist[g_id]):
        return None
    chain = [g_id]
    while chain[-1] != s_id:
        chain.append(int(pred[chain[-1]]))
    chain.reverse()
    pts = []
    for k in chain:
        if k == s_id:
            pts.append(s)
        elif k == g_id:
            pts.append(g)
        else:
            i, j = divmod(k, nx)
            pts.append(np.array([xs[j], ys[i]]))
    return np.array(pts)


def solvable(
    world: World,
    start_xy,
    goal_xy,
    clearance: float = DEFAULT_CLEARANCE,
    robot_radius: float | None = None,
    resolution: float = 0.05,
) -> bool:
    """True when `find_path` certifies a path with footprint clearance ≥ `clearance` (m)."""
    return find_path(world, start_xy, goal_xy, clearance, robot_radius, resolution) is not None


def _draw_obstacle(rng: np.random.Generator, width: float, height: float):
    cx = rng.uniform(0.5, width - 0.5)
    cy = rng.uniform(0.5, height - 0.5)
    if rng.random() < 0.5:
        return Box((cx, cy), (rng.uniform(0.3, 1.5), rng.uniform(0.3, 1.5)))
    return Circle((cx, cy), rng.uniform(0.2, 0.7))


def _draw_free_point(rng, world: World, margin: float, tries: int = 200):
    for _ in range(tries):
        p = (rng.uniform(0, world.width), rng.uniform(0, world.height))
        if world.clearance(*p) >= margin:
            return p
    return None


def generate_rooms(
    n: int,
    seed: int,
    *,
    width: float = 8.0,
    height: float = 6.0,
    obstacles: tuple[int, int] = (2, 6),
    endpoints: str = "random",
    clearance: float = DEFAULT_CLEARANCE,
    robot_radius: float = DEFAULT_ROBOT_RADIUS,
    min_distance: float = 4.0,
    speed: float = 0.5,
    sensor_noise: float = 0.0,
    time_limit: float = 120.0,
    resolution: float = 0.05,
    max_attempts: int = 1000,
) -> list[Scenario]:
    """`n` random solvable rooms (`Scenario`s named ``room-<seed>-<i>``), deterministic for `seed`.

    Parameters
    ----------
    width, height : room size (m).
    obstacles : inclusive range of the obstacle count; each is a box with sides
        in [0.3, 1.5] m or a disc of radius [0.2, 0.7] m, centred ≥ 0.5 m from the walls.
    endpoints : "random" — start and goal drawn anywhere with footprint
        clearance ≥ `clearance`, at least `min_distance` (m) apart, start
        heading uniform in [−π, π); "fixed" — start (1, 1, heading towards the
        goal), goal (width − 1, height − 1).
    clearance : the clearance (m) for solvability, see the module docstring.
    max_attempts : re-draws allowed per room before giving up (ValueError).

    Each scenario's own `seed` (for sensor noise) is drawn from the room's generator.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n!r}")
    if endpoints not in ("random", "fixed"):
        raise ValueError(f"endpoints must be 'random' or 'fixed', got {endpoints!r}")
    lo, hi = obstacles
    if not 0 <= lo <= hi:
        raise ValueError(f"obstacles must be a range (lo, hi) with 0 <= lo <= hi, got {obstacles!r}")
    rooms = []
    for i in range(n):
        rng = np.random.default_rng([int(seed), i])
        for _ in range(max_attempts):
            count = int(rng.integers(lo, hi + 1))
            obs = tuple(_draw_obstacle(rng, width, height) for _ in range(count))
            world = World(width, height, obs, robot_radius=robot_radius)
            if endpoints == "fixed":
                s, g = (1.0, 1.0), (width - 1.0, height - 1.0)
                if world.clearance(*s) < clearance or world.clearance(*g) < clearance:
                    continue
                heading = math.atan2(g[1] - s[1], g[0] - s[0])
            else:
                s = _draw_free_point(rng, world, clearance)
                g = _draw_free_point(rng, world, clearance)
                heading = float(rng.uniform(-math.pi, math.pi))
                if s is None or g is None or math.dist(s, g) < min_distance:
                    continue
            if not solvable(world, s, g, clearance, robot_radius, resolution):
                continue
            rooms.append(
                Scenario(
                    name=f"room-{seed}-{i:04d}",
                    room=(width, height),
                    start=(float(s[0]), float(s[1]), heading),
                    goal=(float(g[0]), float(g[1])),
                    obstacles=obs,
                    speed=speed,
                    sensor_noise=sensor_noise,
                    seed=int(rng.integers(0, 2**31)),
                    time_limit=time_limit,
                    robot_radius=robot_radius,
                    source=f"generate_rooms(seed={seed})",
                )
            )
            break
        else:
            raise ValueError(
                f"room {i} of seed {seed}: no solvable room in {max_attempts} draws; loosen the parameters"
            )
    return rooms
