"""The reference source: publishes a fixed path of the paper (`services.common.paths`) on a grid.

It is the seam the fuzzy planner replaces.

Units: m, rad, s; stamps in integer ns.
"""

from __future__ import annotations

import math

from services.common.paths import PiecewisePath
from services.common.reference import RefSample
from services.common.ticks import TickGrid

#: Default reference publish period (s): 20 Hz, the minimum reference rate the stack is built for.
REF_PERIOD_S = 0.05


class ReferenceSource:
    """Publishes a path as RefSamples on a fixed grid (pure; the node does the I/O).

    period_s: publish period (s), default 20 Hz; t0_ns: run time (ns) at which path time
    is 0. Samples are due by the tick-grid rule (`services.common.ticks.TickGrid`, grid
    t0 + k·period): so in sim lockstep (ticks at multiples of the control period) the node
    publishes at exactly the grid ticks, and each sample promises the next grid point as
    next_ns (off the grid, wall clock: the first grid point after its stamp).
    """

    def __init__(self, path: PiecewisePath, period_s: float = REF_PERIOD_S, t0_ns: int = 0) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"reference period must be a finite time > 0 s, got {period_s!r}.")
        self.path = path
        self.period_ns = int(round(period_s * 1e9))
        self.t0_ns = int(t0_ns)
        self.grid = TickGrid(self.period_ns, self.t0_ns)

    def due(self, t_ns: int) -> bool:
        """True if a sample should be published at t_ns (the first grid tick, or the promised time reached)."""
        return self.grid.takes(int(t_ns))

    def tick(self, t_ns: int) -> RefSample | None:
        """The sample stamped t_ns promising the next grid point, or None when none is due."""
        t_ns = int(t_ns)
        if not self.grid.offer(t_ns):
            return None
        Xd, Xd_dot, Xd_ddot, mode = self.path.sample((t_ns - self.t0_ns) / 1e9)  # exact at corners
        return RefSample(stamp_ns=t_ns, Xd=Xd, Xd_dot=Xd_dot, Xd_ddot=Xd_ddot, next_ns=self.grid.next_ns, mode=mode)
