"""World scenarios on the distributed stack: planner + ultrasonics + controller + twin, each a process."""

import math
import signal

import pytest

from services.common.limits import A_SAFE
from services.run.cli import run

pytestmark = pytest.mark.integration


def test_killed_ultrasonics_make_the_planner_stop_the_robot(run_args):
    seen = {}

    def kill_sensors(stack, watch):
        assert watch.wait_state(3_000_000_000, timeout=60)
        stack.kill("ultrasonics", signal.SIGKILL)
        seen["watch"] = watch

    # The monitor only observes: this is the planner's own stale-ranges stop.
    args = run_args("--scenario", "paper-sim", "--monitor", "observe", name="nosonar")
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
    assert max(abs(st.Xdot[2]) for st in watch.states.values()) <= A_SAFE
    assert s["navigation"]["collisions"] == 0


@pytest.mark.parametrize("planner", ["fuzzy", "apf"])
def test_distributed_and_in_process_runs_agree(run_args, planner):
    """The same scenario on the bus (5 processes) and in-process on the same cores: same outcome, same path."""
    import numpy as np

    from services.common.gains import Gains
    from services.sim.worldsim import simulate_world
    from twin.scenario import get_scenario

    seen = {}
    code, s = run(run_args("--scenario", "doorway", "--planner", planner, name=f"dist-{planner}"),
                  on_started=lambda stack, watch: seen.setdefault("watch", watch))
    assert code == 0, s["failures"]
    g = s["gains"]
    gains = Gains(tuple(g["kp"]), tuple(g["kd"]), "lmi")  # the gain manager's, as the controller used them
    res = simulate_world(get_scenario("doorway")[0], planner=planner, gains=gains, planner_period_s=0.05)
    nav, m = s["navigation"], res.metrics
    assert nav["reached_goal"] == m["reached_goal"] is True
    assert nav["collisions"] == m["collisions"] == 0
    # Paths within 1 mm at every tick up to arrival (they are the same computation, to rounding).
    watch = seen["watch"]
    stamps = sorted(watch.states)
    X = np.array([watch.states[t].X for t in stamps])
    n = min(len(X), len(res.X))
    assert np.max(np.hypot(*(X[:n, :2] - res.X[:n, :2]).T)) < 1e-3
    assert nav["arrival_t_s"] == pytest.approx(m["time_s"], abs=0.0051)
    assert nav["path_length_m"] == pytest.approx(m["path_length_m"], abs=1e-3)
    assert s["max_abs_theta_dot"] == pytest.approx(m["max_abs_theta_dot"], abs=1e-6)
    assert s["max_abs_theta_dot"] <= A_SAFE
    # The twin's sim/truth: one per tick, stamped as its state, the same pose; the summary's clearance is the
    # truth's (the states carry none), as the in-process run's; the monitor saw the collisions it judged.
    assert set(watch.truths) >= set(stamps) and all(watch.truths[t].X == watch.states[t].X for t in stamps)
    assert all(st.clearance is None for st in watch.states.values())
    assert nav["collisions_observed"] and nav["min_clearance_m"] == pytest.approx(m["min_clearance_m"], abs=2e-3)
    assert s["safety"]["collisions"]["monitor"] == "observed"


def test_bad_scenario_file_is_one_line_and_exit_2(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "b", "room": [8, 6], "start": [0.1, 0.1, 0], "goal": [7, 5], "obstacles": []}')
    proc = subprocess.run([sys.executable, "-m", "services.cli", "run", "--scenario", str(bad), "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "start" in proc.stderr, proc.stderr
