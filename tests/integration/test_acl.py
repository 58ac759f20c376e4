"""The router's access control, user/password and mutual TLS, as `cushion run` sets them up, over real routers.

One router with the generated ACL and a wall-clock twin (module fixture), then a `cushion run` under the
measured attack: a session answering each twin state ahead of the controller with +750 N per wheel
(tests/integration/test_forged_commands.py; without access control it drove |θ̇| to 115.6 rad/s before
the e-stop joined the lockstep). From a session without credentials the router refuses the connection;
from one with the operator's credentials (which may put safety/estop) it drops every command.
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

from schemas import EStop, Gains, Keys, PlantState, ServiceStatus, WheelForces, codec, encode
from services.common.limits import A_SAFE
from services.run.cli import EXIT_ESTOP, run
from services.runtime import security as sec
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.launch import Stack
from twin.plant import TwinParams

pytestmark = pytest.mark.integration

K = Keys("r1")
F = TwinParams().f_max
DT_NS = 5_000_000


class Plant:
    """A read-only probe (the supervisor's principal) of the twin's states."""

    def __init__(self, stack: Stack):
        self.node = Node("probe", "r1", stack.client_config(sec.SUPERVISOR))
        self.node.open()
        self.cond = threading.Condition()
        self.states: list[PlantState] = []
        self.gains: list[Gains] = []
        self.node.subscribe("state/plant", self._keep)
        self.node.subscribe("control/gains", self._keep)

    def _keep(self, msg) -> None:
        with self.cond:
            (self.states if isinstance(msg, PlantState) else self.gains).append(msg)
            self.cond.notify_all()

    def wait(self, pred, timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def twin_received(self, rel: str) -> int:
        return self.node.get("diag/twin", ServiceStatus, timeout=2.0)[0].received.get(rel, 0)


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    d = tmp_path_factory.mktemp("acl")
    prep = sec.prepare(d / "zenoh", sec.principals_for(["twin", "controller", "gains"]))
    with Stack(d / "logs", security=prep) as stack:
        stack.start_router()
        stack.start("twin", ["--scenario", "eq28", "--clock", "wall", "--duration", "120", "--wait-for", ""])
        plant = Plant(stack)
        try:
            assert not wait_alive(plant.node, ["twin"], 30), stack.procs["twin"].tail()
            assert plant.wait(lambda: len(plant.states) >= 20), "no plant states"
            yield stack, plant
        finally:
            plant.node.close()


def _open_time(conf) -> float:
    t0 = time.perf_counter()
    zenoh.open(conf).close()
    return time.perf_counter() - t0


def test_no_credentials_or_a_wrong_password_and_the_router_refuses_the_session(bus):
    stack, _ = bus
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(build_config(connect=[stack.endpoint]))
    wrong = build_config(connect=[stack.endpoint])
    wrong.insert_json5("transport/auth/usrpwd", json.dumps({"user": "controller", "password": "guess"}))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(wrong)
    # What `ps` shows everyone: the processes' command lines name credential files, never a password.
    passwords = sec.read_users(stack.security.directory).values()
    for name, proc in stack.procs.items():
        argv = open(f"/proc/{proc.pid}/cmdline", "rb").read().decode()
        assert "--zenoh-auth" in argv and not any(pw in argv for pw in passwords), name
    print(f"\n  usrpwd session open+close {1e3 * _open_time(stack.client_config('operator')):.1f} ms")


def test_the_operator_cannot_drive_the_plant_but_can_stop_it(bus):
    """The forger of test_forged_commands with the operator's credentials: +750 N answering each state."""
    stack, plant = bus
    sent = []
    with zenoh.open(stack.client_config(sec.OPERATOR)) as s:
        pub = s.declare_publisher(K["cmd/wheels"], congestion_control=zenoh.CongestionControl.BLOCK)

        def on_state(sample):
            st = codec.decode(PlantState, sample.payload.to_bytes())
            for k in range(1, 4):
                pub.put(encode(WheelForces(stamp_ns=st.stamp_ns + k * DT_NS, f1=F, f2=F, f3=F)))
                sent.append(st.stamp_ns)

        sub = s.declare_subscriber(K["state/plant"], on_state)
        n0 = len(plant.states)
        assert plant.wait(lambda: len(plant.states) >= n0 + 200), "the twin stopped publishing"
        sub.undeclare()
        during = plant.states[n0:]
        assert len(sent) >= 300
        assert plant.twin_received("cmd/wheels") == 0, "a command from the operator reached the plant"
        assert not any(st.u_applied == (F, F, F) for st in during)
        assert max(abs(st.Xdot[2]) for st in during) < 1e-9, "the plant turned"  # at rest, to rounding

        # The operator may engage the e-stop, and the twin obeys it.
        estop = s.declare_publisher(K["safety/estop"], congestion_control=zenoh.CongestionControl.BLOCK)
        estop.put(encode(EStop(stamp_ns=plant.states[-1].stamp_ns, engaged=True, source="user", reason="acl test")))
        assert plant.wait(lambda: plant.states[-1].estop), "the operator's e-stop did not reach the plant"

    # The counter can count: one zero-force command from the controller's principal arrives.
    with zenoh.open(stack.client_config("controller")) as s:
        s.put(K["cmd/wheels"], encode(WheelForces(stamp_ns=plant.states[-1].stamp_ns, f1=0.0, f2=0.0, f3=0.0)),
              congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while plant.twin_received("cmd/wheels") == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert plant.twin_received("cmd/wheels") == 1
    print(f"\n  operator: {len(sent)} forged +{F:g} N commands, the twin received 0; its e-stop obeyed")


def test_gains_from_any_principal_but_the_gain_manager_are_dropped(bus):
    stack, plant = bus
    forged = Gains(stamp_ns=1, kp=(-1e6,) * 3, kd=(-1e-3,) * 3, a=A_SAFE, certified_bound=0.1, source="forged")
    for principal in ("controller", "twin", sec.OPERATOR):
        with zenoh.open(stack.client_config(principal)) as s:
            s.put(K["control/gains"], encode(forged), congestion_control=zenoh.CongestionControl.BLOCK)
    genuine = Gains(stamp_ns=2, kp=(-11.5,) * 3, kd=(-5.3,) * 3, a=A_SAFE, source="lmi:test")
    with zenoh.open(stack.client_config("gains")) as s:
        s.put(K["control/gains"], encode(genuine), congestion_control=zenoh.CongestionControl.BLOCK)
    assert plant.wait(lambda: any(g.source == "lmi:test" for g in plant.gains)), "the gain manager's put was lost"
    time.sleep(0.5)  # the forgeries went first, each from its own session: give them as long again
    assert [g.source for g in plant.gains] == ["lmi:test"]


def test_mutual_tls_admits_the_right_certificate_only(tmp_path):
    prep = sec.prepare(tmp_path / "pki", sec.principals_for(["controller"]), mode="mtls")
    other = sec.make_certs(tmp_path / "other", {"localhost": ["localhost", "127.0.0.1"]}, ["controller"])
    with Stack(tmp_path / "logs", security=prep) as stack:
        endpoint = stack.start_router()
        assert endpoint.startswith("tls/localhost:")
        t_tls = _open_time(stack.client_config("controller"))
        with zenoh.open(stack.client_config("controller")) as s, \
                zenoh.open(stack.client_config(sec.SUPERVISOR)) as watcher:
            got = threading.Event()
            _sub = watcher.declare_subscriber(K["cmd/wheels"], lambda sample: got.set())
            list(watcher.liveliness().get(K.alive_all, timeout=1.0))  # a round trip: the router has the sub
            s.put(K["cmd/wheels"], b"{}")
            assert got.wait(5), "the controller's certificate (CN=controller) may put cmd/wheels"
        foreign = build_config(connect=[endpoint])
        for k, v in sec.client_overrides(other, "controller", "mtls").items():
            foreign.insert_json5(k, v)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(foreign)  # same CN, another CA
        no_cert = build_config(connect=[endpoint])
        no_cert.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(prep.directory / "ca.pem")}))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(no_cert)
    print(f"\n  mTLS session open+close {1e3 * t_tls:.1f} ms")


def test_the_full_force_attack_on_a_run_drives_nothing(run_args):
    """`cushion run` (usrpwd + ACL by default) under the forger of test_forged_commands with the operator's
    credentials: every command is dropped at the router, the run is a clean run."""
    seen = {"sent": 0}

    def hook(stack, watch):
        seen["watch"] = watch
        s = seen["session"] = zenoh.open(stack.client_config(sec.OPERATOR))
        pub = s.declare_publisher(K["cmd/wheels"], congestion_control=zenoh.CongestionControl.BLOCK)

        def on_state(sample):
            st = codec.decode(PlantState, sample.payload.to_bytes())
            if st.stamp_ns >= 1_000_000_000:
                for k in range(1, 21):
                    pub.put(encode(WheelForces(stamp_ns=st.stamp_ns + k * DT_NS, f1=F, f2=F, f3=F)))
                    seen["sent"] += 1
        seen["sub"] = s.declare_subscriber(K["state/plant"], on_state)

    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--no-record", name="attacked")
    args.duration = 3.0
    code, s = run(args, on_started=hook)
    seen["sub"].undeclare()
    seen["session"].close()
    assert s["security"]["mode"] == "usrpwd" and "operator" in s["security"]["principals"]
    assert seen["sent"] > 1000
    assert code == 0 and not s["safety"]["estop_engaged"], (s["failures"], s["safety"])
    assert s["rejected_by_service"].get("twin", 0) == 0
    assert s["max_abs_theta_dot"] < A_SAFE and s["saturated_steps"] == 0, s["max_abs_theta_dot"]
    states = seen["watch"].states.values()
    assert len(states) == 601 and not any(st.u_applied == (F, F, F) for st in states), "a forgery was applied"
    print(f"\n  {seen['sent']} forged +{F:g} N commands from the operator's session: max |θ̇| "
          f"{s['max_abs_theta_dot']:.4f} rad/s, {s['saturated_steps']} saturated steps, exit {code}")


@pytest.mark.parametrize("how", ["mtls", "insecure"])
def test_a_run_over_mutual_tls_with_the_operators_estop_and_an_insecure_run_that_says_so_on_every_line(run_args, how):
    flags = ["--security", "mtls"] if how == "mtls" else ["--insecure"]
    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--no-record", *flags, name=how)
    out = Path(args.out)
    seen = {}

    def operator(stack, watch):  # mTLS: the operator engages the e-stop with what the run directory holds
        assert watch.wait_state(200_000_000, timeout=60)
        seen["estop"] = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--run-dir", str(out),
                                        "--reason", "acl test"], capture_output=True, text=True, timeout=60)

    args.duration = 6.0 if how == "mtls" else 1.0
    code, s = run(args, on_started=operator if how == "mtls" else None)
    if how == "mtls":
        e = seen["estop"]
        assert e.returncode == 0 and "estop=on" in e.stdout, (e.stdout, e.stderr)
        assert code == EXIT_ESTOP and s["stopped_by"]["source"] == "user", (s["failures"], s["stopped_by"])
    else:
        assert code == 0, s["failures"]
    assert s["security"]["mode"] == how
    lines = [ln for f in sorted((out / "logs").glob("*.log")) for ln in f.read_text().splitlines() if ln.strip()]
    assert len(lines) >= 6
    if how == "mtls":
        assert (out / "endpoint").read_text().startswith("tls/localhost:")
        assert sec.cert_principals(out / "zenoh") == sorted(s["security"]["principals"])
        assert not any("INSECURE" in ln for ln in lines)
    else:
        assert not (out / "zenoh").exists()
        assert all("INSECURE" in ln for ln in lines), [ln for ln in lines if "INSECURE" not in ln][:3]
