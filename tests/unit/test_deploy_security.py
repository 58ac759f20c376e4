"""A deployment manifest's [security] applied: credentials for every host, the check, the generated configs."""

from __future__ import annotations

import json
import os
import stat
import subprocess
from pathlib import Path

import pytest

from services.deploy.cli import main
from services.deploy.credentials import principals, problems
from services.deploy.manifest import check_manifest
from services.deploy.systemd import units
from services.deploy.zconf import router_zid, write_configs
from services.runtime.security import may_put, read_users
from tests.unit.test_manifest import BASE

SECURE = {"usrpwd": BASE.format(split="").replace('mode = "none"', 'mode = "usrpwd"\ndir = "sec"'),
          "mtls": BASE.format(split="").replace('mode = "none"', 'mode = "mtls"\ndir = "sec"')
          .replace('"tcp/', '"tls/')}


def _made(tmp_path: Path, mode: str, capsys=None):
    path = tmp_path / "m.toml"
    path.write_text(SECURE[mode])
    assert main([str(path), "--make-credentials"]) == 0
    return check_manifest(path)


def _conf(path: Path) -> dict:
    return json.loads("\n".join(x for x in path.read_text().splitlines() if not x.startswith("//")))


def test_principals_are_every_placed_service_the_operator_and_the_router(tmp_path):
    p = check_manifest(_write_none(tmp_path))
    assert principals(p) == ["router", "operator", "monitor", "gains", "controller", "ultrasonics", "twin",
                             "planner", "reference", "recorder"]  # reference: placed, not started by paper-sim


def _write_none(tmp_path: Path) -> Path:
    path = tmp_path / "m.toml"
    path.write_text(BASE.format(split=""))
    return path


def test_usrpwd_routers_get_the_dictionary_their_own_login_and_the_acl(tmp_path):
    p = _made(tmp_path, "usrpwd")
    users = read_users(tmp_path / "sec")
    assert set(users) == set(principals(p))
    assert stat.S_IMODE(os.stat(tmp_path / "sec" / "users.txt").st_mode) == 0o600
    for host in ("robot", "lab", "station"):
        confs = write_configs(p, host, tmp_path / host)
        r = _conf(confs["router"])
        auth = r["transport"]["auth"]["usrpwd"]
        # the router's own user/password: a router that connects to another logs in with them
        assert auth["user"] == "router" and auth["password"] == users["router"]
        assert auth["dictionary_file"] == str((tmp_path / "sec" / "users.txt").resolve())
        acl = r["access_control"]
        assert acl["default_permission"] == "deny"
        assert may_put(acl, "controller", "cushion/r1/cmd/wheels")
        assert not may_put(acl, "operator", "cushion/r1/cmd/wheels")
        assert may_put(acl, "operator", "cushion/r1/safety/estop")
        assert not may_put(acl, "planner", "cushion/r1/control/gains")
        assert may_put(acl, "router", "cushion/r1/cmd/wheels")  # relays the linked routers' clients
        # a connecting router knows the router it connects to by that one's ZID (no user name reaches it)
        peers = [x for x in acl["subjects"] if x["id"] == "peer_routers"]
        assert r["id"] == router_zid("t", host)
        assert peers == ([] if host == "robot" else [{"id": "peer_routers", "zids": [router_zid("t", "robot")]}])
        assert _conf(confs["client"])["transport"]["auth"]["usrpwd"]["user"] == "operator"
        for s in p.on(host):
            assert _conf(confs[s.name])["transport"]["auth"]["usrpwd"] == {"user": s.name, "password": users[s.name]}
        for f in confs.values():
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o600
    assert problems(p) == []


def test_systemd_units_name_the_credential_files_never_a_secret(tmp_path):
    p = _made(tmp_path, "usrpwd")
    secrets = set(read_users(tmp_path / "sec").values())
    text = ""
    for host in ("robot", "lab", "station"):
        confs = write_configs(p, host, tmp_path / host / "zenoh")
        text += "".join(units(p, host, confs, tmp_path / host).values())
    assert "--config " + str(tmp_path / "robot" / "zenoh" / "controller.json5") in text
    assert not any(s in text for s in secrets)


def test_mtls_router_certificates_carry_the_hosts_addresses_and_the_check_sees_a_mismatch(tmp_path, capsys):
    p = _made(tmp_path, "mtls")
    d = tmp_path / "sec"
    assert problems(p) == []
    san = subprocess.run(["openssl", "x509", "-in", str(d / "router-robot.pem"), "-noout", "-ext", "subjectAltName"],
                         capture_output=True, text=True, check=True).stdout
    assert "10.0.0.1" in san and "127.0.0.1" in san
    r = _conf(write_configs(p, "robot", tmp_path / "robot")["router"])
    assert r["listen"]["endpoints"] == ["tls/127.0.0.1:7447", "tls/10.0.0.1:7447"]
    tls = r["transport"]["link"]["tls"]
    assert tls["enable_mtls"] and tls["listen_certificate"].endswith("router-robot.pem")
    assert tls["connect_certificate"].endswith("/router.pem")  # what it presents when it connects to another
    lab = _conf(write_configs(p, "lab", tmp_path / "lab")["router"])
    assert lab["connect"]["endpoints"] == ["tls/10.0.0.1:7447"]
    assert lab["access_control"]["subjects"][0]["cert_common_names"][0] == "router"
    # the robot moves to another address: its certificate no longer matches; a key goes missing
    path = tmp_path / "m.toml"
    path.write_text(SECURE["mtls"].replace("10.0.0.1", "10.0.9.1"))
    (d / "planner.key").unlink()
    assert main([str(path), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any("router-robot.pem: 10.0.9.1 is not in its subjectAltName" in e for e in err), err
    assert any("no planner.key (principal planner)" in e for e in err), err
    assert all(e.startswith("error: ") for e in err)


@pytest.mark.parametrize("edit", [lambda t: t.replace('"tls/10.0.0.2', '"tcp/10.0.0.2'),
                                  lambda t: t.replace('listen = ["tls/10.0.0.3:7447"]',
                                                      'listen = ["tls/10.0.0.3:7447"], local = "tcp/127.0.0.1:7447"')])
def test_mtls_refuses_a_tcp_endpoint(tmp_path, edit, capsys):
    path = tmp_path / "m.toml"
    path.write_text(edit(SECURE["mtls"]))
    assert main([str(path), "--check"]) == 2
    assert "must be tls/ under [security] mode mtls" in capsys.readouterr().err
