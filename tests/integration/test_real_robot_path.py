"""The real robot's path of `cushion run`: `--plant robot --can IFACE:CHANNEL` starts no simulator and drives the
ODrives already on that bus. Here they are a simulated ODrive the *test* starts, as its own process on its own
loopback CAN link and alone on its own zenoh session (a peer that listens on a port of its own, no scouting), so
nothing it knows reaches the run's bus: as on the real robot, the run sees no `sim/truth`."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time

import pytest

from services.common.limits import A_SAFE
from services.run.cli import run
from services.run.summary import format_summary
from services.runtime.canlink import free_udp_port
from services.runtime.config import DEPLOY_DIR

pytestmark = pytest.mark.integration

# The bridge's deadline on the encoder frames widened as in test_bridge.py (the simulator's process stalls on a
# loaded machine: 55 ms measured); the simulated axes' watchdog 0.3 s as in test_bridge_faults.py. The conditions
# under test are the shipped stack file's: only the bridge's parameter file is this copy.
ENCODER_TIMEOUT_S = 0.15
WATCHDOG_S = 0.3


def _bound(port: int) -> bool:
    """Whether something holds UDP 127.0.0.1:PORT (the loopback link's hub)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


#: What a process stall on the shared test machine trips (the monitor or the simulator starved for longer than a
#: deadline), as opposed to what the path under test would cause: such a run measured the machine, and is run again.
STALLS = ("no safety/status", "monitor lost", "missing (for", "frozen (unchanged")


def _stalled(s: dict, skipped: float) -> str | None:
    """Why a run measured the machine (a deadline a stall tripped, control periods the bridge fell behind on), or
    None."""
    event = next((e for svc in ("controller", "bridge") for e in s["events"].get(svc, ())
                  if any(k in e for k in STALLS)), None)
    return event or (f"the bridge fell behind and skipped {skipped:.0f} control periods" if skipped else None)


def _attempt(tmp) -> dict:
    """One run against a simulated ODrive this test starts on a loopback link of its own."""
    from services.run.cli import parser

    port = free_udp_port()
    can = f"cushion_loopback:127.0.0.1:{port}"
    with socket.socket() as s:  # a port for the simulator's own zenoh session
        s.bind(("127.0.0.1", 0))
        zport = s.getsockname()[1]
    log = open(tmp / "odrive-sim.log", "w")  # noqa: SIM115 - closed below
    sim = subprocess.Popen([sys.executable, "-m", "services.cli", "odrive-sim", "--can", can, "--scenario", "eq28",
                            "--watchdog-timeout", str(WATCHDOG_S), "--mode", "peer", "--listen",
                            f"tcp/127.0.0.1:{zport}"], stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
    try:
        deadline = time.monotonic() + 60
        while not _bound(port) and sim.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _bound(port), f"the simulated ODrive did not host {can}: {(tmp / 'odrive-sim.log').read_text()}"
        args = parser().parse_args(["--plant", "robot", "--can", can, "--scenario", "eq28", "--gains", "paper-safe",
                                    "--duration", "4", "--stack", str(tmp.parent / "stack.toml"), "--out",
                                    str(tmp / "run")])
        t0 = time.monotonic()
        seen = {}
        code, s = run(args, on_started=lambda stack, watch: seen.update(watch=watch))
        wall = time.monotonic() - t0
        bridge = seen["watch"].diags.get("bridge")
        skipped = bridge.extra.get("skipped_periods", 0.0) if bridge is not None else 0.0
        alive = sim.poll() is None
    finally:
        sim.terminate()
        try:
            sim.wait(10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
        log.close()
    return {"code": code, "summary": s, "wall_s": wall, "sim_alive": alive, "can": can, "skipped": skipped}


@pytest.fixture(scope="module")
def real_robot_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("realcan")
    params = (DEPLOY_DIR / "params" / "bridge.toml").read_text()
    assert "\nencoder_timeout_s = 0.05 " in params
    (tmp / "bridge.toml").write_text(params.replace("\nencoder_timeout_s = 0.05 ",
                                                    f"\nencoder_timeout_s = {ENCODER_TIMEOUT_S} "))
    stack = (DEPLOY_DIR / "stacks" / "twin.toml").read_text()
    assert 'params = "../params/bridge.toml"' in stack
    (tmp / "stack.toml").write_text(stack.replace('params = "../params/bridge.toml"', 'params = "bridge.toml"'))
    for attempt in range(3):
        (tmp / f"try{attempt}").mkdir()
        r = _attempt(tmp / f"try{attempt}")
        s = r["summary"]
        stall = _stalled(s, r["skipped"])
        if r["code"] == 0 and s["rmse"]["x"] < 0.01 and s["rmse"]["y"] < 0.01:
            stall = None
        if stall is None:
            break
        print(f"attempt {attempt + 1}: a process stall, not the path, stopped it ({stall}): run again")
    r["attempts"], r["stall"] = attempt + 1, stall
    yield r
    shutil.rmtree(tmp, ignore_errors=True)


def test_the_run_drives_the_odrives_on_the_given_bus_and_tracks(real_robot_run):
    r = real_robot_run
    s = r["summary"]
    print(f"real-robot path: exit {r['code']}, RMSE x/y {s['rmse']['x'] * 1e3:.2f}/{s['rmse']['y'] * 1e3:.2f} mm, "
          f"max |theta_dot| {s['max_abs_theta_dot']:.4f} rad/s, {s['messages'].get('state/plant', 0)} states, "
          f"{r['wall_s']:.1f} s wall, {r['skipped']:.0f} periods skipped, {s['cmd_stale']['stale_steps']} stale "
          f"steps, attempt {r['attempts']}")
    if r["stall"] is not None:  # as tests/integration/test_bridge_world.py: the machine, not the path, measured
        pytest.skip(f"a process stall stopped each of {r['attempts']} runs (last: {r['stall']})")
    assert r["code"] == 0, (s["failures"], s["safety"]["estops"])
    assert r["sim_alive"], "the test's simulated ODrive died during the run"
    assert s["clock"] == "wall" and 3.5 <= s["sim_time_s"] <= 4.5
    assert s["rmse"]["x"] < 0.01 and s["rmse"]["y"] < 0.01
    assert s["max_abs_theta_dot"] < A_SAFE
    assert s["events"]["bridge"][-1] == "axes arming -> armed"
    assert s["messages"]["state/plant"] >= 600


def test_the_run_started_no_simulator_and_says_collisions_were_not_observed(real_robot_run):
    r = real_robot_run
    s = r["summary"]
    assert "odrive" not in s["exit_codes"] and "twin" not in s["exit_codes"], s["exit_codes"]
    assert {"monitor", "controller", "reference", "bridge"} <= set(s["exit_codes"])
    assert s["messages"].get("sim/truth", 0) == 0  # the simulator's truth stays on its own session
    assert s["can"] == r["can"]
    assert s["safety"]["collisions"] == {"truth_samples": 0, "monitor": "unobserved", "mode": "none"}
    text = format_summary(s)
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("collisions"))
    assert "NOT OBSERVED" in line and r["can"] in line and "--collisions none" in line
    # No simulator, no true load: the summary claims none.
    assert s["load_kg"] is None and "true load" not in text.splitlines()[0]
