"""Value types shared by the planner cores (fuzzy in `core.py`, APF in `apf.py`).

Both cores expose the same pure step function::

    step(state, t_s, pose, ranges, goal, params) -> (state, RefOut)

with `t_s` the run's clock in seconds, `pose` = (x, y, θ) in (m, m, rad) with
θ counter-clockwise from +x, `ranges` the sector distances (D_L, D_F, D_R) in
m (or None when stale) and `goal` = (x, y, tolerance) in m (or None when no
goal is set). `RangesIn` and `GoalIn` are named tuples of exactly those, so
plain tuples and these types are interchangeable (RangesIn adds max_range as
a fourth field; a core that wants three values takes ``r[:3]``).
Planner-specific state and parameters are each core's own types.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

__all__ = ["GoalIn", "MODES", "Pose", "RangesIn", "RefOut"]

MODES = ("track", "arrived", "stop", "hold")
"""Reference modes, as in the `plan/reference` message: following a plan; at rest at the goal;
a controlled stop (stale or missing inputs); at rest with no goal."""

Pose = tuple[float, float, float]
"""(x, y, θ) in m, m, rad."""


class RangesIn(NamedTuple):
    """Sector distances (m) from the robot's surface to the nearest echo; `max_range` (m) means no echo."""

    d_left: float
    d_front: float
    d_right: float
    max_range: float = 4.0


class GoalIn(NamedTuple):
    """Goal position (m) and the arrival tolerance (m) on the distance to it."""

    x: float
    y: float
    tolerance: float = 0.3


@dataclass(frozen=True)
class RefOut:
    """One reference sample for the controller.

    Xd [m, m, rad], Xd_dot [m/s, m/s, rad/s], Xd_ddot [m/s², m/s², rad/s²];
    `mode` is one of `MODES`; `theta_d_dot` (rad/s) repeats Xd_dot[2] for
    the monitor's |θ̇_d| statistics; `speed` (m/s) is the reference's speed
    along θ_d.
    """

    Xd: tuple[float, float, float]
    Xd_dot: tuple[float, float, float]
    Xd_ddot: tuple[float, float, float]
    mode: str
    theta_d_dot: float
    speed: float = 0.0
