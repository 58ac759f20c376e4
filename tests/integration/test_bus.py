"""The bus layer over a real router process: latched values, liveliness, strict decoding."""

import threading
import time

import pytest

from schemas import EStop, Gains, WheelForces
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.launch import Stack

pytestmark = pytest.mark.integration


@pytest.fixture
def router(tmp_path):
    with Stack(tmp_path / "logs") as stack:
        stack.start_router()
        yield stack.endpoint


def node(name, endpoint):
    return Node(name, "r1", build_config(connect=[endpoint]))


def test_latched_value_reaches_a_late_joiner(router):
    with node("gains", router) as a:
        sent = a.latch("control/gains", Gains(stamp_ns=1, kp=(-1.0, -2.0, -3.0), kd=(-1.0, -1.0, -1.0), a=0.5))
        a.latch("safety/estop", EStop(stamp_ns=2, engaged=True, reason="test", source="user"))
        with node("late", router) as b:
            got = b.get("control/gains", timeout=5.0, wait=True)
            assert got == [sent]
            assert b.get("safety/estop", timeout=5.0, wait=True)[0].engaged is True
            assert b.get("plan/goal", timeout=0.3, wait=True) == [], "nothing latched there: no answer"


def test_liveliness_tokens_appear_and_vanish(router):
    with node("watcher", router) as w:
        events = []
        done = threading.Event()

        def on_alive(service, alive):
            events.append((service, alive))
            if (service, alive) == ("worker", False):
                done.set()

        w.watch_alive(on_alive)
        with node("worker", router) as k:
            k.ready()
            assert wait_alive(w, ["worker"], timeout=5.0) == set()
            deadline = time.monotonic() + 5.0  # a snapshot query; under load the first may come back empty
            while "worker" not in w.alive_services(timeout=1.0) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "worker" in w.alive_services(timeout=1.0)
        assert done.wait(5.0), events
        assert ("worker", True) in events


def test_subscriber_sees_only_valid_messages_and_counts_the_rest(router):
    with node("rx", router) as rx, node("tx", router) as tx:
        got = []
        arrived = threading.Event()

        def on_cmd(msg):
            got.append(msg)
            arrived.set()

        rx.subscribe("cmd/wheels", on_cmd)
        raw = tx.session.declare_publisher(tx.keys["cmd/wheels"])
        deadline = time.monotonic() + 5.0  # until the subscription has reached the publisher via the router
        while not raw.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        bad = [b"garbage", b'{"stamp_ns": 1, "f1": 1, "f2": 2}', b'{"stamp_ns": 1, "f1": "x", "f2": 0, "f3": 0}']
        for payload in bad:
            raw.put(payload)
        pub = tx.publisher("cmd/wheels")
        pub.put(WheelForces(stamp_ns=5, f1=1.0, f2=2.0, f3=3.0))
        assert arrived.wait(5.0)
        deadline = time.monotonic() + 5.0  # the raw and typed publishers are not ordered with each other
        while rx.rejected.get("cmd/wheels", 0) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [m.stamp_ns for m in got] == [5] and got[0].seq == 1
        assert rx.rejected["cmd/wheels"] == 3
        assert any("missing required field `f3`" in e for e in rx.events)
        with pytest.raises(ValueError, match="f1"):
            pub.put(WheelForces(stamp_ns=6, f1=float("nan"), f2=0.0, f3=0.0))
