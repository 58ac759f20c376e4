"""The whole eq. (28) run on the sim clock, distributed, and its repeatability."""

import json
import subprocess
import sys

import pytest

from services.common.limits import A_SAFE
from services.run.cli import run
from services.sim.batch import simulate

pytestmark = pytest.mark.integration


def _comparable(summary: dict) -> dict:
    """A summary less what depends on wall time or on the run directory.

    Diagnostics (`diag/*`) and the monitor's `safety/status` heartbeat are published on
    wall-clock schedules (the recorder's every second, the twin's and the monitor's while the
    sim waits), and the monitor logs liveliness tokens in the order the processes came up;
    those counts and that order, and nothing else, vary with the machine's speed.
    """
    s = json.loads(json.dumps(summary))
    s.pop("wall_time_s")
    s.pop("run_dir")  # two runs, two directories
    s["security"].pop("credentials", None)  # and two credential directories
    s["events"].pop("recorder", None)
    s["events"]["monitor"] = sorted(s["events"].get("monitor", []))
    rec = s.pop("recording")

    def wall_driven(key: str) -> bool:
        return key.startswith("diag/") or key == "safety/status"

    data = {k: v for k, v in s.pop("messages").items() if not wall_driven(k)}
    recorded = {k: v for k, v in rec["messages"].items() if not wall_driven(k)}
    assert data == recorded, "the recorder has every message the supervisor saw"
    return {**s, "messages": data, "recording_finished": rec["finished"]}


def test_eq28_completes_and_repeats(run_args, tmp_path):
    code1, s1 = run(run_args("--scenario", "eq28", "--gains", "paper-safe", name="a"))
    assert code1 == 0, s1["failures"]
    assert s1["reached_goal"] is True
    assert s1["sim_time_s"] == pytest.approx(68.0)
    # The paper's safe gains on its own experiment path stay well under a (docs/mathematics.md: ≈ 0.09 rad/s).
    assert s1["max_abs_theta_dot"] == pytest.approx(0.09, abs=0.01)
    assert s1["theta_dot_violations"] == 0
    assert s1["rejected_messages"] == 0
    n_ticks = round(68.0 * 200) + 1
    assert s1["messages"]["state/plant"] == n_ticks
    assert s1["messages"]["cmd/wheels"] == n_ticks
    assert s1["messages"]["plan/reference"] == round(68.0 * 20) + 1
    assert json.loads((tmp_path / "a" / "summary.json").read_text()) == s1

    # The same cores in-process (no bus) give the same run, to rounding.
    batch = simulate("eq28", t_end=68.0).metrics
    assert s1["max_abs_theta_dot"] == pytest.approx(batch["max_abs_theta_dot"], rel=1e-9, abs=1e-12)
    for axis in ("x", "y", "theta"):
        assert s1["rmse"][axis] == pytest.approx(batch["rmse"][axis], rel=1e-6, abs=1e-12)

    code2, s2 = run(run_args("--scenario", "eq28", "--gains", "paper-safe", name="b"))
    assert code2 == 0
    assert _comparable(s1) == _comparable(s2), "two sim-clock runs must give identical summaries"


def test_unconstrained_gains_exceed_a_on_the_heading_step(run_args):
    # The monitor only observes here: in enforce mode it would stop the robot at the crossing.
    code, s = run(run_args("--scenario", "eq13-step", "--gains", "paper-unconstrained", "--monitor", "observe",
                           name="u"))
    assert code == 0
    assert 0.84 <= s["max_abs_theta_dot"] <= 0.91
    assert s["safety"]["estop_engaged"] is False and s["safety"]["monitor_violations"] > 0
    assert s["theta_dot_violations"] > 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--load-kg", "-5"], "--load-kg"),
        (["--scenario", "no-such-room"], "unknown scenario"),
        (["--gains", "magic"], "unknown --gains"),
        (["--clock", "lunar"], "invalid choice"),
        (["--plant", "robot", "--clock", "sim"], "--plant robot runs on the wall clock only"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(argv, needle, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "run", *argv, "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert not (tmp_path / "x").exists(), "nothing may start on bad arguments"


def test_wall_clock_run_tracks(run_args):
    """The wall clock drives the same services in real time (a short slice of eq13-step)."""
    args = run_args("--scenario", "eq13-step", "--clock", "wall", name="w")
    args.duration = 3.0
    code, s = run(args)
    assert code == 0, s["failures"]
    assert 2.5 <= s["sim_time_s"] <= 3.5
    assert s["max_abs_theta_dot"] < A_SAFE
    assert s["rmse"]["x"] < 0.01
