"""The watch on the safety monitor (services/runtime/monitor_watch.py): token, status age, sim pacing."""

from __future__ import annotations

import pytest

from schemas import SafetyStatus
from services.runtime.monitor_watch import MonitorWatch, check_bound

S = 1_000_000_000


class FakeNode:
    def subscribe(self, rel, cb, tp=None):
        self.on_status = cb

    def watch_alive(self, cb):
        self.on_alive = cb


def watch(clock="sim", **kw):
    node, lost = FakeNode(), []
    w = MonitorWatch(node, 0.3, clock, lost.append, **kw)
    node.on_alive("monitor", True)
    w.arm(0)
    return w, node, lost


def status(t_ns):
    return SafetyStatus(stamp_ns=t_ns, theta_dot=0.0, a=0.5, margin=0.5, peak=0.0)


def test_a_vanished_token_is_a_loss_at_once_and_reported_once_until_rearmed():
    w, node, lost = watch()
    node.on_alive("twin", False)
    assert lost == []
    node.on_alive("monitor", False)
    node.on_alive("monitor", False)
    assert len(lost) == 1 and "alive/monitor vanished" in lost[0]
    w.rearm()
    assert w.check(0) is not None and len(lost) == 2, "a reset while the monitor is gone stops again"


def test_sim_a_status_too_far_behind_the_run_clock_is_a_loss_only_after_the_wall_slack():
    w, node, lost = watch(slack_s=0.0)
    node.on_status(status(S))
    assert w.stale(S + S // 4) is None
    assert "behind the run clock" in w.stale(S + S // 2)
    v, node2, _ = watch(slack_s=60.0)
    node2.on_status(status(S))
    assert v.stale(S + S // 2) is None, "statuses still arriving (wall): not lost"


def test_wall_no_status_for_the_bound_is_a_loss():
    w, node, lost = watch("wall")
    node.on_status(status(0))
    now = w.status_wall
    assert w.stale(None, now + 0.2) is None and "no safety/status" in w.stale(None, now + 0.4)


def test_the_controller_waits_for_the_status_and_stops_when_it_does_not_come():
    w, node, lost = watch()
    node.on_status(status(S))
    assert w.wait_fresh(S + S // 5, timeout_s=0.01) is None and lost == []
    assert w.wait_fresh(3 * S, timeout_s=0.05) is not None and len(lost) == 1
    assert w.wait_fresh(3 * S, timeout_s=10) is not None, "lost already: no second wait"


def test_the_bound_is_validated():
    assert check_bound(0) == 0 and check_bound(0.3) == 0.3
    for bad in (-1, 0.01, 11):
        with pytest.raises(ValueError, match="--monitor-timeout"):
            check_bound(bad)
