"""Simulated ultrasonic rangers (pure numpy): what the three sonar sectors read in a `World`.

Model
-----
Each ranger is mounted at an angle (rad, counter-clockwise from the robot's
heading) and belongs to a sector ("left", "front", "right"). Its echo is the
nearest surface inside its beam cone, approximated by `n_rays` rays spread
evenly across the cone's full width and taking the minimum. Rays are cast from
the robot's centre and the footprint radius is subtracted, so a reading is the
distance (m) from the robot's SURFACE to the echo (docs/fuzzy.md).

A raw distance below `min_range` reads `min_range` (the transducer's blind
zone is reported as "as near as I can tell", which is the safe side for a
planner); no echo within `max_range` reads `max_range`. Gaussian noise
(std `noise_std`, m) is added to echoes only, then the reading is clipped to
[min_range, max_range]. With probability `dropout_prob` a ranger misses its
echo altogether: it reads `max_range` and is counted in `Reading.dropouts`.
A sector reports the minimum of its rangers; a sector without rangers reads
the array's largest `max_range`. Readings are finally clipped to [0, 5] m as
the Ranges message convention demands.

The random stream is the caller's `numpy.random.Generator`; every call draws
the same number of variates whatever the outcome, so a seeded run is repeatable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.world import World

__all__ = ["RangerConfig", "RangerArray", "Reading", "SECTORS", "DEFAULT_RATE_HZ"]

SECTORS = ("left", "front", "right")
DEFAULT_RATE_HZ = 20.0  # Hz, the sense/ranges publication rate
READING_CAP = 5.0  # m, docs/fuzzy.md clips distances to [0, 5]


@dataclass(frozen=True)
class RangerConfig:
    """One ultrasonic ranger.

    angle : mounting angle (rad) relative to the robot heading, positive to the left.
    sector : "left", "front" or "right".
    cone : full beam width (rad), default 30°.
    min_range, max_range : measurement limits (m) from the robot's surface.
    n_rays : rays cast across the cone (≥ 1; 1 casts only the axis).
    noise_std : Gaussian range noise (m, standard deviation).
    dropout_prob : probability per measurement of a missed echo.
    """

    angle: float
    sector: str
    cone: float = math.radians(30.0)
    min_range: float = 0.02
    max_range: float = 4.0
    n_rays: int = 7
    noise_std: float = 0.0
    dropout_prob: float = 0.0

    def __post_init__(self):
        if self.sector not in SECTORS:
            raise ValueError(f"ranger sector must be one of {', '.join(SECTORS)}, got {self.sector!r}")
        for name in ("angle", "cone", "min_range", "max_range", "noise_std", "dropout_prob"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ranger {name} must be finite, got {getattr(self, name)!r}")
        if not 0 <= self.cone < math.pi:
            raise ValueError(f"ranger cone must be in [0, π) rad, got {self.cone!r}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(
                "ranger range limits need 0 <= min_range < max_range, "
                f"got {self.min_range!r}, {self.max_range!r}"
            )
        if not isinstance(self.n_rays, int) or self.n_rays < 1:
            raise ValueError(f"ranger n_rays must be an integer >= 1, got {self.n_rays!r}")
        if self.noise_std < 0:
            raise ValueError(f"ranger noise_std must be >= 0 m, got {self.noise_std!r}")
        if not 0 <= self.dropout_prob <= 1:
            raise ValueError(f"ranger dropout_prob must be in [0, 1], got {self.dropout_prob!r}")

    def ray_offsets(self) -> np.ndarray:
        """Ray directions (rad) relative to the mounting axis, evenly spread over the full cone."""
        if self.n_rays == 1:
            return np.zeros(1)
        return np.linspace(-self.cone / 2, self.cone / 2, self.n_rays)


@dataclass(frozen=True)
class Reading:
    """Sector distances (m, from the robot's surface), their cap (m) and the dropout count of one reading."""

    d_left: float
    d_front: float
    d_right: float
    max_range: float
    dropouts: int = 0


@dataclass(frozen=True)
class RangerArray:
    """A set of rangers measured together at `rate_hz` (Hz; the node's schedule, informative here)."""

    rangers: tuple[RangerConfig, ...]
    rate_hz: float = DEFAULT_RATE_HZ

    def __post_init__(self):
        rangers = tuple(self.rangers)
        if not rangers:
            raise ValueError("a ranger array needs at least one ranger")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"ranger rate must be a positive number of Hz, got {self.rate_hz!r}")
        object.__setattr__(self, "rangers", rangers)
        # Flattened ray table, built once: ranger index and body-frame angle of every ray.
        owner = np.concatenate([np.full(r.n_rays, k) for k, r in enumerate(rangers)])
        body = np.concatenate([r.angle + r.ray_offsets() for r in rangers])
        object.__setattr__(self, "_owner", owner)
        object.__setattr__(self, "_body_angles", body)
        object.__setattr__(self, "_max", np.array([r.max_range for r in rangers]))
        object.__setattr__(self, "_min", np.array([r.min_range for r in rangers]))
        object.__setattr__(self, "_std", np.array([r.noise_std for r in rangers]))
        object.__setattr__(self, "_pdrop", np.array([r.dropout_prob for r in rangers]))
        object.__setattr__(
            self,
            "_sector_idx",
            tuple(np.array([k for k, r in enumerate(rangers) if r.sector == s]) for s in SECTORS),
        )
        # The same tables as Python scalars for `measure`'s per-ranger arithmetic (3 values: a
        # Python loop is cheaper than a dozen numpy calls), and the ray groups' first indices.
        object.__setattr__(self, "_starts", np.cumsum([0] + [r.n_rays for r in rangers[:-1]]))
        object.__setattr__(self, "_reach_extra", float(self._max.max()))
        object.__setattr__(self, "_limits", tuple((r.min_range, r.max_range) for r in rangers))
        object.__setattr__(self, "_noisy", bool(np.any(self._std > 0) or np.any(self._pdrop > 0)))
        object.__setattr__(self, "_sector_lists",
                           tuple(tuple(int(k) for k in idx) for idx in self._sector_idx))
        object.__setattr__(self, "_cap", float(min(self._max.max(), READING_CAP)))

    @classmethod
    def default(
        cls,
        noise_std: float = 0.0,
        dropout_prob: float = 0.0,
        per_sector: int = 1,
        spread: float = math.radians(15.0),
        **ranger_kwargs,
    ) -> RangerArray:
        """The paper's three sonars (left +45°, front 0°, right −45°), optionally `per_sector` per sector.

        With more than one ranger per sector they fan out over `spread` (rad,
        total) around the sector's axis; `ranger_kwargs` go to every `RangerConfig`.
        """
        if not isinstance(per_sector, int) or per_sector < 1:
            raise ValueError(f"per_sector must be an integer >= 1, got {per_sector!r}")
        offsets = [0.0] if per_sector == 1 else list(np.linspace(-spread / 2, spread / 2, per_sector))
        rangers = [
            RangerConfig(
                axis + float(o), sector, noise_std=noise_std, dropout_prob=dropout_prob, **ranger_kwargs
            )
            for sector, axis in (("left", math.pi / 4), ("front", 0.0), ("right", -math.pi / 4))
            for o in offsets
        ]
        return cls(tuple(rangers))

    @property
    def max_range(self) -> float:
        """Largest max_range of the array (m), capped at 5 m."""
        return self._cap

    def raw(self, world: World, x: float, y: float, theta: float) -> np.ndarray:
        """Noise-free surface distance (m) per ranger: the cone minimum clipped to [min_range, max_range]."""
        r = world.robot_radius
        reach = self._reach_extra + r
        hits = world.ray_cast((x, y), theta + self._body_angles, reach)
        # A ray that reached the cap saw nothing; keep "no echo" exact instead of (max + r) − r.
        cast = np.where(hits < reach, hits - r, np.inf)
        per = np.minimum.reduceat(cast, self._starts)  # each ranger's rays are contiguous
        return np.clip(per, self._min, self._max)

    def measure(
        self, world: World, x: float, y: float, theta: float, rng: np.random.Generator | None = None
    ) -> Reading:
        """One measurement at pose (x, y, θ) (m, m, rad).

        `rng` is required when any ranger has noise or dropouts; without it the reading is noise-free.
        """
        d = self.raw(world, x, y, theta).tolist()
        n = len(d)
        dropouts = 0
        if rng is not None:
            # Drawn whatever the outcome (n normals, then n uniforms), so a seeded run repeats.
            noise = (rng.standard_normal(n) * self._std).tolist()
            dropped = (rng.random(n) < self._pdrop).tolist()
            for k, ((lo, hi), v, e, drop) in enumerate(zip(self._limits, d, noise, dropped, strict=True)):
                if drop:
                    d[k] = hi
                    dropouts += 1
                elif v < hi:  # an echo: noise, then clipped as np.clip does (max, then min)
                    v = v + e
                    v = lo if v < lo else v
                    d[k] = hi if v > hi else v
        elif self._noisy:
            raise ValueError("a ranger array with noise or dropouts needs a random generator (rng)")
        cap = self._cap
        sectors = [min(min(d[k] for k in idx), READING_CAP) if idx else cap for idx in self._sector_lists]
        return Reading(sectors[0], sectors[1], sectors[2], cap, dropouts)
