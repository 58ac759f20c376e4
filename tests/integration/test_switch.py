"""Twin-versus-robot switching at run time (`cushion run --plant twin --standby robot`, `cushion switch`).

One run (module fixture), both plants up: the twin active, the motor bridge (driving the simulated ODrive over
the loopback CAN link) on standby. A subscriber of the test's own records (arrival time, source) of every
`state/plant` sample. In order: a switch while the robot moves without an e-stop is refused; at rest without
the e-stop (the reference source SIGSTOPped: the controller stops the robot) refused; with the e-stop but the
wrong key refused by the twin; from a session with the supervisor's credentials (the right key, a principal the
ACL does not let put plant/switch) the plants never see the request; then twin -> robot, an authenticated reset
that moves the robot through the bridge, an e-stop, and robot -> twin. Each refusal changes nothing (plant/active,
the source of the states).

The run is secured (user/password + ACL, `cushion run`'s default): the test's sessions and `cushion switch` use the
credentials of the run directory, as an operator would (`--run-dir`).
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from schemas import EStop, Keys, PlantActive, PlantState, SafetyStatus, ServiceStatus, encode
from services.common.auth import create_key, load_key
from services.common.handover import ESTOP_REFUSAL
from services.run.cli import parser, run
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.errors import ConfigError
from services.runtime.security import OPERATOR, SUPERVISOR

pytestmark = pytest.mark.integration

S = 1_000_000_000


def creds(run_dir, principal: str):
    """A principal's `--zenoh-auth` file in a run directory (what `cushion run` wrote)."""
    return run_dir / "zenoh" / f"{principal}.json"


class Ear:
    """The test's own session: every plant state (arrival, message), every safety status, and an e-stop button.

    The operator's console: its credentials (it may put safety/estop) and the name of its e-stop session, whose
    diagnostics the ACL lets the operator serve."""

    def __init__(self, run_dir, key: bytes):
        conf = build_config(connect=[(run_dir / "endpoint").read_text().strip()], auth=creds(run_dir, OPERATOR))
        self.node = Node("estop", "r1", conf, auth_key=key)
        self.node.open()
        self.cond = threading.Condition()
        self.states: list[tuple[float, PlantState]] = []
        self.statuses: list[tuple[float, SafetyStatus]] = []
        self.node.subscribe("state/plant", lambda m: self._keep(self.states, m))
        self.node.subscribe("safety/status", lambda m: self._keep(self.statuses, m))
        self.node.alive_services(timeout=1.0)

    def _keep(self, table, msg) -> None:
        with self.cond:
            table.append((time.monotonic(), msg))
            self.cond.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        """Wait for pred(states) to hold (states: every sample so far)."""
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.states), timeout)

    def at_rest(self, source: str, estop: bool | None, hold_s: float = 0.3) -> bool:
        """The newest samples of hold_s are from `source`, all at rest (and with `estop`, if given)."""
        def pred(states):
            if not states or states[-1][1].source != source:
                return False
            t_last = states[-1][0]
            recent = [m for t, m in states if t >= t_last - hold_s]
            span = t_last - next(t for t, m in states if t >= t_last - hold_s)
            return span >= 0.8 * hold_s and all(
                m.source == source and math.hypot(*m.Xdot[:2]) < 0.02 and abs(m.Xdot[2]) < 0.02
                and (estop is None or m.estop == estop) for m in recent)
        return pred(self.states)

    def estop(self, engaged: bool) -> None:
        self.node.latch("safety/estop", EStop(stamp_ns=time.time_ns(), engaged=engaged, source="user",
                                              reason="switch test"), sign=self.node.sign_estop)

    def active(self) -> tuple[str, int] | None:
        got = self.node.get("plant/active", PlantActive, timeout=1.0)
        best = max(got, key=lambda m: m.epoch, default=None)
        return None if best is None else (best.plant, best.epoch)

    def status_plant(self, after: float, plant: str, timeout: float = 5.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(t > after and s.plant == plant for t, s in self.statuses), timeout)

    def sources_since(self, t0: float) -> set[str]:
        with self.cond:
            return {m.source for t, m in self.states if t >= t0}


def switch(run_dir, target: str, *extra: str, timeout: float = 3.0) -> tuple[subprocess.CompletedProcess, float]:
    """`cushion switch target --run-dir run_dir` (the operator's credentials, the endpoint and the key), `extra`
    overriding what the run directory gives."""
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "services.switch.cli", target, "--run-dir", str(run_dir), "--timeout",
                        str(timeout), *extra], capture_output=True, text=True, timeout=60)
    return p, time.monotonic() - t


def wait_until(pred, timeout: float, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)  # polling the test's own records, bounded
    return pred()


@pytest.fixture(scope="module")
def switched(tmp_path_factory):
    """Run the sequence once; every test below reads its record."""
    out: dict = {}
    tmp = tmp_path_factory.mktemp("switch")
    wrong = tmp / "wrong.key"
    create_key(wrong)

    def hook(stack, watch):
        rd = tmp / "run"
        ear = Ear(rd, load_key(rd / "auth.key"))
        out["ear"] = ear
        try:
            assert not wait_alive(ear.node, ["bridge", "twin", "monitor"], timeout=30), stack.procs["bridge"].tail()
            assert ear.wait(lambda s: any(m.source == "twin" and math.hypot(*m.Xdot[:2]) > 0.3 for _, m in s), 30)
            out["active_at_start"] = ear.active()
            def bridge_reads_the_axes():  # its loop runs (it hears the simulated ODrive), on standby
                got = ear.node.get("diag/bridge", ServiceStatus, timeout=2.0)
                out["standby_diag"] = got
                return bool(got) and got[0].extra.get("heartbeats", 0) > 0 and "armed" in got[0].extra
            wait_until(bridge_reads_the_axes, 10, step=0.2)
            # 1. Moving, no e-stop.
            t = time.monotonic()
            out["moving"] = switch(rd, "robot")[0]
            out["moving_after"] = (ear.active(), ear.sources_since(t))
            # 2. At rest without the e-stop: the reference stops, the controller brings the robot to rest.
            stack.kill("reference", signal.SIGSTOP)
            assert wait_until(lambda: ear.at_rest("twin", estop=False), 20), "the twin did not come to rest"
            t = time.monotonic()
            out["no_estop"] = switch(rd, "robot")[0]
            out["no_estop_after"] = (ear.active(), ear.sources_since(t))
            # 3. The e-stop, and the wrong key.
            ear.estop(True)
            assert wait_until(lambda: ear.at_rest("twin", estop=True), 10), "the twin never showed the e-stop"
            t = time.monotonic()
            out["wrong_key"] = switch(rd, "robot", "--auth-key", str(wrong))[0]
            out["wrong_key_after"] = (ear.active(), ear.sources_since(t))
            out["twin_diag"] = ear.node.get("diag/twin", ServiceStatus, timeout=2.0)[0]
            out["bridge_diag"] = ear.node.get("diag/bridge", ServiceStatus, timeout=2.0)[0]
            # 3b. The right key, at rest under the e-stop, but the supervisor's principal: dropped at the router.
            t = time.monotonic()
            out["wrong_principal"] = switch(rd, "robot", "--zenoh-auth", str(creds(rd, SUPERVISOR)), timeout=0.5)[0]
            out["wrong_principal_after"] = (ear.active(), ear.sources_since(t))
            out["wrong_principal_diag"] = [ear.node.get(f"diag/{p}", ServiceStatus, timeout=2.0)[0]
                                           for p in ("twin", "bridge")]
            # 4. twin -> robot.
            t = time.monotonic()
            out["to_robot"], out["to_robot_s"] = switch(rd, "robot")
            out["to_robot_at"] = t
            out["robot_status"] = ear.status_plant(t, "robot")
            out["active_robot"] = ear.active()
            out["standby_twin_diag"] = ear.node.get("diag/twin", ServiceStatus, timeout=2.0)
            # 5. The reference runs again, the robot stays put under the e-stop until the authenticated reset.
            stack.kill("reference", signal.SIGCONT)
            time.sleep(1.0)
            t_reset = time.monotonic()
            out["held"] = ear.at_rest("robot", estop=True, hold_s=0.8)
            ear.estop(False)
            out["moved"] = ear.wait(lambda s: any(t > t_reset and m.source == "robot" and not m.estop
                                                  and math.hypot(*m.Xdot[:2]) > 0.1 for t, m in s), 10)
            ear.estop(True)
            assert wait_until(lambda: ear.at_rest("robot", estop=True), 15), "the robot did not stop"
            # 6. robot -> twin.
            t = time.monotonic()
            out["to_twin"], out["to_twin_s"] = switch(rd, "twin")
            out["twin_status"] = ear.status_plant(t, "twin")
            out["active_twin"] = ear.active()
            assert ear.wait(lambda s: s[-1][1].source == "twin" and s[-1][0] > t + 0.3, 5)
            with ear.cond:
                out["end_of_switching"] = len(ear.states)
            # 7. A take-over nobody answers (the bridge is gone): the twin stands down, the take-over and the abort
            # time out, nothing publishes; `cushion switch twin` then resumes the twin.
            stack.kill("bridge", signal.SIGKILL)
            stack.wait("bridge", 5.0)
            out["timeout"], out["timeout_s"] = switch(rd, "robot", timeout=0.5)
            t = time.monotonic()
            out["silent"] = not ear.wait(lambda s: s[-1][0] > t + 0.5, 1.0)  # no state for a second
            out["recover"] = switch(rd, "twin")[0]
            out["recovered"] = ear.wait(lambda s: s[-1][0] > t + 1.0 and s[-1][1].source == "twin", 5)
            out["active_recovered"] = ear.active()
            # 8. A state naming the standby plant from a session with the twin's credentials (the only other
            # principal that may put state/plant is the bridge's): the monitor rejects and counts it.
            with zenoh.open(build_config(connect=[stack.endpoint], auth=creds(rd, "twin"))) as stranger:
                with ear.cond:
                    last = ear.states[-1][1]
                for i in range(3):
                    stranger.put(Keys("r1")["state/plant"], encode(PlantState(
                        stamp_ns=last.stamp_ns + i, X=last.X, Xdot=last.Xdot, source="robot")),
                        congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.5)
            out["monitor_diag"] = ear.node.get("diag/monitor", ServiceStatus, timeout=2.0)[0]
            out["statuses"] = list(ear.statuses)
        finally:
            ear.node.close()
            for plant in ("bridge", "twin"):
                stack.stop(plant)

    args = parser().parse_args(["--scenario", "eq28", "--gains", "paper-safe", "--plant", "twin", "--standby", "robot",
                                "--no-record", "--out", str(tmp / "run")])
    args.duration = 120.0
    t0 = time.monotonic()
    code, summary = run(args, on_started=hook)
    out["run_s"], out["code"], out["summary"] = time.monotonic() - t0, code, summary
    return out


def test_sim_clock_is_refused():
    from services.run.cli import check_args

    for argv in (["--standby", "robot", "--clock", "sim"], ["--plant", "robot", "--standby", "twin", "--clock", "sim"]):
        with pytest.raises(ConfigError, match="--standby runs on the wall clock only"):
            check_args(parser().parse_args(argv))
    with pytest.raises(ConfigError, match="the standby is the other plant"):
        check_args(parser().parse_args(["--standby", "twin"]))


def test_the_standby_plant_is_alive_answers_diag_and_drives_nothing(switched):
    (bridge,) = switched["standby_diag"]
    assert bridge.state == "running" and bridge.extra["plant_active"] == 0 and bridge.extra["armed"] == 0
    assert bridge.published.get("state/plant", 0) == 0
    (twin,) = switched["standby_twin_diag"]
    assert twin.state == "running" and twin.extra["plant_active"] == 0


def test_refusals_name_their_reason_and_change_nothing(switched):
    start = switched["active_at_start"]
    assert start == ("twin", 0)
    m = switched["moving"]
    assert m.returncode == 1 and "refused: moving" in m.stderr and ESTOP_REFUSAL in m.stderr, m.stderr
    n = switched["no_estop"]
    assert n.returncode == 1 and ESTOP_REFUSAL in n.stderr and "moving" not in n.stderr, n.stderr
    w = switched["wrong_key"]
    assert w.returncode == 1 and "refused by the twin: bad authenticator" in w.stderr, w.stderr
    for case in ("moving_after", "no_estop_after", "wrong_key_after", "wrong_principal_after"):
        active, sources = switched[case]
        assert active == start and sources == {"twin"}, (case, active, sources)
    assert switched["twin_diag"].extra["handover_refused"] >= 1
    print(f"refusals: moving: {m.stderr.strip()}\n  no e-stop: {n.stderr.strip()}\n  wrong key: {w.stderr.strip()}")


def test_twin_to_robot_and_back_never_interleaves_sources(switched):
    to_robot, to_twin = switched["to_robot"], switched["to_twin"]
    assert to_robot.returncode == 0, to_robot.stderr
    assert to_twin.returncode == 0, to_twin.stderr
    assert switched["active_robot"] == ("robot", 1) and switched["active_twin"] == ("twin", 2)
    states = switched["ear"].states[:switched["end_of_switching"]]
    runs: list[tuple[str, int]] = []  # (source, index of its first sample) per stretch of one source
    for i, (_, m) in enumerate(states):
        if not runs or runs[-1][0] != m.source:
            runs.append((m.source, i))
    assert [s for s, _ in runs] == ["twin", "robot", "twin"], runs  # each source's samples in one stretch
    gaps = []
    for (_, i) in runs[1:]:
        (t_old, old), (t_new, new) = states[i - 1], states[i]
        gaps.append(t_new - t_old)
        assert math.hypot(new.X[0] - old.X[0], new.X[1] - old.X[1]) < 0.01 and abs(new.X[2] - old.X[2]) < 0.01, \
            (old.X, new.X)  # the new plant starts where the old one stood
        assert new.estop and old.estop
    print(f"switch twin->robot {switched['to_robot_s']:.2f} s, robot->twin {switched['to_twin_s']:.2f} s (the "
          f"whole `cushion switch` process); arrival gap last old -> first new sample: "
          f"{', '.join(f'{1e3 * g:.0f} ms' for g in gaps)}\n  {to_robot.stdout.strip()}\n  {to_twin.stdout.strip()}"
          f"\n  run {switched['run_s']:.1f} s wall")
    assert all(0 < g < 1.0 for g in gaps), gaps  # bounded: under the monitor's 1 s plant-silence deadline


def test_the_monitor_reports_the_active_plant_and_counts_foreign_states(switched):
    assert switched["robot_status"] and switched["twin_status"]
    assert switched["monitor_diag"].extra["foreign_states"] >= 3


def test_the_new_plant_moves_only_after_an_authenticated_reset(switched):
    assert switched["held"], "the robot moved (or showed no e-stop) before the reset"
    assert switched["moved"], "the robot did not move after the reset"


def test_a_take_over_nobody_answers_times_out_naming_the_step_and_leaves_no_plant_publishing(switched):
    t = switched["timeout"]
    assert t.returncode == 1 and "step 2 (take over by the robot) timed out" in t.stderr, t.stderr
    assert "the twin stays stood down" in t.stderr, t.stderr
    assert switched["silent"], "a plant published after the failed handover"
    r = switched["recover"]
    assert r.returncode == 0 and "the twin resumed (epoch 4)" in r.stdout, (r.stdout, r.stderr)
    assert switched["recovered"] and switched["active_recovered"] == ("twin", 4)
    print(f"timed-out handover: {t.stderr.strip()} ({switched['timeout_s']:.2f} s)\n  recovery: {r.stdout.strip()}")


def test_a_session_with_another_principal_cannot_switch_the_plants(switched):
    """The right key, at rest under the e-stop (the very conditions of the switch that follows), but the supervisor's
    credentials: the router drops plant/switch, no plant receives it, the first step times out and nothing changes."""
    w = switched["wrong_principal"]
    assert w.returncode == 1 and "step 1 (stand down the twin) timed out" in w.stderr, w.stderr
    assert "the twin answered nothing and still publishes" in w.stderr and "--run-dir" in w.stderr, w.stderr
    before = {"twin": switched["twin_diag"], "bridge": switched["bridge_diag"]}
    for after in switched["wrong_principal_diag"]:
        assert after.received.get("plant/switch", 0) == before[after.service].received.get("plant/switch", 0), \
            (after.service, after.received)
        assert after.extra["plant_epoch"] == before[after.service].extra["plant_epoch"] == 0
    assert before["twin"].received.get("plant/switch", 0) >= 1  # the counter counts: the wrong-key request came
    assert switched["active_robot"] == ("robot", 1)  # the epoch the rejected attempt would have used is still free
    print(f"wrong principal: {w.stderr.strip()}")
