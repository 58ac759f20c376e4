"""Sim lockstep: the bounded wait for a sample stamped t, and the nesting of every such wait.

On the sim clock the twin owns time: it publishes the state stamped t and nothing moves until the
command for t is back. Each service in between answers tick t only once the samples it needs for t
are there, so no result depends on which process ran first. Every one of those waits is bounded in
wall time, because a source may die or stall:

- `LockstepWait` is that wait, the same for every node: wait (the node's condition held) until the
  sample is there; when the bound runs out, or the source's liveliness token has vanished, the
  source is *lost*: counted once (`node.stale_events`, and `timeouts` for a wait that ran out) and
  logged once ("no ... within ... s (wall): ... lost", or "... lost at t=... (why)"). While lost, a
  node does not wait again (or only briefly, `lost_wait_s`), so a dead source cannot stall the run;
  the first sample that is there again resumes it, logged once ("... resumed at t=..."). A node may
  publish a heartbeat while it waits, so a watcher can tell a waiting service from a dead one.
  What the node waits for, and what it does while the source is lost, stay in the node.

The bounds of these waits and the order they must keep are declared once, in
`services.common.timeouts` (`WAITS`, `NESTING`). Standard library only (no zenoh).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable


class LockstepWait:
    """The bounded wait for one source a sim-clock node answers its ticks from.

    node: the service's bus node (`event`, `stale_events`; `publish_status` for the heartbeat);
    cond: the condition the node's callbacks notify when a sample arrives (held by the caller of
    `wait`); timeout_s: the wall bound on one wait (s); sample / source / resumed: the words of the
    log lines "no {sample} t=... s within {timeout_s} s (wall): {source} lost{lost_suffix}",
    "{source} lost at t=... s ({why})" and "{resumed} resumed at t=... s"; resumed_level: the log
    level of the last; lost_wait_s: while the source is lost, each wait still lasts this long (s;
    0: only look); heartbeat_s: while waiting, `node.publish_status()` this often (s, wall; None: no
    heartbeat); alive: the source's liveliness (None: not watched), its loss ends a wait at once and
    not_alive says why in the log; progress: a number that grows with every sample of the source
    (None: not watched): once it has grown since the loss the source is alive again (perhaps behind)
    and the next wait is a full one.
    """

    def __init__(self, node, cond: threading.Condition, timeout_s: float, *, sample: str, source: str,
                 resumed: str, lost_suffix: str = "", resumed_level: int = logging.WARNING, lost_wait_s: float = 0.0,
                 heartbeat_s: float | None = None, alive: Callable[[], bool] | None = None,
                 not_alive: str = "liveliness token vanished", progress: Callable[[], int] | None = None):
        if not timeout_s > 0:
            raise ValueError(f"lockstep timeout must be > 0 s, got {timeout_s!r}")
        self.node, self.cond, self.timeout_s = node, cond, timeout_s
        self.sample, self.source, self.resumed_as, self.lost_suffix = sample, source, resumed, lost_suffix
        self.resumed_level, self.lost_wait_s, self.heartbeat_s = resumed_level, lost_wait_s, heartbeat_s
        self.alive, self.not_alive, self.progress = alive, not_alive, progress
        self.lost = False
        self.timeouts = 0  # waits that ran out
        self._progress_at_loss = 0

    def wait(self, ready: Callable[[], bool], stamp_ns: int, now_ns: int | None = None,
             stop: threading.Event | None = None) -> bool:
        """Wait (the condition held) until ready() for the sample stamped stamp_ns, at most timeout_s of wall
        time (lost_wait_s while the source is lost). True if it is there. now_ns: the tick being answered,
        for the resume log (default stamp_ns); stop: ends the wait (False, nothing counted)."""
        now_ns = stamp_ns if now_ns is None else now_ns
        if self.lost and self.progress is not None and self.progress() > self._progress_at_loss:
            self._resume(now_ns)  # the source answers again: back to full waits
        deadline = time.monotonic() + (self.lost_wait_s if self.lost else self.timeout_s)
        while True:
            if ready():
                if self.lost:
                    self._resume(now_ns)
                return True
            if stop is not None and stop.is_set():
                return False
            if self.alive is not None and not self.alive():
                if not self.lost:
                    self._mark_lost()
                    self.node.event(f"{self.source} lost at t={stamp_ns / 1e9:.3f} s ({self.not_alive})")
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                if not self.lost:
                    self._mark_lost()
                    self.timeouts += 1
                    self.node.event(f"no {self.sample} t={stamp_ns / 1e9:.3f} s within {self.timeout_s} s (wall): "
                                    f"{self.source} lost{self.lost_suffix}")
                return False
            if self.heartbeat_s is None:
                self.cond.wait(left)
            elif not self.cond.wait(min(self.heartbeat_s, left)):
                self.cond.release()  # still waiting: say so (a heartbeat, not a re-sent sample)
                try:
                    self.node.publish_status()
                finally:
                    self.cond.acquire()

    def _mark_lost(self) -> None:
        self.lost = True
        self.node.stale_events += 1
        if self.progress is not None:
            self._progress_at_loss = self.progress()

    def _resume(self, now_ns: int) -> None:
        self.lost = False
        self.node.event(f"{self.resumed_as} resumed at t={now_ns / 1e9:.3f} s", self.resumed_level)
