"""The safety monitor against lies the data tells and liveliness that lies, on the distributed stack.

A stranger's second zenoh session on the run's router (or a fault) makes every message look
fresh while the robot is not where it should be, or keeps a dead service's name alive:

- forged `control/gains` Kp = Kd = −1e-9: the robot runs uncontrolled (measured before the
  tracking rule: 1.66 m off the path, no alarm); the tracking rule stops it;
- SIGSTOP of the controller: its token vanishes within about the services' 1 s lease (zenoh's
  default, 10 s, before), and the monitor's reason names the controller;
- a stranger's `alive/controller` token, then SIGKILL of the controller: zenoh aggregates the two
  tokens, so no token vanishes at all; the monitor stops on the data (no command for the
  twin's tick), naming the controller (measured before: "plant gone").
"""

from __future__ import annotations

import signal
import threading
import time

import pytest
import zenoh

from schemas import Gains, Keys, encode
from services.monitor.core import Tracking

from .test_monitor import ordered, run_with_monitor

pytestmark = pytest.mark.integration


def _stranger(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _monitor_trip(probe, timeout: float):
    return probe.wait_estop(lambda m: m.source == "monitor" and m.engaged, timeout=timeout)


class _Vanish:
    """When the token of `service` vanishes (monotonic s), seen from the probe's session."""

    def __init__(self, node, service: str):
        self.at: float | None = None
        self.event = threading.Event()

        def on_alive(name: str, alive: bool) -> None:
            if name == service and not alive and self.at is None:
                self.at = time.monotonic()
                self.event.set()

        node.watch_alive(on_alive)


INJECT_GAINS_NS = 20_000_000_000  # before eq28's first corner (24 s): the coasting robot leaves the path there
HOLD_SLACK_S = 0.1  # run clock: the e-stop is stamped within a few ticks of the hold running out


def test_forged_gains_leave_the_path_and_the_tracking_rule_stops_the_robot(run_args):
    bound = Tracking()
    seen = {}

    def forge(stack, watch, probe):
        assert watch.wait_state(INJECT_GAINS_NS, timeout=180), "the run did not reach t = 20 s"
        g = Gains(stamp_ns=watch.last_state_ns, kp=(-1e-9,) * 3, kd=(-1e-9,) * 3, a=0.5235987755982988,
                  certified_bound=0.5, source="forged")
        with _stranger(stack.endpoint) as s:
            s.put(Keys("r1")["control/gains"], encode(g), congestion_control=zenoh.CongestionControl.BLOCK)
        seen["trip"] = _monitor_trip(probe, timeout=120)

    code, s, watch, probe, _ = run_with_monitor(run_args, "forged-gains", "--scenario", "eq28", "--gains", "lmi",
                                                hook=forge, duration=34.0)
    if s["rejected_by_service"].get("controller", 0) and seen.get("trip") is None:
        # A controller that verifies its gains refuses these: the robot never leaves the path (the rule's
        # own trip is then covered by tests/unit/test_monitor_rules.py).
        assert any("gains" in e for e in s["events"]["controller"]), s["events"]["controller"]
        pytest.skip("the controller refused the forged gains; nothing drifted")
    assert seen.get("trip") is not None, "no e-stop: the robot ran uncontrolled without an alarm"
    _, trip = seen["trip"]
    assert trip.reason.startswith("tracking: "), trip.reason
    assert "bound" in trip.reason and f"hold {bound.hold_s:g} s" in trip.reason
    # When: from the first state past the position bound (the state against the newest reference before it).
    refs = sorted(watch.refs)
    crossed = None
    for st in ordered(watch):
        before = [t for t in refs if t < st.stamp_ns]
        if st.stamp_ns < INJECT_GAINS_NS or not before:
            continue
        r = watch.refs[before[-1]]
        dt = (st.stamp_ns - r.stamp_ns) / 1e9
        ex = st.X[0] - (r.Xd[0] + r.Xd_dot[0] * dt)
        ey = st.X[1] - (r.Xd[1] + r.Xd_dot[1] * dt)
        if (ex * ex + ey * ey) ** 0.5 > bound.position_m:
            crossed = st.stamp_ns
            break
    assert crossed is not None, "the robot never left the path by the bound"
    delay = (trip.stamp_ns - crossed) / 1e9
    print(f"\n  forged gains at 20 s: |e_xy| > {bound.position_m} m at {crossed / 1e9:.3f} s, e-stop at "
          f"{trip.stamp_ns / 1e9:.3f} s (+{delay:.3f} s run clock): {trip.reason!r}")
    assert bound.hold_s <= delay <= bound.hold_s + HOLD_SLACK_S
    last = ordered(watch)[-1]
    assert last.estop, "the plant obeys the e-stop"


def test_a_frozen_controller_is_noticed_within_its_lease_and_named(run_args):
    timing = {}

    def freeze(stack, watch, probe):
        vanish = _Vanish(probe.node, "controller")
        assert watch.wait_state(3_000_000_000, timeout=60)
        timing["stop"] = time.monotonic()
        stack.kill("controller", signal.SIGSTOP)
        try:
            timing["trip"] = _monitor_trip(probe, timeout=10)
            vanish.event.wait(10)
            timing["vanish"] = vanish.at
        finally:
            stack.kill("controller", signal.SIGCONT)

    code, s, watch, probe, _ = run_with_monitor(run_args, "sigstop", "--scenario", "eq28", "--gains", "paper-safe",
                                                hook=freeze, duration=8.0)
    assert timing["vanish"] is not None, "the frozen controller's token never vanished"
    vanish_s = timing["vanish"] - timing["stop"]
    assert timing["trip"] is not None, "no e-stop for a frozen controller"
    t_trip, trip = timing["trip"]
    latency = t_trip - timing["stop"]
    print(f"\n  SIGSTOP controller: token vanished after {vanish_s:.2f} s, e-stop after {latency:.2f} s: "
          f"{trip.reason!r}")
    assert vanish_s <= 2.0, "the services advertise a 1 s lease"
    assert "controller" in trip.reason and "plant gone" not in trip.reason, trip.reason
    assert latency <= 2.0


def test_a_strangers_token_does_not_hide_the_controllers_death(run_args):
    timing = {}

    def impersonate_then_kill(stack, watch, probe):
        vanish = _Vanish(probe.node, "controller")
        assert watch.wait_state(3_000_000_000, timeout=60)
        with _stranger(stack.endpoint) as s:
            token = s.liveliness().declare_token(Keys("r1").alive("controller"))
            list(s.liveliness().get(Keys("r1").alive("controller"), timeout=2.0))  # the router has it
            timing["kill"] = time.monotonic()
            stack.kill("controller", signal.SIGKILL)
            timing["trip"] = _monitor_trip(probe, timeout=10)
            timing["vanished"] = vanish.at
            token.undeclare()

    code, s, watch, probe, _ = run_with_monitor(run_args, "stranger-token", "--scenario", "eq28", "--gains",
                                                "paper-safe", hook=impersonate_then_kill, duration=8.0)
    assert timing["trip"] is not None, "the stranger's token hid the controller's death"
    t_trip, trip = timing["trip"]
    latency = t_trip - timing["kill"]
    seen = "no token vanished" if timing["vanished"] is None else \
        f"token vanished after {timing['vanished'] - timing['kill']:.2f} s"
    print(f"\n  stranger's alive/controller + SIGKILL controller: {seen}; e-stop after {latency:.2f} s: "
          f"{trip.reason!r}")
    assert "controller" in trip.reason and "plant gone" not in trip.reason, trip.reason
    # Bound: the monitor's wall deadline for a silent plant (1 s, services.common.timeouts) + 1 s for a loaded VM.
    assert latency <= 2.0
