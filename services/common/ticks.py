"""The tick-grid rule: which plant-clock stamps a lower-rate source answers.

Every source that runs on the plant's clock at its own, lower rate (the camera's frames, the
ultrasonic readings, the planner's and the reference source's samples) picks its ticks the same
way: the grid is t0 + round(k · period) ns, k = 0, 1, 2, ..., with t0 the first stamp offered
(or a given one), and a stamp is taken when it is the first one at or after the next grid point;
the grid then moves past it. A repeated or older stamp is never taken. When the plant's ticks
land on the grid (200 Hz states, a 50 ms grid) every grid tick is taken; when they do not (30 fps
on 200 Hz states, or wall-clock stamps) the first tick after each point is.

The period is kept exact, as a rational number of ns: `TickGrid.per_second(30.0)` has grid points
round(k · 10⁹ / 30), `TickGrid(round(0.05 * 1e9))` points k · 50 000 000. Rounding is half-even
on the exact value, so a grid point never depends on float error.

Pure, standard library only: cores (the reference source) and nodes use it alike.
"""

from __future__ import annotations

import math
from fractions import Fraction


class TickGrid:
    """period_ns: grid spacing (ns, an int or an exact Fraction, > 0); t0_ns: the grid's origin,
    default the first stamp offered."""

    def __init__(self, period_ns: int | Fraction, t0_ns: int | None = None):
        period = Fraction(period_ns)
        if not period > 0:
            raise ValueError(f"grid period must be > 0 ns, got {period_ns!r}")
        self.period_ns = period
        self._num, self._den = period.numerator, period.denominator
        self.t0: int | None = None if t0_ns is None else int(t0_ns)
        self.k = 0  # index of the next grid point
        self.last: int | None = None  # the newest stamp taken

    @classmethod
    def per_second(cls, hz: float, t0_ns: int | None = None) -> TickGrid:
        """A grid at hz (Hz): points t0 + round(k · 10⁹ / hz) ns."""
        if not (isinstance(hz, int | float) and math.isfinite(hz) and hz > 0):
            raise ValueError(f"rate must be a finite number > 0 Hz, got {hz!r}")
        return cls(Fraction(10**9) / Fraction(hz), t0_ns)

    @classmethod
    def every(cls, period_s: float, t0_ns: int | None = None) -> TickGrid:
        """A grid with a period of period_s (s), rounded to whole ns: points t0 + k · round(period_s · 10⁹)."""
        if not (isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period must be a finite time > 0 s, got {period_s!r}")
        return cls(round(period_s * 1e9), t0_ns)

    def point(self, k: int) -> int:
        """Grid point k (ns); needs t0."""
        q, r = divmod(k * self._num, self._den)
        if 2 * r > self._den or (2 * r == self._den and q % 2):
            q += 1
        return self.t0 + q

    @property
    def next_ns(self) -> int | None:
        """The next grid point (ns): the first after the newest stamp taken (None before t0 is known)."""
        return None if self.t0 is None else self.point(self.k)

    def takes(self, t_ns: int) -> bool:
        """Whether `offer(t_ns)` would take the stamp (nothing changes)."""
        if self.t0 is None:
            return True
        return not ((self.last is not None and t_ns <= self.last) or t_ns < self.point(self.k))

    def offer(self, t_ns: int) -> bool:
        """True if the stamp t_ns (ns) is a grid tick; the grid then moves past it."""
        t_ns = int(t_ns)
        if self.t0 is None:
            self.t0 = t_ns
        if not self.takes(t_ns):
            return False
        self.last = t_ns
        self._move_past(t_ns)
        return True

    def _move_past(self, t_ns: int) -> None:
        """k := the first grid index whose point is after t_ns."""
        k = max(self.k, ((t_ns - self.t0) * self._den) // self._num)  # within one of the answer
        while self.point(k) <= t_ns:
            k += 1
        while k > self.k and self.point(k - 1) > t_ns:
            k -= 1
        self.k = k
