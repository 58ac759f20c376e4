"""Router-to-router links under user/password and the access control, with the configs `cushion launch` writes.

Two hosts of a manifest on loopback (robot on 127.0.0.1, lab on 127.0.0.2; the lab's router connects to the
robot's), credentials from `cushion launch --make-credentials`, each router a `cushion router --config` process.
The planner (a client of the lab's router) puts `plan/reference` and, forged, `cmd/wheels`; the recorder's
principal on the robot's router listens. What the link needs, one case each:

- as generated: the reference crosses, the forged command does not (the lab's router drops it);
- the connecting router without a user/password of its own: nothing crosses (the link is refused);
- the listening router's dictionary without the router's entry: nothing crosses;
- the listening router without a user/password of its own (its dictionary only): the reference crosses;
- the connecting router's access control without the subject naming the other router by its ZID: nothing
  crosses (it learns no user name for the router it connected to).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from services.runtime.launch import free_port, wait_port
from tests.unit.test_manifest import STACK

ROOT = Path(__file__).resolve().parents[2]


def _manifest(tmp_path: Path, ports: dict[str, int]) -> Path:
    path = tmp_path / "m.toml"
    path.write_text(f"""
[deployment]
name = "links"
stack = "{STACK}"
safety_host = "robot"
auth_key = "k.key"

[run]
scenario = "paper-sim"

[security]
mode = "usrpwd"
dir = "sec"

[[host]]
name = "robot"
addresses = ["127.0.0.1"]
services = ["monitor", "gains", "controller", "ultrasonics", "twin", "recorder"]
router = {{ listen = ["tcp/127.0.0.1:{ports['robot']}"], local = "tcp/127.0.0.1:{ports['robot_local']}" }}

[[host]]
name = "lab"
addresses = ["127.0.0.2"]
services = ["planner", "reference"]
router = {{ listen = ["tcp/127.0.0.2:{ports['lab']}"], local = "tcp/127.0.0.1:{ports['lab_local']}" }}

[[link]]
from = "lab"
to = "robot"
""")
    return path


def _load(path: Path) -> dict:
    return json.loads("\n".join(x for x in path.read_text().splitlines() if not x.startswith("//")))


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    from services.deploy.manifest import check_manifest
    from services.deploy.zconf import write_configs

    d = tmp_path_factory.mktemp("links")
    ports = {k: free_port() for k in ("robot", "robot_local", "lab", "lab_local")}
    path = _manifest(d, ports)
    r = subprocess.run([sys.executable, "-m", "services.cli", "launch", str(path), "--make-credentials"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    p = check_manifest(path)
    confs = {h: write_configs(p, h, d / h) for h in ("robot", "lab")}
    users = (d / "sec" / "users.txt").read_text()
    (d / "sec" / "users-without-router.txt").write_text(
        "".join(line + "\n" for line in users.splitlines() if not line.startswith("router:")))
    return d, ports, confs


def _variant(conf: Path, dst: Path, edit) -> Path:
    c = _load(conf)
    edit(c)
    dst.write_text(json.dumps(c))
    return dst


def _crossing(d: Path, ports: dict[str, int], robot_conf: Path, lab_conf: Path, confs, wait_s: float) -> dict:
    """Start both routers, the recorder's session on the robot's and the planner's on the lab's; the planner
    puts 5 references and 5 forged commands: rel key -> how many the recorder's session received."""
    procs = [subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", str(c)], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for c in (robot_conf, lab_conf)]
    got: dict[str, int] = {}
    lock = threading.Lock()

    def on(sample) -> None:
        with lock:
            k = str(sample.key_expr).removeprefix("cushion/r1/")
            got[k] = got.get(k, 0) + 1

    try:
        for port, proc in ((ports["robot_local"], procs[0]), (ports["lab_local"], procs[1])):
            assert wait_port(port, 30, proc), "a router did not start"
        with zenoh.open(zenoh.Config.from_file(str(confs["robot"]["recorder"]))) as rec, \
                zenoh.open(zenoh.Config.from_file(str(confs["lab"]["planner"]))) as planner:
            rec.declare_subscriber("cushion/r1/**", on)
            deadline = time.monotonic() + wait_s  # the link (retried every <= 0.5 s) and the subscription
            while time.monotonic() < deadline:
                planner.put("cushion/r1/plan/reference", b"probe")
                time.sleep(0.1)
                with lock:
                    if got.get("plan/reference"):
                        break
            with lock:
                got.clear()
            for _ in range(5):
                planner.put("cushion/r1/plan/reference", b"x")
                planner.put("cushion/r1/cmd/wheels", b"x")
                time.sleep(0.02)
            time.sleep(0.5)
    finally:
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    with lock:
        return dict(got)


def test_as_generated_the_link_relays_what_the_acl_allows(deployment):
    d, ports, confs = deployment
    got = _crossing(d, ports, confs["robot"]["router"], confs["lab"]["router"], confs, 20)
    assert got == {"plan/reference": 5}, got


def test_the_connecting_router_needs_a_user_and_password_of_its_own(deployment):
    d, ports, confs = deployment

    def drop(c):
        c["transport"]["auth"]["usrpwd"] = {"dictionary_file": c["transport"]["auth"]["usrpwd"]["dictionary_file"]}

    lab = _variant(confs["lab"]["router"], d / "lab-router-nologin.json5", drop)
    assert _crossing(d, ports, confs["robot"]["router"], lab, confs, 3) == {}


def test_the_listening_routers_dictionary_must_hold_the_router(deployment):
    d, ports, confs = deployment

    def without(c):
        c["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(d / "sec" / "users-without-router.txt")

    robot = _variant(confs["robot"]["router"], d / "robot-router-nodict.json5", without)
    assert _crossing(d, ports, robot, confs["lab"]["router"], confs, 3) == {}


def test_the_listening_router_needs_no_login_of_its_own(deployment):
    d, ports, confs = deployment

    def drop(c):
        c["transport"]["auth"]["usrpwd"] = {"dictionary_file": c["transport"]["auth"]["usrpwd"]["dictionary_file"]}

    robot = _variant(confs["robot"]["router"], d / "robot-router-nologin.json5", drop)
    assert _crossing(d, ports, robot, confs["lab"]["router"], confs, 20) == {"plan/reference": 5}


def test_the_connecting_router_knows_the_other_only_by_its_zid(deployment):
    """Without the subject that names the robot's router by its ZID, the lab router's access control (which
    learns no user name for a router it connected to) denies everything across the link, both ways."""
    d, ports, confs = deployment

    def no_zid(c):
        acl = c["access_control"]
        acl["subjects"] = [s for s in acl["subjects"] if s["id"] != "peer_routers"]
        acl["policies"] = [p for p in acl["policies"] if p["subjects"] != ["peer_routers"]]

    lab = _variant(confs["lab"]["router"], d / "lab-router-nozid.json5", no_zid)
    assert _crossing(d, ports, confs["robot"]["router"], lab, confs, 3) == {}
