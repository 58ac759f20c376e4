"""The loop closed through the roof camera: twin camera -> localiser -> estimator -> controller (issue 6).

Every service is its own process over a real router; the sim clock keeps the run in lockstep, the
estimator waiting for each frame's outcome (a pose or a PoseLost) at its modelled latency.
"""

import math

import pytest

from services.common.gains import Gains
from services.common.limits import A_SAFE
from services.run.cli import run
from services.sim.batch import simulate

pytestmark = pytest.mark.integration

A = A_SAFE


def test_camera_feedback_tracks_and_coasts_through_an_occlusion(run_args):
    # eq28-room's first 14 s are one straight line at 0.1 m/s: 5 s with the occlusion from 2 s coast through the
    # same motion as 14 s with it from 6 s did (the filter has its first fix within the first frames)
    duration, occ_from, occ_for = 5.0, 2.0, 1.0
    code, s = run(run_args("--scenario", "eq28-room", "--feedback", "camera", "--duration", str(duration),
                           "--occlude", f"{occ_from}:{occ_for}", "--no-record"))
    assert code == 0, s["failures"]
    n_ticks = round(duration * 200) + 1
    # The controller ran on the estimate at every tick, and the estimate followed the truth.
    assert s["messages"]["state/estimate"] == n_ticks
    assert s["messages"]["cmd/wheels"] == n_ticks
    est = s["estimator"]
    assert est["paired"] == n_ticks
    assert est["rmse_position_m"] < 0.005 and est["max_position_error_m"] < 0.02
    assert est["rmse_theta_rad"] < math.radians(0.5)
    # Every frame of the occlusion was lost, and only those; the rest were fused.
    n_frames = s["messages"]["sense/camera"]
    assert n_frames == pytest.approx(duration * 30, abs=2)
    assert s["messages"]["sense/pose_lost"] == pytest.approx(occ_for * 30, abs=1)
    assert est["frames_lost"] == s["messages"]["sense/pose_lost"]
    assert s["messages"]["sense/pose"] == n_frames - s["messages"]["sense/pose_lost"]
    # Fused: all but the frames taken in the last 50 ms (due after the run ends).
    assert s["messages"]["sense/pose"] - 2 <= est["poses_fused"] <= s["messages"]["sense/pose"]
    # The estimate coasted and said so: degraded once the newest pose was > 0.2 s old, for about the
    # occlusion less that grace (ticks at 200 Hz), good again after the first frame back.
    degraded_s = est["degraded_estimates"] / 200
    assert 0.6 <= degraded_s <= occ_for + 0.1, degraded_s
    assert est["degraded_episodes"] == 1
    # The monitor saw the degraded source, did not stop for a 1 s episode, and nothing unsafe moved.
    mon = s["events"]["monitor"]
    assert any("estimate degraded" in e for e in mon) and any("estimate good again" in e for e in mon)
    assert not s["safety"]["estop_engaged"]
    assert s["theta_dot_violations"] == 0 and s["max_abs_theta_dot"] <= A
    # Tracking through the camera is close to tracking on the true state (the same cores in-process).
    g = s["gains"]
    batch = simulate("eq28-room", Gains(kp=tuple(g["kp"]), kd=tuple(g["kd"]), source="lmi"), t_end=duration).metrics
    for axis in ("x", "y"):
        assert s["rmse"][axis] <= batch["rmse"][axis] + 0.005
    assert abs(s["max_abs_theta_dot"] - batch["max_abs_theta_dot"]) < 0.05


@pytest.mark.parametrize("argv, words", [
    (["--scenario", "paper-sim", "--feedback", "camera"], "does not see the whole room 14 × 10 m"),
    (["--scenario", "eq28", "--feedback", "camera"], "does not see the whole path"),
    (["--scenario", "eq28-room", "--occlude", "5:1"], "--occlude needs --feedback camera"),
    (["--scenario", "eq28-room", "--feedback", "camera", "--occlude", "5"], "--occlude expects T:D"),
    (["--scenario", "eq28-room", "--feedback", "camera", "--calibration", "/nonexistent.toml"], "--calibration"),
    (["--scenario", "eq28", "--feedback", "camera", "--camera-fit"], "0.45 m marker is 14 px wide"),
    (["--scenario", "paper-sim", "--camera-fit"], "--camera-fit needs --feedback camera"),
    (["--scenario", "no-such-room", "--feedback", "camera"], "unknown scenario"),
    (["--scenario", "eq28-room", "--estimate-load"], "--estimate-load and --no-estimate-load need --feedback camera"),
])
def test_camera_runs_refuse_what_cannot_work(run_args, argv, words):
    from services.run.cli import check_args
    from services.runtime.errors import ConfigError

    with pytest.raises(ConfigError, match=words.replace("(", r"\(")):
        check_args(run_args(*argv))


@pytest.mark.parametrize("learn", [True, False], ids=["load-learned", "load-trusted"])
def test_empty_cushion_without_encoders(run_args, learn):
    """The model assumes 60 kg, the cushion is empty (0 kg) and the estimator has only the camera: the
    computed-torque loop has 5x its design gains, and the filter predicts the velocity through the model's
    mass. Trusting the nominal load, |θ̇| passes a within 2 s and the monitor has to stop it (the limit this
    guards); learning the load (the default without encoders) the run tracks safely and finds the empty
    cushion."""
    # trusting the load the monitor stops the run within 2 s: 4 s show it; learning it takes the 8 s
    argv = ["--scenario", "eq28-room", "--feedback", "camera", "--no-odometry", "--load-kg", "0", "--duration",
            "8" if learn else "4", "--no-record"] + ([] if learn else ["--no-estimate-load"])
    code, s = run(run_args(*argv, name=f"empty-{learn}"))
    est = s["estimator"]
    assert est["load_estimated"] is learn
    if learn:
        assert code == 0, s["failures"]
        assert not s["safety"]["estop_engaged"] and s["theta_dot_violations"] == 0
        assert s["max_abs_theta_dot"] <= A
        assert est["load_kg"] < 10.0 and est["load_std_kg"] < 10.0, est
        assert est["rmse_position_m"] < 0.003
    else:
        assert s["safety"]["estop_engaged"], "the fixed-load filter was expected to go unstable here"
        assert est.get("load_kg") is None


def test_empty_cushion_with_encoders_on_the_first_turn(run_args):
    """With the encoders the velocity is measured and the load is trusted (60 kg, the cushion empty): the
    filter must let the encoders lead (ODOMETRY_ACCEL_PSD). With the core's default PSD its velocity lagged
    the robot on clutter's first turn and the monitor stopped the run at 0.98 s."""
    code, s = run(run_args("--scenario", "clutter", "--feedback", "camera", "--load-kg", "0", "--duration", "3",
                           "--no-record", name="empty-enc"))
    assert code == 0, s["failures"]
    assert s["estimator"]["load_estimated"] is False
    assert not s["safety"]["estop_engaged"] and s["theta_dot_violations"] == 0
    assert s["max_abs_theta_dot"] < 0.45  # the true-state run: 0.430
    assert s["estimator"]["rmse_theta_dot"] < 0.01


def test_killed_localiser_coasts_then_the_monitor_stops_the_robot(run_args):
    """The camera chain dies for good: the estimator's wait runs out, it coasts degraded, and after the
    monitor's 2 s limit on a degraded estimate it latches the e-stop; the robot comes to rest safely."""
    import signal

    seen = {}

    def kill_localiser(stack, watch):
        assert watch.wait_state(1_500_000_000, timeout=120), "the run did not reach t = 1.5 s"
        stack.kill("localiser", signal.SIGKILL)
        seen["watch"] = watch

    # killed at 1.5 s (the robot is moving from t = 0), the stop comes ~2.5 s later, then 3 s at rest are checked
    args = run_args("--scenario", "eq28-room", "--feedback", "camera", "--duration", "8.5", "--no-record",
                    name="nolocaliser")
    code, s = run(args, on_started=kill_localiser)
    assert code == 1 and any("localiser died" in f for f in s["failures"])
    assert any("camera lost, coasting" in e for e in s["events"]["estimator"])
    first = next(e for e in s["safety"]["estops"] if e["engaged"])
    assert first["source"] == "monitor" and "estimate: degraded for 2.0" in first["reason"]
    watch = seen["watch"]
    states = [watch.states[t] for t in sorted(watch.states)]
    assert max(abs(st.Xdot[2]) for st in states) <= A
    settled = [st for st in states if st.stamp_ns / 1e9 >= first["stamp_s"] + 3.0]
    assert settled and all(math.hypot(st.Xdot[0], st.Xdot[1]) < 0.01 for st in settled), "at rest after the stop"


def test_a_stalled_localiser_is_waited_for_again_once_it_answers(run_args):
    """A stall of the machine (here: the localiser stopped for 0.8 s of wall time) makes the estimator's
    wait (0.5 s) run out; it coasts, and as soon as the localiser answers again it is back in lockstep: the run
    goes on with every later frame fused, no e-stop. The stall stays under the services' 1 s zenoh lease: a
    process frozen longer is a lost service (its session is closed, what was sent meanwhile is gone), which
    the monitor's liveliness rule is for."""
    import signal
    import time

    def stall_localiser(stack, watch):
        assert watch.wait_state(1_500_000_000, timeout=120), "the run did not reach t = 1.5 s"
        stack.kill("localiser", signal.SIGSTOP)
        time.sleep(0.8)  # the fault itself is a wall-time stall
        stack.kill("localiser", signal.SIGCONT)

    code, s = run(run_args("--scenario", "eq28-room", "--feedback", "camera", "--duration", "6", "--no-record",
                           name="stall"), on_started=stall_localiser)
    assert code == 0, s["failures"]
    events = " | ".join(s["events"]["estimator"])
    assert "camera lost, coasting" in events and "camera outcomes resumed" in events
    est = s["estimator"]
    assert est["frame_waits_timed_out"] == 1
    assert est["frames_lost"] == 0 and s["messages"]["sense/pose"] == s["messages"]["sense/camera"]
    assert est["degraded_estimates"] / 200 < 1.0  # a few coasting frames, then lockstep again
    assert not s["safety"]["estop_engaged"] and s["theta_dot_violations"] == 0
    assert est["max_position_error_m"] < 0.02


def test_camera_feedback_on_the_wall_clock(run_args):
    """Real time, as with the robot: the camera drops late frames instead of pacing the twin, the
    estimator fuses poses as they arrive at their own (wall) stamps, latency compensated."""
    duration = 5.0
    code, s = run(run_args("--scenario", "eq28-room", "--feedback", "camera", "--clock", "wall", "--duration",
                           str(duration), "--no-record", name="wall"))
    assert code == 0, (s["failures"], s["safety"]["estops"])
    m, est, cam = s["messages"], s["estimator"], s["camera"]
    # how many frames a loaded machine renders in a few seconds is a benchmark (bench_camera_latency), not a test;
    # here: the camera ran, the bus lost none of its frames, and it never held the twin up
    print(f"wall clock: {cam['frames'] / duration:.1f} fps rendered, {cam['dropped_frames']} dropped late")
    assert cam["frames"] >= duration, "the camera ran (at least 1 fps)"
    assert abs(m["sense/camera"] - cam["frames"]) <= 1, "every frame arrived (one may be in flight)"
    assert m["sense/pose"] + m.get("sense/pose_lost", 0) >= 0.8 * m["sense/camera"]  # the rest: dropped when busy
    assert m["state/estimate"] >= 0.95 * m["state/plant"]
    assert est["rmse_position_m"] < 0.005 and est["max_position_error_m"] < 0.02
    assert s["theta_dot_violations"] == 0 and not s["safety"]["estop_engaged"]


def test_paper_sim_through_a_camera_fitted_to_its_room(run_args, tmp_path):
    """The paper's own fuzzy-planner world (14 x 10 m) seen by the twin's lens mounted higher (--camera-fit):
    the run reaches the goal through the camera, without collisions or |θ̇| > a, and both the camera and the
    localiser used the fitted calibration written to the run directory."""
    from services.vision.calibration import load_calibration, load_quality

    code, s = run(run_args("--scenario", "paper-sim", "--feedback", "camera", "--camera-fit", "--no-record",
                           name="fit"))
    assert code == 0, s["failures"]
    cam = load_calibration(tmp_path / "fit" / "camera.toml")
    assert cam.calibration_id == "room-14x10" and 4.0 < cam.mount_height < 5.0
    assert 0.3 < load_quality(tmp_path / "fit" / "camera.toml")["marker_size_m"] < 0.4
    nav, est = s["navigation"], s["estimator"]
    assert s["reached_goal"] and nav["collisions"] == 0 and nav["min_clearance_m"] > 0.1
    assert s["theta_dot_violations"] == 0 and s["max_abs_theta_dot"] <= A
    assert est["frames_lost"] == 0 and est["rmse_position_m"] < 0.005
