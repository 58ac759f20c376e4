"""One interface over the planner cores, chosen by name: `fuzzy` (the paper's) or `apf` (the baseline).

Both cores are pure step functions with their own state and parameters;
this adapter holds the state and converts the common inputs (pose, the
three sector ranges or None when stale, the goal or None) into each core's
types, so the node and the batch simulator never special-case a planner.
"""

from __future__ import annotations

from typing import Any

PLANNERS = ("fuzzy", "apf")


class Planner:
    """A planner instance: `step(t_s, pose, ranges, goal) -> RefOut` (Xd, Xd_dot, Xd_ddot, mode, theta_d_dot).

    pose = (x m, y m, θ rad); ranges = (D_L, D_F, D_R) m with `max_range` (m) meaning no echo,
    or None when stale; goal = (x m, y m, tolerance m) or None.
    """

    def __init__(self, name: str, params: Any = None, max_range: float = 4.0):
        if name not in PLANNERS:
            raise ValueError(f"unknown planner {name!r} (known: {', '.join(PLANNERS)})")
        self.name, self.max_range = name, float(max_range)
        if name == "fuzzy":
            from . import core
            from .fuzzy import FuzzySystem

            self._core = core
            self.params = params if params is not None else core.PlannerParams()
            self.params.validate()
            self._fuzzy = FuzzySystem.default()
            self.state = core.PlannerState()
        else:
            from . import apf

            self._core = apf
            self.params = params if params is not None else apf.ApfParams()
            self.state = None

    @property
    def a_plan(self) -> float:
        return float(self.params.a_plan)

    def step(self, t_s: float, pose, ranges, goal):
        if self.name == "fuzzy":
            self.state, out = self._core.step(self.state, t_s, tuple(pose), None if ranges is None else tuple(ranges),
                                              None if goal is None else tuple(goal), self.params, fuzzy=self._fuzzy)
            return out
        from .types import GoalIn, RangesIn

        r = None if ranges is None else RangesIn(*map(float, ranges), max_range=self.max_range)
        g = None if goal is None else GoalIn(*map(float, goal))
        self.state, out = self._core.step(self.state, t_s, tuple(pose), r, g, self.params)
        return out
