"""The safety monitor against lies the data tells and liveliness that lies, on the distributed stack.

A second zenoh session on the run's router (or a fault) makes every message look fresh while the
robot is not where it should be, or keeps a dead service's name alive. The run's access control lets
only the controller's principal declare `alive/controller`, so the impostor here holds the controller's
own zenoh credentials (a compromised controller host):

- (forged `control/gains` Kp = Kd = −1e-9, which left the robot uncontrolled 1.66 m off the path with no
  alarm, are now refused by the controller: tests/integration/test_forged_gains.py; the tracking rule that
  would stop a robot running them is held by tests/unit/test_monitor_rules.py)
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

from schemas import Keys

from .test_monitor import run_with_monitor

pytestmark = pytest.mark.integration


def _impostor(stack) -> zenoh.Session:
    """A second session with the controller's zenoh credentials."""
    return zenoh.open(stack.client_config("controller"))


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
        with _impostor(stack) as s:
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
