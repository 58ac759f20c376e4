"""Faults on the distributed stack: a killed controller, and bad bytes on cmd/wheels."""

import math
import signal
from pathlib import Path

import pytest
import zenoh

from schemas import Keys
from services.common.limits import A_SAFE
from services.common.model import wheel_speeds
from services.run.cli import run
from twin.plant import TwinParams

pytestmark = pytest.mark.integration

#: The stopping-distance budget at 0.5 m/s (m): a lost controller or reference, or an e-stop (README, Safety).
STOP_BUDGET_M = 0.30


def test_killed_controller_makes_the_twin_drop_its_command_within_100ms_and_brake_to_rest_within_budget(run_args):
    seen = {}

    def kill_mid_run(stack, watch):
        assert watch.wait_state(5_000_000_000, timeout=60), "the run did not reach t = 5 s"
        stack.kill("controller", signal.SIGKILL)
        seen["watch"] = watch

    # The monitor only observes: this is the twin's own watchdog (test_monitor covers the e-stop).
    args = run_args("--scenario", "eq28", "--monitor", "observe", name="kill")
    args.duration = 10.0
    code, s = run(args, on_started=kill_mid_run)
    assert code == 1, "a run whose controller died has failed"
    assert any("controller died" in f for f in s["failures"])
    # The summary says the command went stale, and when.
    assert s["cmd_stale"]["stale_steps"] > 0
    assert s["cmd_stale"]["first_stale_t_s"] >= 5.0
    assert any("stale" in e for e in s["cmd_stale"]["events"]), s["cmd_stale"]["events"]
    assert s["sim_time_s"] == pytest.approx(10.0), "the twin keeps running without its controller"
    # From the recorded states: the last tick that obeyed a command, then the command dropped within 100 ms.
    states = [seen["watch"].states[t] for t in sorted(seen["watch"].states)]
    last_obeyed = max(st.stamp_ns for st in states if not st.cmd_stale and st.stamp_ns > 0)
    first_stale = next(st for st in states if st.stamp_ns > last_obeyed and st.cmd_stale)
    assert (first_stale.stamp_ns - last_obeyed) / 1e9 <= 0.100
    # No coasting (it coasted 0.5 s, then held: 0.665 m): from the first stale tick on the plant holds, each
    # wheel braking against its own rim speed, f = −brake_c · w (a state carries the force of the period
    # that ended at its stamp, decided from the rim speeds of the state before).
    p = TwinParams()
    pairs = [(a, b) for a, b in zip(states, states[1:], strict=False) if b.stamp_ns >= first_stale.stamp_ns]
    for a, b in pairs:
        w = wheel_speeds(a.X[2], a.Xdot, 0.45)
        assert b.u_applied == pytest.approx(tuple(-p.brake_c * w), abs=1e-9), (b.stamp_ns, b.u_applied)
    assert max(abs(st.Xdot[2]) for st in states) <= A_SAFE
    last = states[-1]
    assert math.hypot(last.Xdot[0], last.Xdot[1]) < 0.01 and abs(last.Xdot[2]) < 0.01, "held at rest"
    # The stopping-distance budget (README, Safety): from the controller's last command, at 0.5 m/s, to rest.
    t_loss = last_obeyed - round(p.cmd_timeout_s * 1e9)  # the watchdog is inclusive: that command's stamp
    during = [st for st in states if st.stamp_ns >= t_loss]
    assert math.hypot(during[0].Xdot[0], during[0].Xdot[1]) == pytest.approx(0.5, abs=0.01), "at 0.5 m/s"
    rest = next(st for st in during if math.hypot(st.Xdot[0], st.Xdot[1]) < 0.01 and abs(st.Xdot[2]) < 0.01)
    moving = [st for st in during if st.stamp_ns <= rest.stamp_ns]
    dist = sum(math.hypot(b.X[0] - a.X[0], b.X[1] - a.X[1]) for a, b in zip(moving, moving[1:], strict=False))
    print(f"controller lost at {t_loss / 1e9:.3f} s: at rest after {dist:.3f} m, "
          f"{(rest.stamp_ns - t_loss) / 1e9:.3f} s")
    assert dist <= STOP_BUDGET_M, f"{dist:.3f} m to rest, budget {STOP_BUDGET_M} m"
    assert max(abs(st.Xdot[2]) for st in moving) <= A_SAFE


BAD_PAYLOADS = {
    "garbage": b"\x00\x17\xffnot json at all",
    "nan": b'{"stamp_ns": 0, "f1": NaN, "f2": 0.0, "f3": 0.0}',
    "wrong_length": b'{"stamp_ns": 0, "f1": [1.0, 2.0], "f2": 0.0, "f3": 0.0}',
    "wrong_type": b'{"stamp_ns": 0, "f1": "ten newtons", "f2": 0.0, "f3": 0.0}',
}


def test_bad_commands_are_rejected_counted_and_the_twin_keeps_running(run_args):
    def inject(stack, watch):
        assert watch.wait_state(2_000_000_000, timeout=60)
        # The run's access control admits cmd/wheels only from the controller's principal: a second session
        # with its credentials (a controller gone wrong) sends what strict decoding must reject.
        with zenoh.open(stack.client_config("controller")) as s:
            for payload in BAD_PAYLOADS.values():
                s.put(Keys("r1")["cmd/wheels"], payload, congestion_control=zenoh.CongestionControl.BLOCK)

    args = run_args("--scenario", "eq13-step", name="bad")
    args.duration = 6.0
    code, s = run(args, on_started=inject)
    assert code == 0, s["failures"]
    assert s["rejected_by_service"]["twin"] == len(BAD_PAYLOADS)
    assert s["sim_time_s"] == pytest.approx(6.0)
    text = (Path(args.out) / "logs" / "twin.log").read_text()
    for needle in ("malformed", "Expected `float`, got `array`", "Expected `float`, got `str`"):
        assert needle in text, f"twin log lacks the reason {needle!r}"


def test_killed_reference_makes_the_controller_stop_the_robot_safely(run_args):
    seen = {}

    def kill_reference(stack, watch):
        assert watch.wait_state(5_000_000_000, timeout=60)
        stack.kill("reference", signal.SIGKILL)
        seen["watch"] = watch

    # The monitor only observes: this is the controller's own stale-reference stop.
    args = run_args("--scenario", "eq28", "--monitor", "observe", name="noref")
    args.duration = 15.0  # the kill near 5 s, the stop within 1 s, then 3 s at rest: 15 s covers it
    code, s = run(args, on_started=kill_reference)
    assert code == 1 and any("reference died" in f for f in s["failures"])
    events = " | ".join(s["events"]["controller"])
    assert "reference source lost" in events and "track -> stop_stale_ref" in events
    watch = seen["watch"]
    states = [watch.states[t] for t in sorted(watch.states)]
    assert max(abs(st.Xdot[2]) for st in states) <= A_SAFE
    # The sim runs several times faster than real time, so the kill lands some way after 5 s:
    # judge from the last reference that was published, not from the wall clock.
    last_ref_s = max(watch.refs) / 1e9
    settled = [st for st in states if st.stamp_ns / 1e9 >= last_ref_s + 0.15 + 3.0]
    assert settled, f"the kill landed too late (last reference at {last_ref_s:.1f} s of {args.duration:g} s)"
    assert all(math.hypot(st.Xdot[0], st.Xdot[1]) < 0.01 for st in settled), "controlled stop: the robot is at rest"
    assert not any(st.cmd_stale for st in settled), "the controller keeps commanding the stop; no watchdog trip"
    # The stopping-distance budget: from the reference sample that was promised and never came, to rest.
    last = watch.refs[max(watch.refs)]
    during = [st for st in states if st.stamp_ns >= (last.next_ns or last.stamp_ns)]
    rest = next(st for st in during if math.hypot(st.Xdot[0], st.Xdot[1]) < 0.01 and abs(st.Xdot[2]) < 0.01)
    moving = [st for st in during if st.stamp_ns <= rest.stamp_ns]
    dist = sum(math.hypot(b.X[0] - a.X[0], b.X[1] - a.X[1]) for a, b in zip(moving, moving[1:], strict=False))
    assert dist <= STOP_BUDGET_M, f"{dist:.3f} m to rest, budget {STOP_BUDGET_M} m"
