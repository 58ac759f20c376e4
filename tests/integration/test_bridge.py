"""The motor bridge against the simulated ODrive, both real processes, over the loopback CAN link and a real
router: `cushion run --plant robot` tracks eq. (28) as the twin does; a killed bridge leaves the motors to their
watchdog, which disarms them within its timeout, the robot comes to rest and the monitor's e-stop names the bridge;
an axis fault is an e-stop."""

import math
import signal
import threading
import time

import pytest
import zenoh

from schemas import Keys, SimTruth, codec
from services.common.limits import A_SAFE, REST_SPEED
from services.run.cli import EXIT_ESTOP, run
from services.runtime.config import DEPLOY_DIR

pytestmark = pytest.mark.integration

WATCHDOG_S = 0.1  # deploy/params/bridge.toml and the simulated ODrive's default
ENCODER_TIMEOUT_S = 0.15  # not the deployed 0.05 s: the simulator's process stalls on a loaded machine (55 ms measured)


def stack_file(tmp_path, odrive_args: str = "") -> str:
    """The default stack with the bridge's parameters but the encoder timeout (as in test_bridge_faults.py) and
    `odrive_args` (`, "--fault", "..."`) added to the simulated ODrive's."""
    params = (DEPLOY_DIR / "params" / "bridge.toml").read_text()
    assert "\nencoder_timeout_s = 0.05 " in params
    (tmp_path / "bridge.toml").write_text(params.replace("\nencoder_timeout_s = 0.05 ",
                                                         f"\nencoder_timeout_s = {ENCODER_TIMEOUT_S} "))
    text = (DEPLOY_DIR / "stacks" / "twin.toml").read_text()
    odrive = 'args = ["--can", "{can}", "--scenario", "{scenario}", "--load-kg", "{load_kg}"]'
    assert odrive in text and 'params = "../params/bridge.toml"' in text
    text = text.replace(odrive, odrive[:-1] + odrive_args + "]").replace('params = "../params/bridge.toml"',
                                                                         'params = "bridge.toml"')
    (tmp_path / "robot.toml").write_text(text)
    return str(tmp_path / "robot.toml")


class Truth:
    """Collect sim/truth (the simulated robot's true state) on a second session to the run's router."""

    def __init__(self, stack, robot: str = "r1"):
        self.session = zenoh.open(stack.client_config("operator"))  # every principal may read
        self.cond = threading.Condition()
        self.samples: list[tuple[float, SimTruth]] = []  # (monotonic arrival s, message)
        self.session.declare_subscriber(Keys(robot)["sim/truth"], self._on)

    def _on(self, sample):
        msg = codec.decode(SimTruth, sample.payload.to_bytes())
        with self.cond:
            self.samples.append((time.monotonic(), msg))
            self.cond.notify_all()

    def wait(self, pred, timeout: float):
        """The first sample after now satisfying pred (None when timeout s pass first)."""
        start = len(self.samples)
        found = []

        def check():
            for t, m in self.samples[start:]:
                if pred(m):
                    found.append((t, m))
                    return True
            return False

        with self.cond:
            self.cond.wait_for(check, timeout)
        return found[0] if found else None


def test_the_bridge_tracks_eq28_through_the_simulated_odrive(run_args, tmp_path):
    seen = {}

    def hook(stack, watch):
        seen["truth"], seen["watch"] = Truth(stack), watch

    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--plant", "robot", "--stack", stack_file(tmp_path),
                    name="robot")
    args.duration = 5.0
    code, s = run(args, on_started=hook)
    truth = seen["truth"]
    truth.session.close()
    assert code == 0, (s["failures"], s["safety"]["estops"])
    assert s["clock"] == "wall" and 4.5 <= s["sim_time_s"] <= 5.5
    # The twin on the wall clock tracks this straight stretch of eq. (28) exactly; through the bridge the
    # state is the encoder odometry, 5-10 ms old when it is read (measured: RMSE 0.6-3 mm): within 1 cm.
    assert s["rmse"]["x"] < 0.01 and s["rmse"]["y"] < 0.01
    assert s["max_abs_theta_dot"] < 0.05 < A_SAFE
    assert s["safety"]["estop_engaged"] is False and s["rejected_messages"] == 0
    assert s["messages"]["state/plant"] >= 900 and s["messages"]["sim/truth"] > 0
    assert s["events"]["bridge"][-1] == "axes arming -> armed"
    states = seen["watch"].states
    assert {st.source for st in states.values()} == {"robot"}
    assert all(st.clearance is None and st.collision is False for st in states.values())
    # Collisions are seen on the simulated ODrive's sim/truth (eq28 has no obstacles: observed, none).
    assert s["safety"]["collisions"] == {"truth_samples": s["messages"]["sim/truth"], "monitor": "observed"}
    # The odometry against the truth: the last state and the truth sample nearest its stamp (both wall ns; truth
    # every 10 ms, so up to 5 ms apart at 0.5 m/s: 2.5 mm), within 1 cm.
    last = states[max(states)]
    near = min(truth.samples, key=lambda tm: abs(tm[1].stamp_ns - last.stamp_ns))[1]
    assert abs(near.stamp_ns - last.stamp_ns) < 20_000_000
    assert math.hypot(last.X[0] - near.X[0], last.X[1] - near.X[1]) < 0.01, (last.X, near.X)
    assert abs(last.X[2] - near.X[2]) < 0.01


def test_a_killed_bridge_is_disarmed_by_the_axis_watchdogs_and_the_robot_comes_to_rest(run_args, tmp_path):
    seen = {}

    def hook(stack, watch):
        truth = Truth(stack)
        seen["truth"] = truth
        assert watch.wait_state(time.time_ns() + 1_500_000_000, timeout=60), "no states from the bridge"
        moving = truth.wait(lambda m: m.axis_states == (8, 8, 8) and math.hypot(*m.Xdot[:2]) > 0.2, 5.0)
        assert moving, "the robot is not driven"
        t_kill = time.monotonic()
        stack.kill("bridge", signal.SIGKILL)
        idle = truth.wait(lambda m: m.axis_states == (1, 1, 1), 5.0)
        assert idle, "the axes were never disarmed"
        seen["kill_to_idle_s"] = idle[0] - t_kill
        seen["idle"] = idle[1]
        rest = truth.wait(lambda m: math.hypot(*m.Xdot[:2]) < REST_SPEED and abs(m.Xdot[2]) < 0.01, 20.0)
        assert rest, "the robot did not come to rest"
        seen["rest_s"] = rest[0] - t_kill
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(watch.diags.get("odrive").extra.keys()
                                                  & {"watchdog_trip_after_s_1", "watchdog_trip_after_s_2",
                                                     "watchdog_trip_after_s_3"}) < 3:
            time.sleep(0.05)  # the simulated ODrive publishes its diagnostics at each trip
        seen["diag"] = watch.diags["odrive"]

    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--plant", "robot", "--stack", stack_file(tmp_path),
                    name="kill")
    args.duration = 60.0
    code, s = run(args, on_started=hook)
    seen["truth"].session.close()
    assert code == 1 and any("bridge exited with code -9" in f for f in s["failures"]), s["failures"]
    # The bridge is critical in the robot stack: the enforcing monitor stops the run naming it.
    first = s["stopped_by"]
    assert first["source"] == "monitor" and "critical service bridge lost" in first["reason"], s["safety"]["estops"]
    extra = seen["diag"].extra
    trips = [extra[f"watchdog_trip_after_s_{i}"] for i in (1, 2, 3)]
    print(f"watchdog trips after the last frame: {trips} s; kill -> all IDLE on sim/truth "
          f"{seen['kill_to_idle_s']:.3f} s; kill -> at rest {seen['rest_s']:.2f} s")
    # Each axis disarms once watchdog_timeout_s has passed since its last frame (to the simulator's 1 ms step).
    for t in trips:
        assert WATCHDOG_S <= t <= WATCHDOG_S + 0.01
    assert seen["idle"].watchdog_trips >= 3
    # Seen from outside: the kill (at most one control period after the last frame), the trip, one sim/truth
    # period (10 ms) and delivery; generous for a loaded machine.
    assert seen["kill_to_idle_s"] <= WATCHDOG_S + 0.25


def test_an_axis_fault_is_an_estop_naming_the_axis_and_the_robot_stops(run_args, tmp_path):
    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--plant", "robot", "--stack",
                    stack_file(tmp_path, ', "--fault", "axis-error:2:2.5"'), name="fault")
    args.duration = 8.0
    seen = {}
    code, s = run(args, on_started=lambda stack, watch: seen.update(watch=watch))
    assert code == EXIT_ESTOP and not s["failures"], s["failures"]  # completed, with the bridge's e-stop
    estops = [e for e in s["safety"]["estops"] if e["engaged"]]
    assert estops and estops[0]["source"] == "bridge", estops
    assert estops[0]["reason"] == "axis 2 (node 1): error 0x00000020 DRV_FAULT"
    assert any(e.startswith("fault, e-stop: axis 2 (node 1)") for e in s["events"]["bridge"])
    # Every motor let go at once: the three unpowered drives drag alike, |θ̇| stays under a, the robot slows.
    states = seen["watch"].states
    last = states[max(states)]
    print(f"axis fault at 2.5 s: max |theta_dot| {s['max_abs_theta_dot']:.4f} rad/s (a = {A_SAFE:.4f}); "
          f"speed at the end {math.hypot(*last.Xdot[:2]):.3f} m/s")
    assert s["max_abs_theta_dot"] < A_SAFE
    assert math.hypot(*last.Xdot[:2]) < 0.2 and last.estop
