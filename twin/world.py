"""Planar worlds for the twin: a rectangular room with box and circle obstacles.

Geometry only (pure numpy): signed distances, footprint clearance and exact ray
casts. All lengths are metres and angles radians, counter-clockwise from +x.

The room's walls bound [0, width] × [0, height]; obstacles may overlap each
other and the walls. The robot's footprint is a disc of radius `robot_radius`
(0.35 m by default) centred on the robot's position.

Every query is vectorised: `x`, `y` (and ray `angles`) may be scalars or
arrays of any broadcastable shape; scalar inputs give Python floats back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Box", "Circle", "Obstacle", "World", "WorldError", "DEFAULT_ROBOT_RADIUS"]

DEFAULT_ROBOT_RADIUS = 0.35  # m, footprint of the cushion robot (wheel base l = 0.45 m plus bumper)


class WorldError(ValueError):
    """A world or an obstacle with impossible geometry (non-finite, non-positive size)."""


def _finite_pair(value, what: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise WorldError(f"{what} must be a pair of numbers, got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise WorldError(f"{what} must be finite, got {value!r}")
    return a, b


@dataclass(frozen=True)
class Box:
    """Axis-aligned rectangle: `center` (x, y) in m, `size` (width along x, height along y) in m."""

    center: tuple[float, float]
    size: tuple[float, float]

    def __post_init__(self):
        object.__setattr__(self, "center", _finite_pair(self.center, "box center"))
        size = _finite_pair(self.size, "box size")
        if size[0] <= 0 or size[1] <= 0:
            raise WorldError(f"box size must be positive, got {size!r}")
        object.__setattr__(self, "size", size)

    @property
    def lo(self) -> tuple[float, float]:
        """Lower-left corner (m)."""
        return (self.center[0] - self.size[0] / 2, self.center[1] - self.size[1] / 2)

    @property
    def hi(self) -> tuple[float, float]:
        """Upper-right corner (m)."""
        return (self.center[0] + self.size[0] / 2, self.center[1] + self.size[1] / 2)


@dataclass(frozen=True)
class Circle:
    """Disc obstacle: `center` (x, y) in m, `radius` in m."""

    center: tuple[float, float]
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "center", _finite_pair(self.center, "circle center"))
        r = float(self.radius)
        if not math.isfinite(r) or r <= 0:
            raise WorldError(f"circle radius must be positive and finite, got {self.radius!r}")
        object.__setattr__(self, "radius", r)


Obstacle = Box | Circle


def _out(values: np.ndarray, scalar: bool):
    return float(values) if scalar else values


@dataclass(frozen=True)
class World:
    """A room [0, width] × [0, height] (m) with obstacles and a disc robot footprint.

    Attributes
    ----------
    width, height : room size in m (> 0).
    obstacles : tuple of `Box` / `Circle`.
    robot_radius : footprint radius in m (> 0), used by `clearance` and `collides`.
    """

    width: float
    height: float
    obstacles: tuple[Obstacle, ...] = ()
    robot_radius: float = DEFAULT_ROBOT_RADIUS
    # Packed obstacle arrays for vectorised queries (derived, not part of equality).
    _box_lo: np.ndarray = field(init=False, repr=False, compare=False)
    _box_hi: np.ndarray = field(init=False, repr=False, compare=False)
    _circ: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        w, h = float(self.width), float(self.height)
        if not (math.isfinite(w) and math.isfinite(h)) or w <= 0 or h <= 0:
            raise WorldError(f"room size must be positive and finite, got {self.width!r} × {self.height!r}")
        r = float(self.robot_radius)
        if not math.isfinite(r) or r <= 0:
            raise WorldError(f"robot radius must be positive and finite, got {self.robot_radius!r}")
        obs = tuple(self.obstacles)
        for o in obs:
            if not isinstance(o, Box | Circle):
                raise WorldError(f"obstacles must be Box or Circle, got {type(o).__name__}")
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        object.__setattr__(self, "robot_radius", r)
        object.__setattr__(self, "obstacles", obs)
        boxes = [o for o in obs if isinstance(o, Box)]
        circles = [o for o in obs if isinstance(o, Circle)]
        object.__setattr__(self, "_box_lo", np.array([b.lo for b in boxes], dtype=float).reshape(-1, 2))
        object.__setattr__(self, "_box_hi", np.array([b.hi for b in boxes], dtype=float).reshape(-1, 2))
        object.__setattr__(
            self, "_circ", np.array([(*c.center, c.radius) for c in circles], dtype=float).reshape(-1, 3)
        )

    # ------------------------------------------------------------------ distances

    def signed_distance(self, x, y):
        """Signed distance (m) from the point (x, y) to the nearest obstacle or wall surface.

        Positive in free space, negative inside an obstacle or outside the room.
        Exact (a true Euclidean distance field, hence 1-Lipschitz), which the
        room checker in `twin.rooms` relies on.
        """
        scalar = np.ndim(x) == 0 and np.ndim(y) == 0
        px, py = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        # Inside the room the nearest wall is the nearest side; outside, this is
        # minus the distance past the violated side(s), which is the signed sense we want.
        d = np.minimum(np.minimum(px, self.width - px), np.minimum(py, self.height - py))
        if len(self._box_lo):
            c = (self._box_lo + self._box_hi) / 2
            half = (self._box_hi - self._box_lo) / 2
            qx = np.abs(px[..., None] - c[:, 0]) - half[:, 0]
            qy = np.abs(py[..., None] - c[:, 1]) - half[:, 1]
            outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
            inside = np.minimum(np.maximum(qx, qy), 0.0)
            d = np.minimum(d, (outside + inside).min(axis=-1))
        if len(self._circ):
            dc = (
                np.hypot(px[..., None] - self._circ[:, 0], py[..., None] - self._circ[:, 1])
                - self._circ[:, 2]
            )
            d = np.minimum(d, dc.min(axis=-1))
        return _out(d, scalar)

    def clearance(self, x, y, radius: float | None = None):
        """Distance (m) from the footprint's edge to the nearest obstacle or wall.

        `radius` overrides the footprint radius (m). Negative when the
        footprint penetrates an obstacle or a wall.
        """
        r = self.robot_radius if radius is None else float(radius)
        return self.signed_distance(x, y) - r

    def collides(self, x, y, radius: float | None = None):
        """True where the footprint touches or penetrates an obstacle or a wall (clearance ≤ 0)."""
        c = self.clearance(x, y, radius)
        return bool(c <= 0.0) if np.ndim(c) == 0 else c <= 0.0

    # ------------------------------------------------------------------ ray casts

    def ray_cast(self, origin, angles, max_range: float):
        """Distance (m) along each ray to the first obstacle or wall surface, capped at `max_range`.

        Parameters
        ----------
        origin : (x, y) in m, or an array (..., 2) broadcast against `angles`.
        angles : ray directions in rad (world frame), scalar or array.
        max_range : cap in m (> 0).

        Exact analytic intersections: slab method for boxes, the quadratic for
        circles, and the room's walls seen from inside. A ray starting inside
        an obstacle or outside the room returns 0.
        """
        if not (max_range > 0):
            raise WorldError(f"max_range must be positive, got {max_range!r}")
        scalar = np.ndim(angles) == 0 and np.ndim(origin) == 1
        o = np.asarray(origin, dtype=float)
        ang = np.asarray(angles, dtype=float)
        if o.shape == (2,) and ang.ndim == 1:
            dx, dy = np.cos(ang), np.sin(ang)
            # The sonars' case; an axis-parallel ray (a component exactly 0) takes the general path.
            # One of |cos|, |sin| is >= 0.7, so the product is 0 only when a component is.
            if (dx * dy).all():
                return self._fan(float(o[0]), float(o[1]), dx, dy, float(max_range))
        ox, oy, ang = np.broadcast_arrays(o[..., 0], o[..., 1], ang)
        dx, dy = np.cos(ang), np.sin(ang)
        t = np.full(ang.shape, float(max_range))

        t = np.minimum(t, self._walls(ox, oy, dx, dy))
        if len(self._box_lo):
            t = np.minimum(t, self._boxes(ox, oy, dx, dy).min(axis=-1))
        if len(self._circ):
            t = np.minimum(t, self._circles(ox, oy, dx, dy).min(axis=-1))
        return _out(np.maximum(t, 0.0), scalar)

    def _fan(self, ox: float, oy: float, dx: np.ndarray, dy: np.ndarray, max_range: float) -> np.ndarray:
        """`ray_cast` of a fan of rays (directions dx, dy, no component 0) from one point (ox, oy).

        The general path's formulas on the same operands, so the same bits, in about a third
        of its numpy calls: what depends only on the origin is computed once per obstacle
        instead of once per ray, and no component is 0, so no division needs guarding.
        """
        if not (0.0 <= ox <= self.width and 0.0 <= oy <= self.height):
            return np.zeros(dx.shape)  # outside the room: the general path's 0
        tx = np.where(dx > 0, self.width - ox, -ox) / dx
        ty = np.where(dy > 0, self.height - oy, -oy) / dy
        t = np.minimum(np.minimum(tx, ty), max_range)
        if len(self._box_lo):
            dxc, dyc = dx[:, None], dy[:, None]
            t1, t2 = (self._box_lo[:, 0] - ox) / dxc, (self._box_hi[:, 0] - ox) / dxc
            u1, u2 = (self._box_lo[:, 1] - oy) / dyc, (self._box_hi[:, 1] - oy) / dyc
            tmin = np.maximum(np.maximum(np.minimum(t1, t2), np.minimum(u1, u2)), 0.0)
            tmax = np.minimum(np.maximum(t1, t2), np.maximum(u1, u2))
            t = np.minimum(t, np.where(tmax >= tmin, tmin, np.inf).min(axis=1))
        if len(self._circ):
            cx, cy, r = self._circ[:, 0], self._circ[:, 1], self._circ[:, 2]
            mx, my = ox - cx, oy - cy
            b = mx * dx[:, None] + my * dy[:, None]
            disc = b * b - (mx * mx + my * my - r * r)
            root = np.sqrt(np.maximum(disc, 0.0))
            hit = (disc >= 0) & (root - b >= 0)
            t = np.minimum(t, np.where(hit, np.maximum(-b - root, 0.0), np.inf).min(axis=1))
        return np.maximum(t, 0.0)

    def _walls(self, ox, oy, dx, dy) -> np.ndarray:
        inside = (ox >= 0) & (ox <= self.width) & (oy >= 0) & (oy <= self.height)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # Exit distance through the wall the ray points at; a zero
            # component never reaches the walls of that axis.
            tx = np.where(dx > 0, (self.width - ox) / dx, np.where(dx < 0, -ox / dx, np.inf))
            ty = np.where(dy > 0, (self.height - oy) / dy, np.where(dy < 0, -oy / dy, np.inf))
        return np.where(inside, np.minimum(tx, ty), 0.0)

    def _boxes(self, ox, oy, dx, dy) -> np.ndarray:
        """Entry distance to each box (..., n_boxes); inf when missed, 0 when starting inside."""
        lo, hi = self._box_lo, self._box_hi
        tmin = np.zeros(ox.shape + (len(lo),))
        tmax = np.full(ox.shape + (len(lo),), np.inf)
        for k, (o, d) in enumerate(((ox, dx), (oy, dy))):
            o, d = o[..., None], d[..., None]
            parallel = d == 0.0
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                t1 = (lo[:, k] - o) / d
                t2 = (hi[:, k] - o) / d
            near = np.where(parallel, -np.inf, np.minimum(t1, t2))
            far = np.where(parallel, np.inf, np.maximum(t1, t2))
            # A ray parallel to a slab stays in it forever or never enters it.
            outside_slab = parallel & ((o < lo[:, k]) | (o > hi[:, k]))
            far = np.where(outside_slab, -np.inf, far)
            tmin = np.maximum(tmin, near)
            tmax = np.minimum(tmax, far)
        return np.where(tmax >= tmin, tmin, np.inf)

    def _circles(self, ox, oy, dx, dy) -> np.ndarray:
        """Entry distance to each circle (..., n_circles); inf when missed, 0 when starting inside."""
        cx, cy, r = self._circ[:, 0], self._circ[:, 1], self._circ[:, 2]
        mx, my = ox[..., None] - cx, oy[..., None] - cy
        b = mx * dx[..., None] + my * dy[..., None]
        c = mx * mx + my * my - r * r
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        t_in, t_out = -b - root, -b + root
        hit = (disc >= 0) & (t_out >= 0)
        return np.where(hit, np.maximum(t_in, 0.0), np.inf)
