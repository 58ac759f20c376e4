"""Estimator node logic without a bus: frame grid, latency, lost frames, lost camera (estimator/node.py).

A fake node stands in for the zenoh session; "the localiser" answers each frame by calling the node's
callback directly, so the sim lockstep rules can be checked tick by tick.
"""

from __future__ import annotations

import math

import numpy as np

from schemas import PlantState, Pose2D, PoseLost
from services.common.model import PlantParams, wheel_speeds
from services.estimator.core import EstimatorParams
from services.estimator.node import EstimatorNode, NodeParams
from tests.unit.fakes import FakeNode

MS = 1_000_000



def truth(t_s: float):
    """Constant velocity along a line, turning slowly."""
    X = np.array([1.0 + 0.2 * t_s, 2.0 + 0.1 * t_s, 0.3 + 0.05 * t_s])
    return X, np.array([0.2, 0.1, 0.05])


def drive(n_ticks: int, lost=lambda t_s: False, silent=lambda t_s: False, timeout_s: float = 0.05):
    node = FakeNode()
    l = PlantParams().l
    en = EstimatorNode(node, EstimatorParams(), NodeParams(lockstep_timeout_s=timeout_s), "sim")
    pending = []
    for k in range(n_ticks):
        t = k * 5 * MS
        X, V = truth(t / 1e9)
        st = PlantState(stamp_ns=t, X=tuple(X), Xdot=tuple(V), wheel_speeds=tuple(wheel_speeds(X[2], V, l)))
        # The camera and localiser: a frame of this state answers at once (before the node looks).
        if _is_frame(en, t):
            pending.append(t)
        for tf in pending:
            ts = tf / 1e9
            if silent(ts):
                continue
            Xf, _ = truth(ts)
            if lost(ts):
                msg = PoseLost(stamp_ns=tf, reason="not_found")
            else:
                msg = Pose2D(stamp_ns=tf, x=Xf[0], y=Xf[1], theta=math.remainder(Xf[2], 2 * math.pi),
                             std=(0.001, 0.001, 0.002))
            en.on_outcome(msg)
        pending.clear()
        en.step(st)
    return node, en


def _is_frame(en: EstimatorNode, t: int) -> bool:
    """Whether the node's own grid will take the state stamped t as a frame (without advancing it)."""
    return en.grid.takes(t)


def test_every_tick_gets_an_estimate_that_follows_the_truth():
    node, en = drive(400)  # 2 s
    out = node.pubs["state/estimate"].sent
    assert len(out) == 400 and out[0].stamp_ns == 0
    errs = [math.hypot(m.X[0] - truth(m.stamp_ns / 1e9)[0][0], m.X[1] - truth(m.stamp_ns / 1e9)[0][1]) for m in out]
    assert max(errs) < 0.003
    assert node.extra["poses_fused"] == 59 and node.extra["frames_lost"] == 0  # the 60th is due after the end
    assert not any(m.degraded for m in out)
    # Latency: a frame is fused 50 ms after it was taken, so the newest pose is 50-85 ms old.
    ages = [m.pose_age_s for m in out[20:]]
    assert 0.049 < min(ages) and max(ages) < 0.085


def test_lost_frames_make_it_coast_degraded_and_recover():
    node, en = drive(600, lost=lambda ts: 1.0 <= ts < 2.0)
    out = node.pubs["state/estimate"].sent
    deg = [m.stamp_ns / 1e9 for m in out if m.degraded]
    assert deg and 1.15 <= deg[0] <= 1.25 and 2.0 <= deg[-1] <= 2.1
    assert node.extra["frames_lost"] == 30 and node.extra["degraded_episodes"] == 1
    worst = max(math.hypot(m.X[0] - truth(m.stamp_ns / 1e9)[0][0], m.X[1] - truth(m.stamp_ns / 1e9)[0][1])
                for m in out)
    assert worst < 0.01  # 1 s on the model and the wheel encoders
    assert any("degraded at t=1.1" in e for e in node.events)


def test_a_silent_localiser_times_out_once_then_resumes():
    node, en = drive(500, silent=lambda ts: 1.0 <= ts < 1.5)
    assert node.extra["frame_waits_timed_out"] == 1 and node.stale_events == 1
    assert any("camera lost" in e for e in node.events) and any("resumed" in e for e in node.events)
    assert len(node.pubs["state/estimate"].sent) == 500


def test_nothing_is_published_before_the_first_fix():
    node, en = drive(100, lost=lambda ts: ts < 0.2)
    out = node.pubs["state/estimate"].sent
    assert out and out[0].stamp_ns >= 200 * MS
