"""Watching the watchdog: a moving robot requires a live safety monitor.

In an enforcing stack the plant and the controller each watch the monitor (`--monitor-timeout S`):
its liveliness token `alive/monitor` and its newest `safety/status`. The monitor is then lost when

- its token vanishes (a killed process: its session closes, the router tells everyone at once), or
  was never seen within `max(bound, 1 s)` of wall time after the watch was armed;
- wall clock: no status arrived for `bound_s` of wall time (it publishes at 10 Hz);
- sim clock: its newest status is more than `bound_s` (+ `lead_s`) of run clock behind the
  watcher's clock, and nothing newer arrived for `slack_s` of wall time (statuses and the
  watcher's own inputs come from different publishers and may arrive out of order, and a loaded
  machine stalls every process at once). The controller waits, bounded in wall time, for the
  status to catch up before it answers a tick (`wait_fresh`), so the sim lockstep never runs
  ahead of the monitor and a slow monitor is not a lost one; the plant, a tick ahead of the
  controller, judges with `lead_s` more and a longer wall slack, as the second line.

The watcher treats a lost monitor as an e-stop (`on_lost(reason)`, called once per loss; `rearm`
after an accepted reset lets a monitor that is still gone stop the robot again).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from schemas import SafetyStatus

MONITOR = "monitor"


def check_bound(bound_s: float) -> float:
    """Validate a `--monitor-timeout` (0 = do not watch): ValueError with one sentence."""
    if not (bound_s == 0 or 0.05 <= bound_s <= 10):
        raise ValueError(f"--monitor-timeout must be 0 (off) or in [0.05, 10] s, got {bound_s:g}")
    return bound_s


def add_monitor_timeout(parser, age: str = "older than S s of the run's clock") -> None:
    """The shared `--monitor-timeout S` flag of the services that watch the monitor (controller, twin, bridge),
    checked by `check_bound` as it is parsed (a bad value: one line, exit 2)."""
    import argparse

    def bound(text: str) -> float:
        try:
            return check_bound(float(text))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument("--monitor-timeout", type=bound, default=0.0, metavar="S",
                        help=f"a lost safety monitor (token gone, or safety/status {age}) is an e-stop; "
                             "0 (default): not watched")


class MonitorWatch:
    """The watch (see the module docstring). clock: "sim" or "wall"; bound_s: the status age bound (s)."""

    def __init__(self, node, bound_s: float, clock: str, on_lost: Callable[[str], None], slack_s: float = 0.25,
                 lead_s: float = 0.0):
        self.bound_s, self.clock, self.on_lost, self.slack_s = bound_s, clock, on_lost, slack_s
        self.bound_ns = round(bound_s * 1e9)
        self.lead_ns = round(lead_s * 1e9)
        self.cond = threading.Condition()
        self.seen = False
        self.alive = False
        self.status_ns: int | None = None
        self.status_wall: float | None = None
        self.armed_wall: float | None = None
        self.armed_ns: int | None = None
        self.lost: str | None = None
        self.losses = 0
        node.subscribe("safety/status", self._on_status, SafetyStatus)
        node.watch_alive(self._on_alive)

    # -- zenoh threads -----------------------------------------------------------------
    def _on_status(self, msg: SafetyStatus) -> None:
        with self.cond:
            self.status_ns = msg.stamp_ns if self.status_ns is None else max(self.status_ns, msg.stamp_ns)
            self.status_wall = time.monotonic()
            self.cond.notify_all()

    def _on_alive(self, service: str, alive: bool) -> None:
        if service != MONITOR:
            return
        with self.cond:
            self.seen = self.seen or alive
            self.alive = alive
            self.cond.notify_all()
        if not alive:
            self._lose("safety monitor lost: its liveliness token alive/monitor vanished")

    # -- the rule ------------------------------------------------------------------------
    def arm(self, t_ns: int | None = None) -> None:
        """Start judging (the run starts): t_ns, the watcher's clock now (sim)."""
        with self.cond:
            self.armed_wall, self.armed_ns = time.monotonic(), t_ns

    def rearm(self) -> None:
        """After an accepted reset: a monitor that is still lost is reported (and stops) again."""
        with self.cond:
            self.lost = None

    def stale(self, t_ns: int | None, wall: float | None = None) -> str | None:
        """Why the monitor counts as lost at the watcher's clock t_ns (ns; sim) and wall time, or None."""
        wall = time.monotonic() if wall is None else wall
        with self.cond:
            if self.armed_wall is None:
                return None
            if not self.seen:
                if wall - self.armed_wall > max(self.bound_s, 1.0):
                    return "safety monitor not alive (no alive/monitor token)"
                return None
            if not self.alive:
                return "safety monitor lost: its liveliness token alive/monitor vanished"
            last_wall = self.status_wall if self.status_wall is not None else self.armed_wall
            if self.clock == "wall":
                if wall - last_wall > self.bound_s:
                    return f"no safety/status for {wall - last_wall:.3f} s (bound {self.bound_s:g} s)"
                return None
            ref = self.status_ns if self.status_ns is not None else self.armed_ns
            if t_ns is None or ref is None:
                return None
            if t_ns - ref > self.bound_ns + self.lead_ns and wall - last_wall > self.slack_s:
                return (f"safety/status {(t_ns - ref) / 1e9:.3f} s behind the run clock (bound {self.bound_s:g} s) "
                        f"and none for {wall - last_wall:.3f} s")
            return None

    def check(self, t_ns: int | None) -> str | None:
        """Judge now; on a loss call on_lost (once per loss). Returns the reason, or None."""
        why = self.stale(t_ns)
        if why is not None:
            self._lose(why)
        return why

    def wait_fresh(self, t_ns: int, timeout_s: float, stop: threading.Event | None = None) -> str | None:
        """Sim: wait (bounded, wall) until the newest status is within bound of t_ns, or the monitor is gone;
        then judge as `check` does (the wall slack of `stale` is the wait itself)."""
        if self.lost is not None:
            return self.lost  # lost already (a hung monitor): do not wait again at every tick
        deadline = time.monotonic() + timeout_s
        with self.cond:
            def settled() -> bool:
                return ((self.seen and not self.alive) or (stop is not None and stop.is_set())
                        or (self.status_ns is not None and t_ns - self.status_ns <= self.bound_ns))
            while not settled():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(min(left, 0.05))
            fresh = self.status_ns is not None and t_ns - self.status_ns <= self.bound_ns
            alive = self.alive
        if alive and fresh:
            return None
        if stop is not None and stop.is_set():
            return None
        why = self.stale(t_ns) or (f"no safety/status within {self.bound_s:g} s of run clock of t={t_ns / 1e9:.3f} s "
                                   f"after waiting {timeout_s:g} s")
        self._lose(why)
        return why

    def _lose(self, why: str) -> None:
        with self.cond:
            if self.armed_wall is None or self.lost is not None:
                return
            self.lost = why
            self.losses += 1
        self.on_lost(why)
