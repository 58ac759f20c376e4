"""The bridge node with a fake bus and a fake zenoh node: frames in and out, the state it publishes, its own
e-stop on a fault, a reset that re-arms, IDLE at the end."""

import time

import can
import msgspec
import numpy as np

from schemas import EStop, SafetyStatus, WheelForces
from services.bridge.core import BridgeCore, BridgeParams
from services.bridge.node import BridgeNode
from services.common import auth
from services.common import cansimple as cs


class FakeBus:
    def __init__(self):
        self.rx: list[can.Message] = []
        self.sent: list[cs.Frame] = []

    def send(self, m, timeout=None):
        self.sent.append(cs.Frame(m.arbitration_id, bytes(m.data), m.is_remote_frame))

    def recv(self, timeout=None):
        return self.rx.pop(0) if self.rx else None

    def axes_say(self, state: int, error: int = 0) -> None:
        for n in (0, 1, 2):
            for f in (cs.heartbeat(n, error if n == 1 else 0, state), cs.encoder_estimates(n, 0.0, 0.0)):
                self.rx.append(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False))


class FakePub:
    def __init__(self):
        self.msgs = []

    def put(self, msg):
        self.msgs.append(msg)


KEY = bytes(range(32))  # the deployment key the operator's tool and the bridge hold


class FakeNode:
    robot = "r1"
    auth_key = KEY

    def __init__(self):
        self.pubs, self.subs, self.events, self.latched, self.rejected, self.extra = {}, {}, [], [], [], {}

    def publisher(self, rel):
        return self.pubs.setdefault(rel, FakePub())

    def subscribe(self, rel, cb, tp=None):
        self.subs[rel] = cb

    def watch_alive(self, cb):
        self.subs["alive"] = cb

    def event(self, text, level=30):
        self.events.append(text)

    def latch(self, rel, msg):
        self.latched.append((rel, msg))

    def reject(self, rel, why):
        self.rejected.append((rel, why))


def make():
    node, bus = FakeNode(), FakeBus()
    bridge = BridgeNode(node, BridgeCore(BridgeParams(), np.zeros(3)), bus, 10**9)
    return node, bus, bridge


def tick(bridge, bus, state=8, error=0):
    bus.axes_say(state, error)
    bridge.t_ns += 5_000_000
    bridge.step()


def test_arm_drive_fault_reset_rearm_finish():
    node, bus, bridge = make()
    bridge.send(bridge.core.arm(bridge.t_ns))
    tick(bridge, bus, state=1)  # heard: the arming frames go out
    assert cs.clear_errors(0) in bus.sent
    node.subs["cmd/wheels"](WheelForces(stamp_ns=bridge.t_ns, f1=10.0, f2=0.0, f3=0.0))
    assert bridge.core.counters["refused_forces"] == 1 and "refused wheel forces #1" in node.events[-1]
    tick(bridge, bus)
    assert bridge.core.state == "armed"
    node.subs["cmd/wheels"](WheelForces(stamp_ns=bridge.t_ns, f1=10.0, f2=0.0, f3=0.0))
    bus.sent.clear()
    tick(bridge, bus)
    st = node.pubs["state/plant"].msgs[-1]
    assert st.source == "robot" and st.clearance is None and st.collision is False and st.u_applied[0] == 10.0
    assert cs.set_input_torque(0, 10.0 * 0.0635 / 16.0) in bus.sent
    tick(bridge, bus, error=0x20)  # axis 2 reports DRV_FAULT
    assert node.latched == [("safety/estop", EStop(stamp_ns=bridge.t_ns, engaged=True, source="bridge",
                                                   reason="axis 2 (node 1): error 0x00000020 DRV_FAULT"))]
    assert node.pubs["state/plant"].msgs[-1].estop
    node.subs["safety/estop"](EStop(stamp_ns=0, engaged=False, source="intruder"))
    assert node.rejected and bridge.core.state == "fault"
    node.subs["safety/estop"](EStop(stamp_ns=bridge.t_ns, engaged=False, source="user"))  # no authenticator
    assert len(node.rejected) == 2 and "not authenticated" in node.rejected[-1][1] and bridge.core.state == "fault"
    reset = EStop(stamp_ns=bridge.t_ns, seq=1, engaged=False, source="user")
    node.subs["safety/estop"](msgspec.structs.replace(reset, auth=auth.sign(KEY, auth.estop_fields("r1", reset))))
    bus.sent.clear()
    tick(bridge, bus, state=1)
    assert cs.clear_errors(1) in bus.sent and bridge.core.state == "arming", "a reset re-arms"
    tick(bridge, bus)
    assert bridge.core.state == "armed"
    bus.sent.clear()
    bridge.finish()
    assert bus.sent == [cs.set_axis_state(n, cs.AXIS_STATE_IDLE) for n in (0, 1, 2)]


def test_a_send_error_is_a_bus_off_fault():
    node, bus, bridge = make()

    def refuse(m, timeout=None):
        raise can.CanOperationError("Network is down")

    bus.send = refuse
    bridge.send([cs.estop(0)])
    assert bridge.core.state == "fault" and bridge.core.reason == "CAN bus-off: send failed: Network is down"


def test_a_silent_monitor_is_the_bridges_estop_and_a_vanished_one_too():
    node, bus, bridge = make()
    bridge.watch_monitor(0.3)
    bridge.watch.arm()
    node.subs["alive"]("monitor", True)
    node.subs["safety/status"](SafetyStatus(stamp_ns=bridge.t_ns, theta_dot=0.0, a=0.5236, margin=0.5236, peak=0.0))
    bridge.send(bridge.core.arm(bridge.t_ns))
    tick(bridge, bus, state=1)
    tick(bridge, bus)
    assert bridge.core.state == "armed" and not node.latched
    bridge.watch.status_wall = time.monotonic() - 0.4  # no status for 0.4 s of wall time
    tick(bridge, bus)
    rel, e = node.latched[-1]
    assert rel == "safety/estop" and e.engaged and e.source == "bridge"
    assert e.reason.startswith("monitor lost: no safety/status for 0.4"), e.reason
    assert bridge.core.state == "estop" and node.pubs["state/plant"].msgs[-1].estop
    assert node.extra["monitor_losses"] == 1.0 and any(ev.startswith("e-stop: monitor lost") for ev in node.events)
    node.subs["alive"]("monitor", False)  # lost already: reported once per loss
    assert bridge.watch.losses == 1 and len(node.latched) == 1
