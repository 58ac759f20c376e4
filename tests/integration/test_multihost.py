"""Three hosts in network namespaces: `cushion launch deploy/netns-test.toml --host robot|lab|station`.

The namespaces r12m-robot, r12m-lab and r12m-station are joined to the robot by veth pairs (10.213.1.0/24
robot-lab, 10.213.2.0/24 robot-station); each runs its host's launcher through `ip netns exec`, so every
message between hosts crosses a router-to-router link over a veth. Two runs, one module fixture each:

1. paper-sim on the sim clock (the lockstep across hosts): the fuzzy planner on the lab host; the twin,
   controller, monitor, gain manager and ultrasonics on the robot host; the recorder on the station. It
   reaches the goal with |θ̇| ≤ a, and the station's recording holds exactly the messages each publisher's
   diagnostics say it sent, on every key.
2. eq28 on the wall clock with the reference source on the lab host: the robot↔lab link is cut and
   restored, the lab's router is killed (its launcher restarts it), the controller is killed (never
   restarted: the launcher engages the e-stop), the recorder is killed (restarted into a new file).

Security is on, as the manifest says (mutual TLS on every link, router to router too, and each router's
access control; the certificates made once by `cushion launch --make-credentials`), and strangers try
their luck during the runs: in run 1 a session in the station namespace without a certificate (it cannot
open), one there with the operator's certificate putting `cmd/wheels` (the twin receives exactly what the
controller sent, the recording holds none of it) and one on the lab host with the planner's certificate
putting `control/gains` (the controller receives only the gain manager's); in run 2 the operator's
certificate on the station engages the e-stop (the plant latches it).

Skipped where network namespaces cannot be created (not root, no `ip`, no netns support).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas import EStop, PlantState, Reference, ServiceStatus, WheelForces, codec, relative
from services.common.auth import create_key
from services.common.limits import A_SAFE, REST_SPEED
from services.recorder.mcap_writer import read_mcap
from twin.catalog import resolve

ROOT = Path(__file__).resolve().parents[2]
MANIFEST = ROOT / "deploy" / "netns-test.toml"
PREFIX = "r12m"
HOSTS = ("robot", "lab", "station")
NS = {h: f"{PREFIX}-{h}" for h in HOSTS}
#: (host, device, address) pairs of each veth link
VETHS = ((("robot", f"{PREFIX}-rl", "10.213.1.1/24"), ("lab", f"{PREFIX}-lr", "10.213.1.2/24")),
         (("robot", f"{PREFIX}-rs", "10.213.2.1/24"), ("station", f"{PREFIX}-sr", "10.213.2.2/24")))
ROBOT_LAB_DEV = f"{PREFIX}-rl"  # the robot's end of the robot-lab veth
REF_TIMEOUT_S = 0.1  # deploy/params/controller.toml ref_timeout_s: stale this long after the promised sample
PY = sys.executable


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def _delete_namespaces() -> None:
    for ns in NS.values():
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def _create_namespaces() -> str | None:
    """Create the namespaces and links; the reason they cannot be, or None."""
    if shutil.which("ip") is None:
        return "no `ip` command"
    if os.geteuid() != 0:
        return "network namespaces need root"
    _delete_namespaces()
    try:
        for ns in NS.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for (h1, d1, a1), (h2, d2, a2) in VETHS:
            _ip("link", "add", d1, "type", "veth", "peer", "name", d2)
            for h, d, a in ((h1, d1, a1), (h2, d2, a2)):
                _ip("link", "set", d, "netns", NS[h])
                _ip("-n", NS[h], "addr", "add", a, "dev", d)
                _ip("-n", NS[h], "link", "set", d, "up")
    except (subprocess.CalledProcessError, OSError) as exc:
        _delete_namespaces()
        return f"cannot create network namespaces here: {getattr(exc, 'stderr', '') or exc}".strip()
    return None


@pytest.fixture(scope="module")
def namespaces():
    reason = _create_namespaces()
    if reason is not None:
        pytest.skip(reason)
    try:
        yield NS
    finally:
        _delete_namespaces()


@pytest.fixture(scope="module")
def credentials(tmp_path_factory) -> Path:
    """The deployment's certificates for every host, made by the one command a new user runs."""
    d = tmp_path_factory.mktemp("secrets") / "netns-test"
    t0 = time.monotonic()
    r = subprocess.run([PY, "-m", "services.cli", "launch", str(MANIFEST), "--make-credentials", "--security-dir",
                        str(d)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    print(f"\n--make-credentials: {time.monotonic() - t0:.1f} s ({r.stdout.strip()})")
    return d


def _as_principal(conf: Path, secdir: Path, principal: str, dst: Path) -> Path:
    """A copy of a generated client config with `principal`'s certificate instead (mode 0600)."""
    c = json.loads("\n".join(x for x in conf.read_text().splitlines() if not x.startswith("//")))
    tls = c["transport"]["link"]["tls"]
    tls["connect_certificate"], tls["connect_private_key"] = str(secdir / f"{principal}.pem"), \
        str(secdir / f"{principal}.key")
    dst.write_text(json.dumps(c))
    dst.chmod(0o600)
    return dst


class Deployment:
    """The three launchers of one run, each in its namespace."""

    def __init__(self, d: Path, secdir: Path, sets: tuple[str, ...] = ()):
        self.d, self.secdir, self.sets = d, secdir, sets
        d.mkdir(parents=True, exist_ok=True)
        self.key = d / "auth.key"
        create_key(self.key)
        self.procs: dict[str, subprocess.Popen] = {}
        self.hops: dict[str, dict] = {}

    def out(self, host: str) -> Path:
        return self.d / host

    def start(self, host: str) -> None:
        log = open(self.d / f"{host}.out", "wb")  # noqa: SIM115 - owned by the child
        cmd = ["ip", "netns", "exec", NS[host], PY, "-m", "services.cli", "launch", str(MANIFEST), "--host", host,
               "--out", str(self.out(host)), "--auth-key", str(self.key), "--security-dir", str(self.secdir),
               *[f"--set={s}" for s in self.sets]]
        self.procs[host] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        log.close()

    def wait(self, host: str, timeout: float) -> int | None:
        try:
            return self.procs[host].wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, host: str, timeout: float = 30.0) -> int | None:
        p = self.procs[host]
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        code = self.wait(host, timeout)
        if code is None:
            p.kill()
            p.wait(10)
        return code

    def stop_all(self) -> dict[str, int | None]:
        return {h: self.stop(h) for h in ("robot", "lab", "station") if h in self.procs}

    def state(self, host: str) -> dict:
        return json.loads((self.out(host) / "launch.json").read_text())

    def text(self, host: str) -> str:
        return (self.d / f"{host}.out").read_text(errors="replace")

    def wait_log(self, host: str, service: str, needle: str, timeout: float) -> bool:
        path = self.out(host) / "logs" / f"{service}.log"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if path.exists() and needle in path.read_text(errors="replace"):
                return True
            if any(p.poll() is not None for p in self.procs.values()):
                return False
            time.sleep(0.05)  # polling a log file, bounded by the deadline
        return False

    def netns(self, host: str, *cmd: str, timeout: float = 30) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", NS[host], *cmd], capture_output=True, text=True, cwd=ROOT,
                              timeout=timeout, env=dict(os.environ))

    def reset(self, tries: int = 3) -> subprocess.CompletedProcess:
        """`cushion estop --reset` on the robot host; again (up to `tries`, 1 s apart) while the monitor refuses
        it because the cause persists (a link or router still coming back on the loaded machine)."""
        for _ in range(tries):
            r = self.netns("robot", PY, "-m", "services.cli", "estop", "--reset", "--auth-key", str(self.key),
                           "--config", str(self.out("robot") / "zenoh" / "client.json5"), "--timeout", "5")
            if r.returncode == 0:
                return r
            time.sleep(1.0)
        return r


def _messages(paths: list[Path], robot: str = "r1") -> dict[str, list[tuple[int, object]]]:
    """rel key -> [(log_time ns, decoded message)] of the data keys, in file order."""
    types = {"state/plant": PlantState, "cmd/wheels": WheelForces, "plan/reference": Reference,
             "safety/estop": EStop}
    out: dict[str, list] = {k: [] for k in types}
    for path in paths:
        for m in read_mcap(path):
            rel = relative(robot, m.topic)
            if rel in types:
                out[rel].append((m.log_time, codec.decode(types[rel], m.data)))
    return out


def _stats(values: list[float]) -> tuple[float, float]:
    v = sorted(values)
    return statistics.median(v), v[min(len(v) - 1, int(0.99 * len(v)))]


def _speed(st: PlantState) -> float:
    return math.hypot(st.Xdot[0], st.Xdot[1])


# -- run 1: paper-sim on the sim clock across three hosts -------------------------------------------------------

def _hops(dep: Deployment) -> dict[str, dict]:
    """Ping an echo on the robot host and one on the lab host from the robot host (tests/integration/hop_probe.py)
    through the running deployment's routers: name -> the probe's figures."""
    # Under the access control only a relaying principal may put keys of its own choosing: the probe runs
    # with the router's client certificate, on keys under cushion/r1/ (the recording keeps them).
    probe = [PY, "-m", "tests.integration.hop_probe", "--prefix", "cushion/r1/probe"]
    confs = {h: _as_principal(dep.out(h) / "zenoh" / "client.json5", dep.secdir, "router", dep.d / f"probe-{h}.json5")
             for h in ("robot", "lab")}
    echoes = [subprocess.Popen(["ip", "netns", "exec", NS[h], *probe, "echo", "--config",
                                str(confs[h]), "--name", name, "--seconds", "20"],
                               cwd=ROOT, stdout=open(dep.d / f"echo-{name}.log", "wb"), stderr=subprocess.STDOUT)
              for h, name in (("robot", "local"), ("lab", "remote"))]
    try:
        r = dep.netns("robot", *probe, "ping", "--config", str(confs["robot"]),
                      "--name", "local", "--name", "remote", "--count", "200", "--rate", "100")
    finally:
        for p in echoes:
            p.kill()
            p.wait(10)
    logs = "".join((dep.d / f"echo-{n}.log").read_text() for n in ("local", "remote"))
    assert r.returncode == 0, r.stdout + r.stderr + logs
    return {d["name"]: d for d in map(json.loads, r.stdout.strip().splitlines())}


def _stranger(dep: Deployment, host: str, conf: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", NS[host], PY, "-m", "tests.integration.stranger", "--config",
                             str(conf), *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _result(p: subprocess.Popen, timeout: float = 60) -> dict:
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def paper(namespaces, credentials, tmp_path_factory):
    dep = Deployment(tmp_path_factory.mktemp("paper"), credentials)
    t0 = time.monotonic()
    for h in ("station", "lab", "robot"):
        dep.start(h)
    try:
        assert dep.wait_log("robot", "twin", "start: clock=", 120), {h: dep.text(h)[-800:] for h in HOSTS}
        # while the hop probe runs: a stranger without a certificate, then with the operator's, on the station;
        # one with the planner's on the lab host
        strangers = {
            "station": _stranger(dep, "station", dep.out("station") / "zenoh" / "client.json5", "--bare",
                                 "--key", "cmd/wheels", "--count", "20"),
            "lab": _stranger(dep, "lab", dep.out("lab") / "zenoh" / "planner.json5", "--key", "control/gains",
                             "--count", "5")}
        dep.hops = _hops(dep)
        dep.strangers = {h: _result(p) for h, p in strangers.items()}
        robot_code = dep.wait("robot", 240)
        wall = time.monotonic() - t0
        codes = dep.stop_all()
    finally:
        for h in dep.procs:
            dep.stop(h, 10)
    codes["robot"] = robot_code
    print(f"\npaper-sim across 3 hosts: {wall:.1f} s wall from launch to arrival")
    return dep, codes, wall


def test_paper_sim_across_hosts_reaches_the_goal_within_a(paper):
    dep, codes, _ = paper
    assert codes == {"robot": 0, "lab": 0, "station": 0}, {h: dep.text(h)[-800:] for h in HOSTS}
    assert "the robot arrived at the goal" in dep.text("robot")
    states = [m for _, m in _messages([dep.out("station") / "run.mcap"])["state/plant"]]
    assert len(states) > 1000
    goal = resolve("paper-sim").source
    last = states[-1]
    assert math.hypot(last.X[0] - goal.goal[0], last.X[1] - goal.goal[1]) <= goal.goal_tolerance
    assert max(abs(s.Xdot[2]) for s in states) <= A_SAFE
    assert not any(s.estop or s.collision for s in states)


def test_the_station_records_every_message_each_publisher_sent(paper):
    """Per key, the station's MCAP holds what the publishers' diagnostics (asked by their launchers at the end)
    say they sent: every lockstep key and the gains exactly. The twin's own count comes from its states."""
    from services.recorder.mcap_writer import mcap_counts

    dep, _, _ = paper
    counts = {relative("r1", k): v for k, v in mcap_counts(dep.out("station") / "run.mcap").items()}
    sent: dict[str, int] = {}
    for h in ("robot", "lab"):
        for d in dep.state(h)["diags"].values():
            for key, n in d["published"].items():
                sent[key] = sent.get(key, 0) + n
    assert {"cmd/wheels", "plan/reference", "sense/ranges", "safety/verdict", "control/gains"} <= set(sent), sent
    print("recorded / sent: " + ", ".join(f"{k} {counts.get(k, 0)}/{n}" for k, n in sorted(sent.items())))
    for key, n in sent.items():
        assert counts.get(key, 0) == n, (key, counts.get(key, 0), n)
    # one state per command (the lockstep), every one of them recorded
    assert counts["state/plant"] == counts["cmd/wheels"] == counts["safety/verdict"]


def _last_diag(path: Path, service: str) -> dict:
    """The last diagnostics `service` published, from a recording (received/published/rejected counts)."""
    last = None
    for m in read_mcap(path):
        if relative("r1", m.topic) == f"diag/{service}":
            st = codec.decode(ServiceStatus, m.data)
            if last is None or st.seq > last.seq:
                last = st
    assert last is not None, f"no diag/{service} in {path}"
    return {"received": dict(last.received), "published": dict(last.published), "rejected": dict(last.rejected)}


def _count(diag: dict, kind: str, key: str) -> int:
    return diag.get(kind, {}).get(key, 0)


def test_strangers_in_the_station_and_on_the_lab_host_reach_nothing(paper):
    """No certificate: no session. The operator's certificate: its cmd/wheels reach no one (the twin received
    exactly the commands the controller sent, and the station's recording, on the stranger's own router, holds
    none of the forged ones). The planner's certificate on the lab host: its control/gains reach no one (the
    controller received only the gain manager's)."""
    dep = paper[0]
    st, lab = dep.strangers["station"], dep.strangers["lab"]
    print(f"\nstranger without a certificate: {st.get('bare_error', 'OPENED')}")
    assert st["bare_opened"] is False
    assert st["puts"] == 20 and lab["puts"] == 5
    robot = dep.state("robot")["diags"]
    ctl, gains = robot["controller"], robot["gains"]
    twin = _last_diag(dep.out("station") / "run.mcap", "twin")  # the twin's last word (it ended on arrival)
    sent = _count(ctl, "published", "cmd/wheels")
    assert sent > 1000
    assert _count(twin, "received", "cmd/wheels") + _count(twin, "rejected", "cmd/wheels") == sent, (twin, sent)
    msgs = _messages([dep.out("station") / "run.mcap"])
    assert not [m for _, m in msgs["cmd/wheels"] if m.stamp_ns == 1]
    got = _count(ctl, "received", "control/gains") + _count(ctl, "rejected", "control/gains")
    assert got == _count(gains, "published", "control/gains") >= 1, (ctl, gains)
    print(f"stranger puts: 20 cmd/wheels (operator, station), 5 control/gains (planner, lab host): the twin received "
          f"{_count(twin, 'received', 'cmd/wheels')} commands = the controller's {sent}; the controller received {got} "
          f"gain sets = the gain manager's")


def test_hop_latency_within_and_across_hosts(paper):
    """Half the round trip through the deployment's routers, measured while paper-sim runs: client → robot
    router → client (within a host) and client → robot router → lab router → client (across the veth).
    Printed, not asserted on time."""
    results = paper[0].hops
    for name in ("local", "remote"):
        r = results[name]
        assert r["received"] >= 0.95 * r["sent"], r
        print(f"hop latency {'within the robot host' if name == 'local' else 'robot host -> lab host'}: "
              f"median {r['median_us']:.0f} µs, p99 {r['p99_us']:.0f} µs (half the round trip, 100 Hz, 200 B, "
              "during the paper-sim run)")


# -- run 2: eq28 on the wall clock, with faults ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def faults(namespaces, credentials, tmp_path_factory):
    """eq28 (wall clock, 24 s, the paper-safe gains: no gain manager to wait for) with the reference on the lab
    host; the timeline of faults (wall ns)."""
    sets = ("scenario=eq28", "clock=wall", "duration=24", "gains=paper-safe")
    dep = Deployment(tmp_path_factory.mktemp("faults"), credentials, sets)
    t: dict[str, int] = {}
    resets = {}
    try:
        for h in ("station", "lab", "robot"):
            dep.start(h)
        assert dep.wait_log("robot", "twin", "start: clock=", 90), {h: dep.text(h)[-800:] for h in HOSTS}
        t["start"] = time.time_ns()
        trigger = dep.d / "estop.go"  # the operator's e-stop from the station, opened now, put on the trigger
        stranger = _stranger(dep, "station", dep.out("station") / "zenoh" / "client.json5", "--key",
                             "safety/estop", "--count", "3", "--trigger", str(trigger))
        time.sleep(2.0)
        t["cut"] = time.time_ns()
        _ip("-n", NS["robot"], "link", "set", ROBOT_LAB_DEV, "down")
        time.sleep(2.0)
        _ip("-n", NS["robot"], "link", "set", ROBOT_LAB_DEV, "up")
        t["restore"] = time.time_ns()
        time.sleep(2.0)
        t["reset1"] = time.time_ns()
        resets["after link"] = dep.reset()
        t["reset1_done"] = time.time_ns()
        time.sleep(2.0)
        t["router_kill"] = time.time_ns()
        os.kill(dep.state("lab")["procs"]["router"]["pid"], signal.SIGKILL)
        time.sleep(3.0)
        t["reset2"] = time.time_ns()
        resets["after router"] = dep.reset()
        t["reset2_done"] = time.time_ns()
        time.sleep(2.0)
        trigger.touch()
        t["stranger_estop"] = time.time_ns()
        time.sleep(1.5)
        t["controller_kill"] = time.time_ns()
        os.kill(dep.state("robot")["procs"]["controller"]["pid"], signal.SIGKILL)
        time.sleep(2.0)
        t["recorder_kill"] = time.time_ns()
        os.kill(dep.state("station")["procs"]["recorder"]["pid"], signal.SIGKILL)
        time.sleep(2.0)
        robot_code = dep.wait("robot", 60)
        codes = dep.stop_all()
        codes["robot"] = robot_code
    finally:
        for h in dep.procs:
            dep.stop(h, 10)
    dep.strangers = {"station": _result(stranger, 30)}
    station = dep.out("station")
    files = sorted(station.glob("run.*.mcap")) + [station / "run.mcap"]
    return dep, t, resets, codes, _messages([f for f in files if f.exists()])


def _link_cut_figures(t, msgs) -> dict:
    refs = [(lt, m) for lt, m in msgs["plan/reference"]]
    last_ref = max((m for lt, m in refs if lt < t["restore"]), key=lambda m: m.stamp_ns)
    promised = last_ref.next_ns or last_ref.stamp_ns + 50_000_000
    stale = promised + round(REF_TIMEOUT_S * 1e9)
    cmds = [m for _, m in msgs["cmd/wheels"] if m.stamp_ns >= last_ref.stamp_ns]
    onset = next(m.stamp_ns for m in cmds if m.mode != "track")
    states = [m for _, m in msgs["state/plant"]]
    after = [s for s in states if s.stamp_ns >= onset]
    rest = next(s.stamp_ns for s in after if _speed(s) < REST_SPEED and abs(s.Xdot[2]) < REST_SPEED)
    window = [s for s in states if t["cut"] <= s.stamp_ns <= t["reset1"]]
    return {"stale_ns": stale, "onset_ms": (onset - stale) / 1e6, "rest_s": (rest - stale) / 1e9,
            "speed_at_stale": max((_speed(s) for s in states if abs(s.stamp_ns - stale) < 10_000_000), default=0.0),
            "max_thetadot": max(abs(s.Xdot[2]) for s in window)}


def test_link_cut_stops_the_robot_and_it_stays_stopped_until_reset(faults):
    dep, t, resets, codes, msgs = faults
    f = _link_cut_figures(t, msgs)
    engaged = [(lt, m) for lt, m in msgs["safety/estop"] if m.engaged and t["cut"] < lt < t["reset1"]]
    print(f"\nlink cut robot-lab: reference stale at +{(f['stale_ns'] - t['cut']) / 1e6:.0f} ms after the cut; "
          f"controlled stop began {f['onset_ms']:.0f} ms after it went stale (speed then {f['speed_at_stale']:.3f} "
          f"m/s); e-stop latched by {engaged[0][1].source if engaged else 'nobody'} at "
          f"+{(engaged[0][1].stamp_ns - f['stale_ns']) / 1e6:.0f} ms; at rest {f['rest_s']:.2f} s after stale; "
          f"max |θ̇| {f['max_thetadot']:.3f} rad/s")
    assert f["onset_ms"] <= 200.0
    assert engaged, "the monitor latched no e-stop when the reference went stale"
    assert f["max_thetadot"] <= A_SAFE
    assert f["rest_s"] <= 3.0  # the stopping budget: rest within ~2 s from 0.5 m/s (docs/safety.md)
    states = [m for _, m in msgs["state/plant"]]
    # the link is back (the lab's references arrive again) but nothing moves until the reset
    assert any(t["restore"] < lt < t["reset1"] for lt, _ in msgs["plan/reference"])
    held = [s for s in states if t["restore"] + 500_000_000 <= s.stamp_ns <= t["reset1"]]
    assert held and max(_speed(s) for s in held) < REST_SPEED
    assert resets["after link"].returncode == 0, resets["after link"].stdout + resets["after link"].stderr
    moving = [s for s in states if t["reset1_done"] <= s.stamp_ns <= t["router_kill"]]
    assert max(_speed(s) for s in moving) > 2 * REST_SPEED, "the run did not resume after the reset"


def test_router_restart_on_the_lab_host_stops_then_resumes_with_a_reset(faults):
    dep, t, resets, codes, msgs = faults
    lab = dep.state("lab")
    assert lab["restarts"].get("router") == 1, lab["events"]
    refs = [lt for lt, _ in msgs["plan/reference"]]
    before = max(lt for lt in refs if lt < t["router_kill"] + 50_000_000)
    back = min(lt for lt in refs if lt > t["router_kill"] + 50_000_000)
    engaged = [m for lt, m in msgs["safety/estop"] if m.engaged and t["router_kill"] < lt < t["reset2"]]
    states = [m for _, m in msgs["state/plant"]]
    stopped = [s for s in states if back <= s.stamp_ns <= t["reset2"]]
    window = [s for s in states if t["router_kill"] <= s.stamp_ns <= t["reset2_done"]]
    print(f"\nlab router SIGKILL: references gap {(back - before) / 1e9:.2f} s (restarted by its launcher, clients "
          f"reconnected); e-stop by {engaged[0].source if engaged else 'nobody'}; max |θ̇| "
          f"{max(abs(s.Xdot[2]) for s in window):.3f} rad/s")
    assert engaged
    assert stopped and _speed(stopped[-1]) < REST_SPEED
    assert max(abs(s.Xdot[2]) for s in window) <= A_SAFE
    assert resets["after router"].returncode == 0, resets["after router"].stdout + resets["after router"].stderr
    moving = [s for s in states if t["reset2_done"] <= s.stamp_ns <= t["controller_kill"]]
    assert max(_speed(s) for s in moving) > 2 * REST_SPEED, "the run did not resume after the reset"


def test_a_lost_controller_is_not_restarted_the_launcher_stops_the_robot(faults):
    dep, t, _, codes, msgs = faults
    robot = dep.state("robot")
    assert "controller" not in robot["restarts"]
    assert any("controller" in f and "not restarted" in f for f in robot["failures"]), robot["failures"]
    assert codes["robot"] == 1  # a lost safety-loop service is a failed run
    by_launch = [m for lt, m in msgs["safety/estop"] if m.engaged and m.source == "launch"]
    assert by_launch and "controller" in by_launch[0].reason
    states = [m for _, m in msgs["state/plant"] if m.stamp_ns > t["controller_kill"]]
    assert states and max(abs(s.Xdot[2]) for s in states) <= A_SAFE


def test_the_operators_certificate_on_the_station_engages_the_e_stop(faults):
    """What the operator may do from the station, across the station-robot link: the plant latches its e-stop."""
    dep, t, _, _, msgs = faults
    ours = [(lt, m) for lt, m in msgs["safety/estop"] if m.source == "stranger"]
    assert ours and ours[0][1].engaged
    put = dep.strangers["station"]["first_put_ns"]  # taken just before its first put
    # The states by their receipt on the station (log time, the same wall clock as the put's): a state's own stamp
    # is its tick's, which lags the wall clock when the twin's loop is late on a loaded machine (measured 68 ms).
    states = msgs["state/plant"]
    before = [s for lt, s in states if put - 500_000_000 <= lt < put]
    after = [s for lt, s in states if put + 300_000_000 <= lt <= t["controller_kill"]]
    latched = next(lt for lt, s in states if lt >= put and s.estop)
    print(f"\noperator e-stop from the station: the plant's first e-stopped state reached the station "
          f"{(latched - put) / 1e6:.0f} ms after the put")
    assert before and not any(s.estop for s in before)  # released just before the put
    assert after and all(s.estop for s in after)


def test_the_recorder_is_restarted_into_a_new_file(faults):
    dep, t, _, codes, msgs = faults
    station = dep.state("station")
    assert station["restarts"].get("recorder") == 1, station["events"]
    assert (dep.out("station") / "run.1.mcap").exists() and (dep.out("station") / "run.mcap").exists()
    from services.recorder.mcap_writer import mcap_counts

    after = mcap_counts(dep.out("station") / "run.mcap")  # the restarted recorder's file: the run's last words
    print(f"\nrecorder restarted: {sum(after.values())} messages in its new file "
          f"({after.get('cushion/r1/state/plant', 0)} states)")
    assert sum(after.values()) > 0
    assert codes["station"] == 0


def test_control_tick_on_the_robot_host_with_and_without_the_remote_services(faults):
    """The twin's tick (its states' receive times on the station; their stamps are the tick schedule) and the
    loop's turnaround (state → command, both as received by
    the station: the robot-local part), while the lab's reference is attached (before the cut) and while the
    lab is cut off (the controller commands the stop on the robot host alone). Printed."""
    _, t, _, _, msgs = faults
    st_log = {m.stamp_ns: lt for lt, m in msgs["state/plant"]}
    cmd_log = {m.stamp_ns: lt for lt, m in msgs["cmd/wheels"]}
    f = _link_cut_figures(t, msgs)
    for label, lo, hi in (("remote attached", t["start"] + 500_000_000, t["cut"]),
                          ("lab cut off", f["stale_ns"] + 500_000_000, t["restore"])):
        stamps = sorted(s for s in st_log if lo <= s <= hi)
        assert len(stamps) > 100, (label, len(stamps))
        received = [st_log[s] for s in stamps]
        tick = _stats([(b - a) / 1e6 for a, b in zip(received, received[1:], strict=False)])
        turn = _stats([(cmd_log[s] - st_log[s]) / 1e6 for s in stamps if s in cmd_log])
        print(f"robot tick, {label}: period (as received on the station) median {tick[0]:.2f} ms p99 "
              f"{tick[1]:.2f} ms; state→command median {turn[0]:.2f} ms p99 {turn[1]:.2f} ms ({len(stamps)} ticks)")
        assert turn[0] < 50.0  # the loop answers on the robot host (a figure, printed; only a gross failure asserted)
