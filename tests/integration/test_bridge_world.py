"""A world through the motor bridge: the fuzzy planner and the ultrasonic rangers drive the simulated ODrive, the
rangers cast from the true pose (`sim/truth`), the planner and the controller use the odometry (`state/plant`),
and the monitor sees collisions on `sim/truth`. A short world (the first leg of paper-sim: past its first box,
13 s), run once through the bridge and compared with the twin of the same cores in-process; the full-length
side by side on the distributed twin (wall clock), eq28 and paper-sim, is `python -m tests.bench bridge_world`."""

import json

import pytest

from services.common.limits import A_SAFE
from services.run.cli import parser
from tests.bridge_world import loaded_stack, side_run, table

pytestmark = pytest.mark.integration

#: paper-sim's room and obstacles, the goal past its first box (above it, to the left): the planner turns away
#: from the box (min clearance 0.26 m in the in-process run) and arrives after 13.0 s.
SHORT = {"name": "paper-sim-leg", "room": [14.0, 10.0], "start": [1.0, 1.0, 0.785398], "goal": [3.0, 6.5],
         "obstacles": [{"type": "box", "center": [3.4, 4.0], "size": [1.2, 2.0]},
                       {"type": "circle", "center": [6.8, 2.6], "radius": 0.8},
                       {"type": "box", "center": [8.2, 6.6], "size": [1.6, 1.2]},
                       {"type": "circle", "center": [11.2, 5.0], "radius": 0.7}],
         "speed": 0.5, "time_limit": 30}


@pytest.fixture(scope="module")
def leg(tmp_path_factory):
    d = tmp_path_factory.mktemp("bridge_world")
    f = d / "leg.json"
    f.write_text(json.dumps(SHORT))

    def make(*argv, name="run"):
        return parser().parse_args([*argv, "--out", str(d / name)])

    # Observing (the monitor reports, the controller does not stop on a late status): on a loaded shared machine
    # a wall-clock run is at the mercy of the scheduler, and what is compared here is the world run.
    robot = side_run(make, ["--scenario", str(f), "--plant", "robot", "--gains", "paper-safe", "--no-record",
                            "--monitor", "observe", "--stack", loaded_stack(d)], "robot")
    from services.sim.worldsim import simulate_world
    from twin.scenario import load_scenarios

    # The planner node's schedule: called every 50 ms, deciding every 0.2 s.
    twin = simulate_world(load_scenarios(f)[0], "fuzzy", gains="paper-safe", planner_period_s=0.05, record=False)
    print("\n" + table([robot["row"]]))
    print({k: robot["row"][k] for k in ("t_max_abs_theta_dot_s", "t_true_max_abs_theta_dot_s", "skipped_periods",
                                        "states")})
    print(f"in-process twin: arrival {twin.metrics['arrival_t_s']:.2f} s, min clearance "
          f"{twin.metrics['min_clearance_m']:.3f} m, max |θ̇| {twin.metrics['max_abs_theta_dot']:.4f} rad/s")
    return robot, twin.metrics


def kept_real_time(r) -> None:
    """Skip (saying why) when the bridge fell behind real time for more than 1% of its periods: on the wall clock
    the loop is then the scheduler's, not the controller's (seen once with a load average of 13 on two cores:
    states at 176 Hz, |θ̇| 0.84 rad/s on the odometry), and the comparison with the twin says nothing."""
    if r["skipped_periods"] is None or r["skipped_periods"] > 0.01 * r["states"]:
        pytest.skip(f"the bridge skipped {r['skipped_periods']} of {r['states']} control periods (starved): "
                    f"max |θ̇| {r['max_abs_theta_dot']:.4f} rad/s, states {r['state_plant_hz']} Hz")


def test_the_robot_reaches_the_goal_within_a_and_sees_no_collision_on_the_truth(leg):
    robot, _ = leg
    r, s = robot["row"], robot["summary"]
    assert robot["code"] == 0, (s["failures"], s["safety"]["estops"])
    assert r["reached"] and s["rejected_messages"] == 0
    # Collisions were observed (the simulated ODrive's sim/truth reached the monitor and the summary) and none
    # happened; the clearance is the true pose's, never the odometry's.
    assert r["collisions_observed"] and r["collisions"] == 0 and r["min_clearance_m"] > 0.05
    assert r["monitor_collisions"] == "observed" and r["truth_samples"] > 0
    assert any(line.startswith("  collisions        observed on sim/truth")
               for line in _text(s).splitlines())
    # The rangers cast from the truth on every grid tick: none was skipped for want of a fresh sim/truth.
    assert "no reading" not in " ".join(s["events"].get("ultrasonics", []))
    kept_real_time(r)
    # |θ̇| ≤ a on the odometry the controller used and on the truth, and for the monitor (observing: what it
    # would have stopped for).
    assert r["max_abs_theta_dot"] <= A_SAFE and r["true_max_abs_theta_dot"] <= A_SAFE
    assert s["safety"]["monitor_violations"] == 0


def test_the_robot_arrives_as_the_twin_does(leg):
    """Same cores, odometry instead of the true state, on the wall clock: the same arrival (within 1 s) and
    clearance (within 10 cm; measured 13.13 s and 0.303 m against 12.98 s and 0.264 m in-process)."""
    robot, twin = leg
    r = robot["row"]
    assert twin["reached_goal"]
    kept_real_time(r)
    assert abs(r["arrival_s"] - twin["arrival_t_s"]) < 1.0, (r["arrival_s"], twin["arrival_t_s"])
    assert abs(r["min_clearance_m"] - twin["min_clearance_m"]) < 0.1


def test_the_rates_on_the_bus_and_on_the_can_link(leg):
    """state/plant and cmd/wheels at the 200 Hz control rate, sim/truth at the simulated ODrive's 100 Hz, ranges
    at 20 Hz; on the CAN link the bridge hears per axis a heartbeat (10 Hz) and an encoder estimate (100 Hz), and
    sends per axis one Set_Input_Torque per control period (200 Hz)."""
    r = leg[0]["row"]
    kept_real_time(r)
    assert 170 <= r["state_plant_hz"] <= 205 and 170 <= r["cmd_wheels_hz"] <= 205
    assert 80 <= r["sim_truth_hz"] <= 105 and 17 <= r["sense_ranges_hz"] <= 21
    assert r["bridge_rx_hz"] is not None and 3 * 100 <= r["bridge_rx_hz"] <= 3 * 115
    assert r["odrive_rx_hz"] is not None and 3 * 180 <= r["odrive_rx_hz"] <= 3 * 210


def _text(s):
    from services.run.summary import format_summary

    return format_summary(s)
