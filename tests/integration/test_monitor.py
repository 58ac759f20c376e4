"""The safety monitor on the distributed stack: violation, lost controller, and `cushion estop` by hand.

The monitor is started by the run's test hook, after the twin (the twin
does not wait for it here); each hook waits for the monitor's liveliness
token before the interesting part, and checks the monitor was up in time.
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import pytest

from schemas import EStop, PlantState, SafetyStatus, ServiceStatus
from services.common.limits import A_SAFE
from services.monitor.core import REASSERT_PREFIX
from services.run.cli import EXIT_ESTOP, EXIT_FAILED, run
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.security import OPERATOR

pytestmark = pytest.mark.integration

A = A_SAFE
DT_NS = 5_000_000  # one state sample at 200 Hz
MONITOR = "services.monitor.node"


@dataclass
class Probe:
    """A test session on the run's bus: every status and e-stop, with the wall time it arrived."""

    statuses: list[tuple[float, SafetyStatus]] = field(default_factory=list)
    estops: list[tuple[float, EStop]] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)
    node: Node | None = None
    ready_state_ns: int | None = None  # newest plant stamp when the monitor's token showed

    def open(self, target) -> None:
        """Join `target`: a Stack (as its operator: a read-only probe, which the run's access control admits)
        or an endpoint of a router without access control."""
        conf = build_config(connect=[target]) if isinstance(target, str) else target.client_config(OPERATOR)
        self.node = Node("probe", "r1", conf)
        self.node.open()
        self.node.subscribe("safety/status", lambda m: self._keep(self.statuses, m))
        self.node.subscribe("safety/estop", lambda m: self._keep(self.estops, m))

    def _keep(self, table, msg) -> None:
        with self.cond:
            table.append((time.monotonic(), msg))
            self.cond.notify_all()

    def close(self) -> None:
        if self.node is not None:
            self.node.close()

    def wait_estop(self, pred, timeout: float) -> tuple[float, EStop] | None:
        with self.cond:
            self.cond.wait_for(lambda: any(pred(m) for _, m in self.estops), timeout)
            return next(((t, m) for t, m in self.estops if pred(m)), None)

    def monitor_estops(self) -> list[EStop]:
        return [m for _, m in self.estops if m.source == "monitor"]


def start_monitor(stack, watch, probe: Probe, *args: str) -> None:
    """`cushion run` starts the monitor (enforce) before the twin; the probe just joins it."""
    probe.open(stack)
    missing = wait_alive(probe.node, ["monitor"], timeout=20)
    assert not missing, f"the monitor did not come up: {stack.procs['monitor'].tail()}"
    probe.ready_state_ns = watch.last_state_ns


def ordered(watch) -> list[PlantState]:
    return [watch.states[t] for t in sorted(watch.states)]


def run_with_monitor(run_args, name: str, *argv: str, hook=None, duration: float | None = None):
    probe = Probe()
    seen = {}

    def on_started(stack, watch):
        seen["watch"], seen["stack"] = watch, stack
        start_monitor(stack, watch, probe)
        if hook is not None:
            hook(stack, watch, probe)

    args = run_args(*argv, name=name)
    args.duration = duration
    args.record = False  # the recorder is not under test here (and costs CPU on a 2-vCPU VM)
    try:
        code, summary = run(args, on_started=on_started)
    finally:
        probe.close()
    return code, summary, seen["watch"], probe, args


# -- (a) the heading step ---------------------------------------------------------------------

def test_unconstrained_gains_trip_the_monitor_on_the_crossing_sample_and_the_robot_stops(run_args):
    code, s, watch, probe, args = run_with_monitor(
        run_args, "trip", "--scenario", "eq13-step", "--gains", "paper-unconstrained", duration=14.0)
    # Completed, but stopped by the monitor's e-stop: not a clean run.
    assert code == EXIT_ESTOP and not s["failures"], s["failures"]
    assert s["stopped_by"]["source"] == "monitor" and s["stopped_by"]["latched_at_end"]
    states = ordered(watch)
    first_cross = next(st.stamp_ns for st in states if abs(st.Xdot[2]) > A)
    assert probe.ready_state_ns < first_cross, "the monitor came up after the crossing: test setup too slow"

    trips = [m for m in probe.monitor_estops() if m.engaged]
    assert trips, "the monitor latched no e-stop"
    trip = trips[0]
    assert trip.reason.startswith("theta_rate"), trip.reason
    flagged = int(re.search(r"stamp_ns=(\d+)", trip.reason).group(1))
    assert 0 <= flagged - first_cross <= DT_NS, "flagged within one state sample of the first crossing"
    assert trip.stamp_ns == flagged, "latched while handling the crossing sample itself"
    assert len(trips) == 1, [m.reason for m in trips]

    # The status said so on that sample, and counted exactly the samples over a.
    st_at = [m for _, m in probe.statuses if m.stamp_ns == flagged and m.estop]
    assert st_at and st_at[0].violations >= 1
    final = probe.statuses[-1][1]
    assert final.estop and final.mode == "enforce"
    assert final.violations == sum(abs(st.Xdot[2]) > A for st in states)
    assert final.peak == pytest.approx(max(abs(st.Xdot[2]) for st in states), abs=1e-12)

    # The plant obeys: e-stop reported, |θ̇| back under a, and the robot comes to rest.
    plant_estop = next(st.stamp_ns for st in states if st.estop)
    assert all(st.estop for st in states if st.stamp_ns >= plant_estop), "the e-stop stays latched at the plant"
    back_under = next(st.stamp_ns for st in states if st.stamp_ns > flagged and abs(st.Xdot[2]) <= A)
    assert all(abs(st.Xdot[2]) <= A for st in states if st.stamp_ns >= back_under)
    resting = [st for st in states if math.hypot(st.Xdot[0], st.Xdot[1]) < 0.05 and abs(st.Xdot[2]) < 0.05
               and st.stamp_ns > plant_estop]
    rest_ns = next(st.stamp_ns for st in resting
                   if all(math.hypot(q.Xdot[0], q.Xdot[1]) < 0.05 and abs(q.Xdot[2]) < 0.05
                          for q in states if q.stamp_ns >= st.stamp_ns))
    last = states[-1]
    assert math.hypot(last.Xdot[0], last.Xdot[1]) < 0.01 and abs(last.Xdot[2]) < 0.01, "at rest at the end"
    assert "stop_estop" in " ".join(s["events"]["controller"])
    # The figures, shown with -s.
    print(f"\n  eq13-step unconstrained: crossing at {first_cross / 1e9:.3f} s, flagged at "
          f"{flagged / 1e9:.3f} s (+{(flagged - first_cross) / 1e6:.0f} ms run clock), plant e-stopped at "
          f"{plant_estop / 1e9:.3f} s (+{(plant_estop - first_cross) / 1e6:.0f} ms), |θ̇| ≤ a from "
          f"{back_under / 1e9:.3f} s, at rest (<0.05) from {rest_ns / 1e9:.3f} s "
          f"({(rest_ns - plant_estop) / 1e9:.2f} s after the plant's e-stop); peak {final.peak:.3f} rad/s, "
          f"{final.violations} samples over a")


def test_safe_gains_trip_nothing(run_args):
    code, s, watch, probe, _ = run_with_monitor(
        run_args, "safe", "--scenario", "eq13-step", "--gains", "paper-safe", duration=12.0)
    assert code == 0, s["failures"]
    states = ordered(watch)
    assert max(abs(st.Xdot[2]) for st in states) < A
    assert probe.ready_state_ns < 10_000_000_000, "the monitor must be up before the heading step at 10 s"
    assert probe.monitor_estops() == [], "no e-stop, not even when the run ends and the services stop"
    assert probe.statuses and all(not m.estop and m.violations == 0 for _, m in probe.statuses)
    assert not any(st.estop for st in states)


# -- (b) a killed controller ------------------------------------------------------------------

def test_killed_controller_latches_the_estop_within_its_deadline(run_args):
    timing = {}

    def kill(stack, watch, probe):
        assert watch.wait_state(3_000_000_000, timeout=60)
        timing["kill"] = time.monotonic()
        timing["kill_state_ns"] = watch.last_state_ns
        stack.kill("controller", signal.SIGKILL)
        timing["trip"] = probe.wait_estop(lambda m: m.source == "monitor" and m.engaged, timeout=5)

    code, s, watch, probe, _ = run_with_monitor(
        run_args, "kill", "--scenario", "eq13-step", "--gains", "paper-safe", hook=kill, duration=6.0)
    assert code == EXIT_FAILED and all("controller died" in f for f in s["failures"]), s["failures"]
    assert timing["trip"] is not None, "no e-stop after the controller was killed"
    t_trip, trip = timing["trip"]
    latency = t_trip - timing["kill"]
    assert "controller" in trip.reason, trip.reason
    assert latency < 1.0, f"e-stop {latency:.3f} s after the kill"  # token loss: ms; slack for a loaded VM
    later = probe.monitor_estops()[1:]
    # A sim twin with no commander runs flat out and may take a while to show the e-stop: the
    # monitor then publishes it again (never anything else).
    assert all(m.engaged and m.reason.startswith("re-asserted") for m in later), [m.reason for m in later]
    # Not asserted: when the twin shows it. Without its commander the sim twin runs flat out (zero
    # force, its watchdog) and may finish the run before the e-stop lands; test (a) checks obedience.
    states = ordered(watch)
    plant_estop = next((st.stamp_ns for st in states if st.estop), math.nan)
    # The figures, shown with -s.
    print(f"\n  controller SIGKILL at t={timing['kill_state_ns'] / 1e9:.3f} s -> e-stop on the bus after "
          f"{latency * 1e3:.1f} ms wall ({trip.reason!r}, stamped {trip.stamp_ns / 1e9:.3f} s); the twin "
          f"reports it from {plant_estop / 1e9:.3f} s; {len(later)} re-assertion(s)")


# -- (c) cushion estop by hand ----------------------------------------------------------------

def estop_cli(target, *argv: str) -> subprocess.CompletedProcess:
    """`cushion estop` against `target`: a Stack (with the operator's credentials when it has any, never the
    deployment key unless given) or the endpoint of a router without access control."""
    where = ["--connect", target] if isinstance(target, str) else ["--connect", target.endpoint,
                                                                    *target.auth_args(OPERATOR)]
    return subprocess.run([sys.executable, "-m", "services.monitor.estop_cli", *where, *argv],
                          capture_output=True, text=True, timeout=30)


def test_cushion_estop_engages_and_resets_and_only_allowed_sources_reset(run_args):
    out = {}

    def by_hand(stack, watch, probe):
        # After the path's end (20 s): the reference holds still, so the reset does not make the
        # controller chase a reference that went on without the robot (that catch-up exceeds a).
        assert watch.wait_state(20_500_000_000, timeout=60)
        out["engage"] = estop_cli(stack, "--reason", "hand on the button")
        # The CLI returns on the monitor's answer; the plant shows the e-stop a tick or more later.
        # Wait for that (bounded) before the intruder's reset, which also reaches the plant.
        with watch.cond:
            watch.cond.wait_for(lambda: (st := watch.states.get(watch.last_state_ns)) is not None and st.estop, 10)
        t_engaged = watch.last_state_ns
        out["intruder"] = estop_cli(stack, "--reset", "--source", "intruder")
        out["still"] = probe.statuses[-1][1]
        t_before_reset = watch.last_state_ns
        key = str(stack.log_dir.parent / "auth.key")  # the run's deployment key: resets need it
        out["reset"] = estop_cli(stack, "--reset", "--auth-key", key)
        t_reset = watch.last_state_ns
        assert watch.wait_state(t_reset + 200_000_000, timeout=30)
        out["window"] = (t_engaged, t_before_reset)
        out["diag"] = probe.node.get("diag/monitor", ServiceStatus, timeout=2.0)[0]
        stack.stop("twin")  # enough: end the run

    code, s, watch, probe, _ = run_with_monitor(run_args, "hand", "--scenario", "eq13-step", "--gains", "paper-safe",
                                                hook=by_hand, duration=60.0)
    # The hook ends the run early (it stops the twin once the reset is seen): the run did not cover its
    # 60 s, and that is its only failure; the e-stop it engaged was reset.
    assert code == EXIT_FAILED and s["failures"] and all("the run covered" in f for f in s["failures"]), s["failures"]
    assert s["stopped_by"] is not None and not s["stopped_by"]["latched_at_end"]
    e, i, r = out["engage"], out["intruder"], out["reset"]
    assert e.returncode == 0 and e.stdout.count("\n") == 1, (e.stdout, e.stderr)
    assert "engaged by user" in e.stdout and "estop=on" in e.stdout, e.stdout
    assert i.returncode == 1 and "REFUSED" in i.stdout and "intruder" in i.stdout, (i.stdout, i.stderr)
    assert out["still"].estop, "after the refused reset the monitor still reports the e-stop"
    assert r.returncode == 0 and "reset by user" in r.stdout and "estop=off" in r.stdout, (r.stdout, r.stderr)
    # The monitor's answers (re-assertions aside: the intruder's reset reaches the plant too, which
    # may then show no e-stop for a moment, and the monitor publishes it again).
    mon = [m for m in probe.monitor_estops() if not m.reason.startswith(REASSERT_PREFIX)]
    assert [m.engaged for m in mon[:3]] == [True, True, False], [m.reason for m in mon]
    assert mon[0].reason == "engaged by user: hand on the button"
    assert "refused" in mon[1].reason and mon[2].reason == "reset by user: manual reset"
    assert mon[3:] == [], [m.reason for m in mon]
    # The plant obeyed both ways.
    states = ordered(watch)
    t_engaged, t_before_reset = out["window"]
    assert any(st.estop for st in states if st.stamp_ns <= t_engaged)
    assert any(not st.estop for st in states if st.stamp_ns > t_before_reset), "the plant was reset"
    # The figures, shown with -s.
    print(f"\n  cushion estop: {e.stdout.strip()}\n                 {i.stdout.strip()}\n"
          f"                 {r.stdout.strip()}")
    assert out["diag"].rejected.get("safety/estop") == 1 and out["diag"].extra["refused_resets"] == 1


def test_cushion_estop_without_a_router_says_so_and_exits_1():
    r = subprocess.run([sys.executable, "-m", "services.monitor.estop_cli", "--connect", "tcp/127.0.0.1:9"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and r.stdout.count("\n") == 1 and "cannot reach the zenoh router" in r.stdout


def test_cushion_estop_with_no_monitor_proves_delivery_through_the_router(tmp_path):
    from services.runtime.launch import Stack

    with Stack(tmp_path / "logs") as stack:
        endpoint = stack.start_router()
        r = estop_cli(endpoint, "--timeout", "1")
    assert r.returncode == 0 and "delivered through the router" in r.stdout, (r.stdout, r.stderr)
