"""Safety against forged messages and any one process's death, on the distributed stack.

A second zenoh session on the run's router, with a legitimate principal's zenoh credentials (the run's
access control admits nobody else) but without the run's deployment key, replays the attacks measured
before resets were authenticated: forged resets naming the monitor or the user (the operator's
credentials, which may put safety/estop), a forged "done" for the controller before killing it (the
controller's credentials: a compromised controller host). And the latch must outlive any one
process: SIGKILL of the monitor is a controlled stop, and a controller started after an e-stop
starts stopped. Each run is short (`--duration` a few seconds where the property allows).
"""

from __future__ import annotations

import math
import signal
import threading
import time
from pathlib import Path

import pytest

from schemas import EStop, ServiceStatus, WheelForces
from services.common.limits import A_SAFE
from services.run.cli import EXIT_FAILED, run
from services.runtime.bus import Node, wait_alive
from services.runtime.security import OPERATOR
from tests.integration.test_monitor import Probe, estop_cli, ordered

pytestmark = pytest.mark.integration

S = 1_000_000_000


def key_of(stack) -> str:
    return str(Path(stack.log_dir).parent / "auth.key")  # cushion run writes it in the run directory


class Stranger:
    """A session with the operator's zenoh credentials (it may put safety/estop) but without the key."""

    def __init__(self, stack) -> None:
        self.node = Node("stranger", "r1", stack.client_config(OPERATOR))
        self.node.open()
        self.estop = self.node.publisher("safety/estop")
        self.node.alive_services(timeout=1.0)  # a round trip: the router knows our publisher now

    def forge_reset(self, stamp_ns: int, source: str, n: int = 3) -> None:
        for _ in range(n):
            self.estop.put(EStop(stamp_ns=stamp_ns, engaged=False, source=source, reason="forged"))

    def close(self) -> None:
        self.node.close()


def run_stack(run_args, name: str, hook, *argv: str, duration: float):
    probe, seen = Probe(), {}

    def on_started(stack, watch):
        seen["watch"] = watch
        probe.open(stack)
        assert not wait_alive(probe.node, ["monitor"], timeout=20), stack.procs["monitor"].tail()
        hook(stack, watch, probe)

    args = run_args(*argv, name=name)
    args.duration, args.record = duration, False
    try:
        code, summary = run(args, on_started=on_started)
    finally:
        probe.close()
    return code, summary, seen["watch"], probe


def wait_for(pred, timeout: float, cond) -> bool:
    with cond:
        return cond.wait_for(pred, timeout)


def plant_estop_from(watch, t_ns: int, timeout: float = 10.0) -> int | None:
    """The first plant state at or after t_ns that reports the e-stop (its stamp), waiting for it."""
    def found():
        return next((st.stamp_ns for st in ordered(watch) if st.stamp_ns >= t_ns and st.estop), None)

    wait_for(lambda: found() is not None, timeout, watch.cond)
    return found()


def test_forged_resets_are_refused_and_the_robot_stays_stopped_and_the_keyed_reset_works(run_args):
    out = {}

    def attack(stack, watch, probe):
        # After eq13-step's path (20 s), as test_monitor's reset test: the reference holds still.
        assert watch.wait_state(20 * S, timeout=120)
        e = estop_cli(stack, "--reason", "operator")  # engaging needs no key
        assert e.returncode == 0, (e.stdout, e.stderr)
        t_on = plant_estop_from(watch, 0)
        assert t_on is not None, "the plant never showed the operator's e-stop"
        stranger = Stranger(stack)
        try:
            for source in ("monitor", "user"):  # the measured attacks: a "monitor" reset, a "user" reset
                stranger.forge_reset(watch.last_state_ns, source)
            t_forged = watch.last_state_ns
        finally:
            stranger.close()
        assert watch.wait_state(t_forged + S // 2, timeout=30)
        out["stopped"] = (t_on, watch.last_state_ns)
        out["no_key"] = estop_cli(stack, "--reset")  # the operator tool without the key
        out["reset"] = estop_cli(stack, "--reset", "--auth-key", key_of(stack))
        t_reset = watch.last_state_ns
        assert watch.wait_state(t_reset + S // 5, timeout=30)
        out["after"] = t_reset
        out["diags"] = {s: probe.node.get(f"diag/{s}", ServiceStatus, timeout=2.0)[0]
                        for s in ("twin", "controller", "monitor")}
        # A genuine reset played back after a new e-stop is refused (it is not newer than the last).
        genuine = next(m for _, m in probe.estops if not m.engaged and m.source == "user" and m.auth)
        assert estop_cli(stack, "--reason", "again").returncode == 0
        t_again = plant_estop_from(watch, t_reset + S // 5)
        replay = Stranger(stack)
        try:
            replay.estop.put(genuine)  # renumbered on the way out, so the tag no longer fits either
            replay.node.session.put(replay.node.keys["safety/estop"], _raw(genuine))  # byte-for-byte
        finally:
            replay.close()
        assert watch.wait_state(watch.last_state_ns + S // 2, timeout=30)
        out["replayed"] = (t_again, watch.last_state_ns)
        stack.stop("twin")  # enough: end the run

    code, s, watch, probe = run_stack(run_args, "forged-reset", attack, "--scenario", "eq13-step",
                                      "--gains", "paper-safe", duration=90.0)
    # The hook ends the run early (it stops the twin): the run did not cover its 90 s, the only failure.
    assert code == EXIT_FAILED and s["failures"] and all("the run covered" in f for f in s["failures"]), s["failures"]
    states = ordered(watch)
    t_on, t_end = out["stopped"]
    held = [st for st in states if t_on <= st.stamp_ns <= t_end]
    assert held and all(st.estop for st in held), "a forged reset released the plant"
    assert max(abs(st.Xdot[2]) for st in states) <= A_SAFE
    n = out["no_key"]
    assert n.returncode == 1 and "REFUSED" in n.stdout and "not authenticated" in n.stdout, n.stdout
    r = out["reset"]
    assert r.returncode == 0 and "estop=off" in r.stdout, (r.stdout, r.stderr)
    assert any(not st.estop for st in states if st.stamp_ns > out["after"]), "the keyed reset released the plant"
    t_again, t_last = out["replayed"]
    assert t_again is not None and all(st.estop for st in states if t_again <= st.stamp_ns <= t_last), \
        "a replayed reset released the plant"
    d = out["diags"]
    # Three forged "monitor" and three "user" resets, and the keyless one: refused and counted everywhere.
    for svc in ("twin", "controller"):
        assert d[svc].rejected.get("safety/estop", 0) >= 7, (svc, d[svc].rejected, d[svc].events)
    assert d["monitor"].extra["refused_resets"] >= 7, d["monitor"].extra
    print(f"\n  forged resets refused: twin {d['twin'].rejected}, controller {d['controller'].rejected}, "
          f"monitor {d['monitor'].extra['refused_resets']:g}; keyed reset: {r.stdout.strip()}")


def _raw(msg: EStop) -> bytes:
    from schemas import codec

    return codec.encode(msg)


def test_a_forged_done_does_not_exempt_a_killed_controller(run_args):
    out = {}

    def attack(stack, watch, probe):
        assert watch.wait_state(S, timeout=60)
        # Each forged "done" from a session with its service's own zenoh credentials (the access control lets
        # nobody else put diag/<service>) but without the key: a compromised host, not the service.
        strangers = {svc: Node("stranger", "r1", stack.client_config(svc)) for svc in ("controller", "twin")}
        for s in strangers.values():
            s.open()
        try:
            for svc, s in strangers.items():  # the twin's "done" used to downgrade every liveliness finding
                s.alive_services(timeout=1.0)
                forged = ServiceStatus(stamp_ns=watch.last_state_ns, service=svc, state="done")
                s.session.put(s.keys.diag(svc), _raw_status(forged))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # the monitor counts the forged "done" it refused
                mon = probe.node.get("diag/monitor", ServiceStatus, timeout=1.0)
                if mon and mon[0].rejected.get("diag/controller", 0) >= 1:
                    break
                time.sleep(0.05)
            out["monitor_diag"] = mon[0]
        finally:
            for s in strangers.values():
                s.close()
        out["kill"] = time.monotonic()
        stack.kill("controller", signal.SIGKILL)
        out["trip"] = probe.wait_estop(lambda m: m.source == "monitor" and m.engaged, timeout=5)

    code, s, watch, probe = run_stack(run_args, "forged-done", attack, "--scenario", "eq28", "--gains", "paper-safe",
                                      duration=4.0)
    assert code == 1 and any("controller died" in f for f in s["failures"]), s["failures"]
    assert out["trip"] is not None, "no e-stop after the controller was killed"
    t_trip, trip = out["trip"]
    assert "controller" in trip.reason, trip.reason
    assert t_trip - out["kill"] < 1.0
    assert out["monitor_diag"].rejected.get("diag/controller", 0) >= 1, out["monitor_diag"].rejected
    print(f"\n  forged 'done' refused; controller SIGKILL -> {trip.reason!r} "
          f"after {1e3 * (t_trip - out['kill']):.1f} ms")


def _raw_status(msg: ServiceStatus) -> bytes:
    from schemas import codec

    return codec.encode(msg)


def test_a_killed_monitor_is_a_controlled_stop_within_the_bound(run_args):
    out = {}

    def kill(stack, watch, probe):
        assert watch.wait_state(3 * S // 2, timeout=60)
        out["kill_ns"] = watch.last_state_ns
        stack.kill("monitor", signal.SIGKILL)
        out["stop_ns"] = plant_estop_from(watch, out["kill_ns"])

    code, s, watch, probe = run_stack(run_args, "kill-monitor", kill, "--scenario", "eq28", "--gains", "paper-safe",
                                      duration=4.0)
    assert code == 1 and any("monitor died" in f for f in s["failures"]), s["failures"]
    assert out["stop_ns"] is not None, "the plant never stopped after the monitor was killed"
    delay = (out["stop_ns"] - out["kill_ns"]) / S
    assert delay <= 0.3, f"the plant stopped {delay:.3f} s (run clock) after the monitor was killed"
    states = ordered(watch)
    assert max(abs(st.Xdot[2]) for st in states) <= A_SAFE
    after = [st for st in states if st.stamp_ns >= out["stop_ns"]]
    assert all(st.estop for st in after), "the stop is latched"
    speed = [math.hypot(st.Xdot[0], st.Xdot[1]) for st in after]
    assert speed[-1] < 0.5 * speed[0] or speed[-1] < 0.01, (speed[0], speed[-1])
    lost = [e for e in s["safety"]["estops"] if e["engaged"] and e["source"] == "twin"]
    assert lost and "monitor" in lost[0]["reason"], s["safety"]["estops"]
    print(f"\n  monitor SIGKILL at t={out['kill_ns'] / S:.3f} s -> plant e-stop at {out['stop_ns'] / S:.3f} s "
          f"({lost[0]['reason']!r}); speed {speed[0]:.3f} -> {speed[-1]:.4f} m/s; summary e-stops "
          f"{[e['source'] for e in s['safety']['estops']]}")


def test_the_latch_outlives_the_monitor_and_a_late_controller_starts_stopped(run_args):
    out = {}

    def late(stack, watch, probe):
        assert watch.wait_state(S, timeout=60)
        assert estop_cli(stack, "--reason", "operator").returncode == 0
        assert plant_estop_from(watch, 0) is not None
        stack.kill("monitor", signal.SIGKILL)
        assert stack.wait("monitor", 10) is not None
        out["served"] = probe.node.get("safety/estop", EStop, timeout=2.0)
        stack.start("controller#late", ["--gains", "paper-safe", "--clock", "sim", "--auth-key", key_of(stack)])
        deadline = time.monotonic() + 60
        while len(probe.node.get("diag/controller", ServiceStatus, timeout=0.5)) < 2:  # both controllers up
            assert time.monotonic() < deadline, stack.procs["controller#late"].tail()
        stack.kill("controller", signal.SIGKILL)  # from here on every command is the late controller's
        assert stack.wait("controller", 10) is not None
        cmds: list[WheelForces] = []
        cond = threading.Condition()

        def keep(m):
            with cond:
                cmds.append(m)
                cond.notify_all()

        probe.node.subscribe("cmd/wheels", keep)
        assert wait_for(lambda: len(cmds) >= 20, 60, cond), stack.procs["controller#late"].tail()
        out["modes"] = {c.mode for c in cmds}
        out["diag"] = probe.node.get("diag/controller", ServiceStatus, timeout=2.0)
        stack.stop("controller#late")
        stack.stop("twin")  # enough: end the run

    run_stack(run_args, "late-controller", late, "--scenario", "eq28", "--gains", "paper-safe", duration=60.0)
    served = out["served"]
    assert any(m.engaged for m in served), f"nobody serves the e-stop once the monitor is gone: {served}"
    assert any("operator" in m.reason for m in served if m.engaged), [m.reason for m in served]
    assert out["modes"] == {"stop_estop"}, f"the late controller commanded {out['modes']}"
    late_diag = [d for d in out["diag"]]
    assert late_diag and late_diag[0].events and late_diag[0].events[0].startswith("e-stop engaged by"), \
        [d.events[:2] for d in late_diag]
    print(f"\n  after SIGKILL of the monitor, get(safety/estop) -> "
          f"{[(m.source, m.engaged, m.reason) for m in served]}; late controller: {late_diag[0].events[0]!r}, "
          f"modes {out['modes']}")
