"""The reference source: publishes a fixed path of the paper (`services.common.paths`) on a grid.

It is the seam the fuzzy planner replaces.

Units: m, rad, s; stamps in integer ns.
"""

from __future__ import annotations

import math

from services.common.paths import PiecewisePath
from services.common.reference import RefSample

#: Default reference publish period (s): 20 Hz, the minimum rate of DESIGN §3.
REF_PERIOD_S = 0.05


class ReferenceSource:
    """Publishes a path as RefSamples on a fixed grid (pure; the node does the I/O).

    period_s: publish period (s), default 20 Hz; t0_ns: run time (ns) at which path time
    is 0. Samples are due on the grid t0 + k·period, so in sim lockstep (ticks at
    multiples of the control period) the node publishes at exactly those ticks, and each
    sample promises the next grid point as next_ns.
    """

    def __init__(self, path: PiecewisePath, period_s: float = REF_PERIOD_S, t0_ns: int = 0) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"reference period must be a finite time > 0 s, got {period_s!r}.")
        self.path = path
        self.period_ns = int(round(period_s * 1e9))
        self.t0_ns = int(t0_ns)
        self._next_ns: int | None = None

    def next_grid_ns(self, t_ns: int) -> int:
        """First grid point strictly after t_ns."""
        k = (int(t_ns) - self.t0_ns) // self.period_ns + 1
        return self.t0_ns + k * self.period_ns

    def due(self, t_ns: int) -> bool:
        """True if a sample should be published at t_ns (first call, or the promised time reached)."""
        return self._next_ns is None or int(t_ns) >= self._next_ns

    def sample(self, t_ns: int) -> RefSample:
        """Sample stamped t_ns, promising the next grid point; records that promise."""
        t_ns = int(t_ns)
        Xd, Xd_dot, Xd_ddot, mode = self.path.sample((t_ns - self.t0_ns) / 1e9)  # exact at corners
        nxt = self.next_grid_ns(t_ns)
        self._next_ns = nxt
        return RefSample(stamp_ns=t_ns, Xd=Xd, Xd_dot=Xd_dot, Xd_ddot=Xd_ddot, next_ns=nxt, mode=mode)

    def tick(self, t_ns: int) -> RefSample | None:
        """The sample to publish at t_ns, or None when none is due."""
        return self.sample(t_ns) if self.due(t_ns) else None
