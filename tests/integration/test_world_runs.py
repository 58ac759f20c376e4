"""World scenarios on the distributed stack: planner + ultrasonics + controller + twin, each a process."""

import math
import signal

import pytest

from services.run import run

pytestmark = pytest.mark.integration


def test_killed_ultrasonics_make_the_planner_stop_the_robot(run_args):
    seen = {}

    def kill_sensors(stack, watch):
        assert watch.wait_state(3_000_000_000, timeout=60)
        stack.kill("ultrasonics", signal.SIGKILL)
        seen["watch"] = watch

    args = run_args("--scenario", "paper-sim", name="nosonar")
    args.duration = 25.0
    code, s = run(args, on_started=kill_sensors)
    assert code == 1 and any("ultrasonics died" in f for f in s["failures"])
    planner_events = " | ".join(s["events"]["planner"])
    assert "ultrasonics lost" in planner_events and "ranges stale" in planner_events
    watch = seen["watch"]
    # From the time the planner declared the ranges stale (deadline 0.25 s after the last
    # reading), the reference brakes to rest and the controller follows it.
    stale_refs = sorted(t for t, r in watch.refs.items() if r.mode == "stop")
    assert stale_refs, "the planner publishes a stop reference"
    t_stale = stale_refs[0] / 1e9
    settled = [st for t, st in sorted(watch.states.items()) if t / 1e9 >= t_stale + 4.0]
    assert settled, f"the kill landed too late (stale at {t_stale:.1f} s of 25 s)"
    assert all(math.hypot(st.Xdot[0], st.Xdot[1]) < 0.02 for st in settled), "the robot is at rest"
    assert max(abs(st.Xdot[2]) for st in watch.states.values()) <= math.pi / 6
    assert s["navigation"]["collisions"] == 0
