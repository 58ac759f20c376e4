"""The reference node's clock follows `state/plant`; one state from the far future must not capture it."""

from __future__ import annotations

import time

import pytest

from schemas import PlantState
from services.common.paths import get_path
from services.reference.node import STATE_HORIZON_S, ReferenceNode, state_rejection
from tests.unit.fakes import FakeNode

MS = 1_000_000



def _state(t_ns: int) -> PlantState:
    return PlantState(stamp_ns=t_ns, X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0))


def test_state_rule_sim_clock():
    h = int(STATE_HORIZON_S * 1e9)
    assert state_rejection(10**18, None, "sim", 0, STATE_HORIZON_S) is None  # nothing accepted yet
    assert state_rejection(1000 * MS + h, 1000 * MS, "sim", 0, STATE_HORIZON_S) is None
    why = state_rejection(1000 * MS + h + 1, 1000 * MS, "sim", 0, STATE_HORIZON_S)
    assert why is not None and "sim clock" in why
    assert state_rejection(10**18, 1000 * MS, "sim", 0, STATE_HORIZON_S) is not None
    assert state_rejection(500 * MS, 1000 * MS, "sim", 0, STATE_HORIZON_S) is None  # older: moves nothing


def test_state_rule_wall_clock_is_bounded_by_now_plus_skew():
    now = time.time_ns()
    assert state_rejection(now + 200 * MS, None, "wall", now, 0.25) is None
    assert state_rejection(now - 10**10, now, "wall", now, 0.25) is None  # a gap is not a fault on the wall clock
    why = state_rejection(now + 300 * MS, None, "wall", now, 0.25)
    assert why is not None and "wall clock" in why
    assert state_rejection(2**64 - 1, None, "wall", now, 0.25) is not None  # (1e18 ns is 2001: the past)


@pytest.mark.parametrize("forged", [10**18, 2**64 - 1])
def test_one_forged_state_does_not_stop_the_source(forged):
    node = FakeNode()
    ref = ReferenceNode(node, get_path("eq28"), 0.05, "sim")
    on_state = node.subs["state/plant"]
    for k in range(0, 41):  # 0 .. 200 ms, one control tick apart
        on_state(_state(k * 5 * MS))
        if k == 20:
            on_state(_state(forged))
    sent = node.pubs["plan/reference"].sent
    assert [m.stamp_ns for m in sent] == [k * 50 * MS for k in range(5)], "the genuine grid goes on"
    assert len(node.rejected) == 1 and node.rejected[0].startswith("state/plant: ")
    assert ref.rejected_future == 1 and node.extra["states_rejected_future"] == 1
    assert ref.last_ns == 200 * MS
