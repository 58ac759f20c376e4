"""The shadow node (services/shadow/node.py) without a bus: per window a `state/shadow` (source "shadow") and a
`shadow/residual`, both valid messages; one `control/load` latched for a confident new load; the control/load of
others followed; a state that breaks the core is rejected and counted, the node lives on."""

from __future__ import annotations

import numpy as np

from schemas import Load, PlantState, codec
from services.common.model import wheel_speeds
from services.shadow.core import ShadowParams
from services.shadow.node import ShadowNode
from tests.unit.fakes import FakeNode
from tests.unit.test_shadow_core import robot


class Node(FakeNode):
    def latch(self, rel, msg, publisher=None):
        return (publisher or self.publisher(rel)).put(msg)

    def publish_status(self):
        pass


def test_windows_give_a_shadow_state_and_a_residual_and_one_load_report():
    node = Node()
    sn = ShadowNode(node, ShadowParams())
    sn.mailbox.stop()
    assert set(node.subs) == {"control/load", "state/plant"}
    for s in robot(15.0, seconds=2.0):
        sn.on_state(PlantState(stamp_ns=s.stamp_ns, X=tuple(s.X), Xdot=tuple(s.Xdot), u_applied=tuple(s.u),
                               wheel_speeds=tuple(wheel_speeds(float(s.X[2]), s.Xdot, 0.45)), source="robot"))
    states, residuals = node.pubs["state/shadow"].sent, node.pubs["shadow/residual"].sent
    assert len(states) == len(residuals) == 39
    for m in (*states, *residuals):
        codec.validate(m)
    assert {m.source for m in states} == {"shadow"} and residuals[-1].updates >= 4
    loads = node.pubs["control/load"].sent
    assert len(loads) == 1 and abs(loads[0].m - 15.0) < 10.0 and loads[0].m_min < 15.0 < loads[0].m_max
    assert node.extra["reports"] == 1 and abs(node.extra["load_kg"] - 15.0) < 2.0 and not node.rejected
    node.subs["control/load"](Load(stamp_ns=1, m=40.0))  # the user's report: the load the prediction uses
    assert sn.core.m_model == 40.0
    sn.on_state(PlantState(stamp_ns=10**10, X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0)))
    sn.core.hist[-1] = sn.core.hist[-1].__class__(10**10, np.zeros(2), np.zeros(3), np.zeros(3))  # corrupt it
    for k in range(1, 12):
        sn.on_state(PlantState(stamp_ns=10**10 + k * 5_000_000, X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0)))
    assert node.rejected and "shadow step failed" in node.rejected[0]
