"""The access control, credentials and certificates generated from the registry (services/runtime/security.py)."""

import json
import os
import stat
import subprocess
import sys

import pytest
import zenoh

from schemas import Keys
from services.common.registry import SERVICES
from services.runtime import security as sec
from services.runtime.bus import authenticated, build_config
from services.runtime.errors import ConfigError
from services.runtime.launch import Stack

ROBOT = "r7"
K = Keys(ROBOT)
ALL = sec.known_principals()
ACL = sec.acl(ALL, ROBOT)
#: Every key anyone publishes, with every service's diagnostics: what a principal could try to put.
CATALOGUE = sorted({k for e in SERVICES.values() for k in e.publishes}
                   | {f"diag/{p}" for p in ALL} | {"plan/goal", "control/load", "plant/switch", "diag/switch"})


def test_every_service_may_put_what_it_publishes_and_its_own_diagnostics():
    for name, entry in SERVICES.items():
        for rel in (*entry.publishes, f"diag/{name}"):
            assert sec.may_put(ACL, name, K[rel]), (name, rel)


def test_no_service_may_put_another_services_keys():
    for name, entry in SERVICES.items():
        for rel in CATALOGUE:
            if rel not in entry.publishes and rel != f"diag/{name}" and name != sec.ROUTER:
                assert not sec.may_put(ACL, name, K[rel]), (name, rel)
    # the ones the measured attacks used
    assert not sec.may_put(ACL, "planner", K["cmd/wheels"]) and not sec.may_put(ACL, "twin", K["control/gains"])
    assert not sec.may_put(ACL, "controller", K["safety/estop"])
    # the router relays: it may put anything of its robot (what other routers' clients publish)
    assert all(sec.may_put(ACL, sec.ROUTER, K[rel]) for rel in CATALOGUE)


def test_the_operator_may_put_only_the_estop_the_switch_requests_and_its_own_diagnostics():
    allowed = {rel for rel in CATALOGUE if sec.may_put(ACL, sec.OPERATOR, K[rel])}
    assert allowed == {"safety/estop", "plant/switch", "diag/switch"}
    # and the diagnostics of the two sessions of cushion estop and the one of cushion switch
    assert all(sec.may_put(ACL, sec.OPERATOR, K[f"diag/{n}"]) for n in ("estop", "estop_probe", "switch"))
    assert not any(sec.may_put(ACL, sec.OPERATOR, K[rel]) for rel in ("cmd/wheels", "plant/active", "plant/handover",
                                                                      "state/plant", "control/load", "control/gains"))


#: Who may put each key of the handover protocol and of the shadow twin (the router aside, which relays all).
PUTTERS = {
    "plant/switch": {sec.OPERATOR},  # cushion switch (the plants obey it only signed, at rest, e-stop latched)
    "plant/active": {"twin", "bridge"},  # the plant announcing itself (latched)
    "plant/handover": {"twin", "bridge"},  # the plants' answers
    "state/plant": {"twin", "bridge"},
    "state/shadow": {"shadow"},
    "shadow/residual": {"shadow"},
    "control/load": {"shadow", sec.SUPERVISOR},  # the shadow's estimate; the supervisor's --load-change
    "diag/switch": {sec.OPERATOR},
}
#: Who may serve them (queryable + reply): the latched ones, to late joiners (the standby plant and cushion switch
#: query plant/active; the gain manager and the controller control/load).
SERVERS = {"plant/switch": set(), "plant/active": {"twin", "bridge"}, "control/load": {"shadow", sec.SUPERVISOR},
           "diag/switch": {sec.OPERATOR}}


@pytest.mark.parametrize("rel", sorted(PUTTERS))
def test_each_key_of_the_switch_and_the_shadow_is_put_by_exactly_its_producers(rel):
    others = [p for p in ALL if p != sec.ROUTER]
    assert {p for p in others if sec.may_put(ACL, p, K[rel])} == PUTTERS[rel]
    servers = {p for p in others if sec.may(ACL, p, "declare_queryable", K[rel])}
    assert servers <= PUTTERS[rel]  # nobody answers queries for a key it may not put
    if rel in SERVERS:
        assert servers == SERVERS[rel]
        assert servers == {p for p in others if sec.may(ACL, p, "reply", K[rel])}
    # every principal reads it: the monitor, the recorder, the plants (plant/switch) and the tools
    assert all(sec.may(ACL, p, "declare_subscriber", K[rel]) and sec.may(ACL, p, "query", K[rel]) for p in ALL)


def test_the_acl_denies_by_default_and_names_full_keys_of_its_robot_only():
    assert ACL["enabled"] and ACL["default_permission"] == "deny"
    exprs = [k for r in ACL["rules"] for k in r["key_exprs"]]
    assert exprs and all(k.startswith(f"cushion/{ROBOT}/") for k in exprs)
    assert all(r["permission"] == "allow" for r in ACL["rules"])
    assert not sec.may_put(ACL, "controller", Keys("r1")["cmd/wheels"]), "another robot's keys"
    assert not sec.may_put(ACL, "nobody", K["cmd/wheels"])
    # Tokens: each service only its own alive/<service>.
    tokens = {r["id"]: r["key_exprs"] for r in ACL["rules"]
              if "liveliness_token" in r["messages"] and "ingress" in r["flows"] and r["id"] != "router_relay"}
    assert tokens == {f"{s}_token": [K.alive(s)] for s in SERVICES if s != sec.ROUTER}
    # The router relays everything; everyone reads everything (ingress reads, egress all).
    read = next(r for r in ACL["rules"] if r["id"] == "read")
    assert set(read["messages"]) == set(sec.READ) and read["key_exprs"] == [K.all]
    by_mtls = sec.acl(["controller"], ROBOT, by="cert_common_names")
    assert {"id": "p_controller", "cert_common_names": ["controller"]} in by_mtls["subjects"]
    with pytest.raises(ConfigError, match="unknown principal"):
        sec.acl(["intruder"], ROBOT)


def test_the_acl_is_a_valid_zenoh_router_config():
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(ACL))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_prepare_writes_private_files_and_no_secret_reaches_a_command_line(tmp_path):
    prep = sec.prepare(tmp_path / "zenoh", sec.principals_for(["controller", "controller#late", "twin"]), robot="r1")
    assert _mode(prep.directory) == 0o700
    users = sec.read_users(prep.directory)
    assert set(users) == {"router", "run", "operator", "controller", "twin"} and len(set(users.values())) == 5
    for f in [prep.directory / "users.txt", *prep.files.values()]:
        assert _mode(f) == 0o600, f
    stack = Stack(tmp_path / "logs", endpoint="tcp/127.0.0.1:1", security=prep)
    argv = stack.auth_args("controller#late")
    assert argv == ["--zenoh-auth", str(prep.files["controller"])]
    assert not any(pw in " ".join(argv) for pw in users.values())
    conf = build_config(connect=["tcp/127.0.0.1:1"], auth=prep.file("controller"))
    assert authenticated(conf) and json.loads(conf.get_json("transport/auth/usrpwd/user")) == "controller"
    router = build_config(mode="router", listen=["tcp/127.0.0.1:1"], auth=prep.file("router"))
    assert authenticated(router) and json.loads(router.get_json("access_control/enabled"))
    assert not authenticated(build_config()) and not authenticated(build_config(mode="router"))
    with pytest.raises(ConfigError, match="no credentials for 'planner'"):
        prep.file("planner")
    with pytest.raises(ConfigError, match="not found"):
        build_config(auth=tmp_path / "missing.json")


def test_certs_make_a_ca_router_certificates_with_the_hosts_addresses_and_client_cns(tmp_path):
    hosts = sec.parse_hosts("localhost,robot=10.0.0.2+robot.lan")
    assert hosts == {"localhost": ["localhost", "127.0.0.1"], "robot": ["robot", "10.0.0.2", "robot.lan"]}
    from services.runtime.certs import write_tls

    files = write_tls(tmp_path / "pki", hosts, ["controller", "operator"], robot="r1")
    d = tmp_path / "pki"
    assert set(files) == {"router-localhost", "router-robot", "router", "controller", "operator"}

    def show(pem, *what):
        return subprocess.run(["openssl", "x509", "-in", str(d / pem), "-noout", *what], capture_output=True,
                              text=True, check=True).stdout

    assert "DNS:robot, IP Address:10.0.0.2, DNS:robot.lan" in show("router-robot.pem", "-ext", "subjectAltName")
    assert "CN = controller" in show("controller.pem", "-subject")
    assert "TLS Web Client Authentication" in show("controller.pem", "-ext", "extendedKeyUsage")
    ok = subprocess.run(["openssl", "verify", "-CAfile", str(d / "ca.pem"), str(d / "router-robot.pem")],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert _mode(d / "ca.key") == _mode(d / "controller.key") == _mode(d / "controller.json") == 0o600
    acl = json.loads((d / "router-robot.json").read_text())["access_control"]
    assert {"id": "p_operator", "cert_common_names": ["operator"]} in acl["subjects"]
    assert sec.cert_principals(d) == ["controller", "operator", "router"]


def test_cushion_certs_rejects_bad_hosts_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.cli", "certs", str(tmp_path / "x"), "--hosts", "a b"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bad host name" in r.stderr


def test_insecure_logs_say_so_on_every_line(capsys):
    import logging

    from services.runtime import config

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(config._format("svc")))
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        config.mark_insecure(True)
        logging.getLogger("cushion.svc").warning("hello")
        config.mark_insecure(False)
        logging.getLogger("cushion.svc").warning("again")
    finally:
        root.removeHandler(handler)
    err = capsys.readouterr().err.splitlines()
    assert " INSECURE svc WARNING hello" in err[-2] and "INSECURE" not in err[-1], err


def test_a_run_on_a_foreign_router_needs_insecure(tmp_path):
    from services.run.cli import check_args, parser

    with pytest.raises(ConfigError, match="--connect needs --insecure"):
        check_args(parser().parse_args(["--connect", "tcp/127.0.0.1:7447", "--out", str(tmp_path / "o")]))


def test_cushion_estop_run_dir_without_operator_credentials_is_one_clear_line(tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / "zenoh").mkdir(parents=True)
    (run_dir / "endpoint").write_text("tcp/127.0.0.1:9\n")
    r = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--run-dir", str(run_dir)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no operator credentials" in r.stderr, r.stderr
    from services.monitor.estop_cli import from_run_dir
    from services.runtime.config import service_parser

    prep = sec.prepare(run_dir / "zenoh", sec.principals_for([]))
    args = service_parser("x", "x").parse_args([])
    args.run_dir = str(run_dir)
    from_run_dir(args)
    assert args.zenoh_auth == str(prep.file(sec.OPERATOR)) and args.connect == ["tcp/127.0.0.1:9"]


def test_cushion_switch_run_dir_takes_the_operators_credentials_or_says_what_is_missing(tmp_path):
    run_dir = tmp_path / "run"

    def switch(*argv):
        return subprocess.run([sys.executable, "-m", "services.cli", "switch", "robot", "--run-dir", str(run_dir),
                               *argv], capture_output=True, text=True, timeout=60)

    r = switch()
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "is not a directory" in r.stderr, r.stderr
    (run_dir / "zenoh").mkdir(parents=True)
    (run_dir / "endpoint").write_text("tcp/127.0.0.1:9\n")
    r = switch()
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no operator credentials" in r.stderr, r.stderr
    prep = sec.prepare(run_dir / "zenoh", sec.principals_for([]))
    r = switch()
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no deployment key" in r.stderr, r.stderr
    from services.common.auth import create_key
    from services.runtime.config import from_run_dir, service_parser

    create_key(run_dir / "auth.key")
    args = service_parser("x", "x").parse_args([])
    args.run_dir = str(run_dir)
    from_run_dir(args, sec.OPERATOR)
    assert args.zenoh_auth == str(prep.file(sec.OPERATOR)) and args.connect == ["tcp/127.0.0.1:9"]
    assert args.auth_key == str(run_dir / "auth.key")
    # With everything there, nothing listens on the endpoint: one line naming the router, exit 1.
    r = switch("--timeout", "0.5")
    assert r.returncode == 1 and "cannot reach the zenoh router at tcp/127.0.0.1:9" in r.stderr, r.stderr
