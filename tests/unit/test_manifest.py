"""Deployment manifests (services/deploy): the check, the plan, the generated zenoh configs and systemd units."""

from __future__ import annotations

import configparser
import json
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import zenoh

from services.deploy.cli import main
from services.deploy.manifest import ManifestError, check_manifest
from services.deploy.systemd import units
from services.deploy.zconf import apply_security, write_configs
from services.runtime.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
STACK = ROOT / "deploy" / "stacks" / "twin.toml"
MANIFESTS = sorted(p for p in (ROOT / "deploy").glob("*.toml") if "deployment" in tomllib.loads(p.read_text()))

BASE = f"""
[deployment]
name = "t"
stack = "{STACK}"
safety_host = "robot"
auth_key = "k.key"
{{split}}

[run]
scenario = "paper-sim"
clock = "sim"

[security]
mode = "none"

[[host]]
name = "robot"
addresses = ["10.0.0.1"]
services = ["monitor", "gains", "controller", "ultrasonics", "twin"]
router = {{{{ listen = ["tcp/10.0.0.1:7447"] }}}}

[[host]]
name = "lab"
addresses = ["10.0.0.2"]
services = ["planner", "reference"]
router = {{{{ listen = ["tcp/10.0.0.2:7447"] }}}}

[[host]]
name = "station"
addresses = ["10.0.0.3"]
services = ["recorder"]
router = {{{{ listen = ["tcp/10.0.0.3:7447"] }}}}

[[link]]
from = "lab"
to = "robot"

[[link]]
from = "station"
to = "robot"
"""


def _write(tmp_path: Path, text: str | None = None, split: str = "") -> Path:
    path = tmp_path / "m.toml"
    path.write_text(text if text is not None else BASE.format(split=split))
    return path


def _errors(path: Path, sets=None) -> list[str]:
    with pytest.raises(ManifestError) as exc:
        check_manifest(path, sets)
    return exc.value.errors


def test_there_are_manifests_to_check():
    names = {p.name for p in MANIFESTS}
    assert {"lab.toml", "netns-test.toml"} <= names


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.name)
def test_every_shipped_manifest_passes_the_check(manifest, capsys, tmp_path):
    """With its security material made by the one command (into a temporary directory)."""
    d = ["--security-dir", str(tmp_path / "sec")] if 'mode = "none"' not in manifest.read_text() else []
    if d:
        assert main([str(manifest), "--check", *d]) == 2  # no material yet: one line, exit 2
        assert capsys.readouterr().err.count("error: ") == 1
        assert main([str(manifest), "--make-credentials", *d]) == 0
        capsys.readouterr()
    assert main([str(manifest), "--check", *d]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and ": ok: deployment" in out[0], out


def test_the_base_manifest_is_good(tmp_path):
    p = check_manifest(_write(tmp_path))
    assert [s.name for s in p.on("lab")] == ["planner"]  # paper-sim is a world: no reference source
    assert p.host_of("recorder") == "station"
    assert p.services[-1].name == "twin"
    twin = p.services[-1]
    started = twin.args[twin.args.index("--wait-for") + 1].split(",")
    assert {"recorder", "planner", "controller"} <= set(started)  # the plant waits for the remote services too


def test_a_remote_reference_source_is_critical_to_the_monitor(tmp_path):
    p = check_manifest(_write(tmp_path), {"scenario": "eq28", "clock": "wall"})
    monitor = next(s for s in p.services if s.name == "monitor")
    assert "reference" in monitor.args[monitor.args.index("--critical") + 1].split(",")
    text = BASE.format(split="") + '\n[service.reference]\ncritical = false\n'
    p = check_manifest(_write(tmp_path, text), {"scenario": "eq28", "clock": "wall"})
    monitor = next(s for s in p.services if s.name == "monitor")
    assert "reference" not in monitor.args[monitor.args.index("--critical") + 1].split(",")


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda t: t + "\n[extra]\nx = 1\n", "unknown key extra"),
    (lambda t: t.replace('addresses = ["10.0.0.3"]', 'addresses = ["10.0.0.3"]\ncolour = "red"'),
     "host station: unknown key colour"),
    (lambda t: t.replace('services = ["recorder"]', 'services = ["recorder", "teleporter"]'),
     "unknown service 'teleporter'"),
    (lambda t: t.replace('"gains", "controller",', '"gains",'),
     "service controller runs in this stack but is on no host"),
    (lambda t: t.replace('services = ["recorder"]', 'services = ["recorder", "gains"]'),
     "service gains is placed on 2 hosts"),
    (lambda t: t.replace('from = "station"\nto = "robot"', 'from = "station"\nto = "moon"'), "unknown host 'moon'"),
    (lambda t: t.replace('addresses = ["10.0.0.3"]', 'addresses = ["10.0.0.1"]'),
     "address 10.0.0.1 is also host robot"),
    (lambda t: t.replace('listen = ["tcp/10.0.0.3:7447"]', 'listen = ["tcp/10.0.0.1:7447"]'),
     "is on 10.0.0.1, not one of the host's addresses"),
    (lambda t: t.replace('listen = ["tcp/10.0.0.1:7447"]', 'listen = ["tcp/10.0.0.1:7447", "tcp/10.0.0.1:7447"]'),
     "listens twice on 10.0.0.1:7447"),
    (lambda t: t.replace('services = ["planner", "reference"]', 'services = ["planner", "reference", "monitor"]')
     .replace('"monitor", "gains"', '"gains"'), "service monitor (safety loop) is on host lab"),
    (lambda t: t.replace('mode = "none"', 'mode = "kerberos"'), "[security] mode must be one of none, usrpwd, mtls"),
    (lambda t: t.replace('mode = "none"', 'mode = "mtls"'), "[security] mode mtls needs dir"),
    (lambda t: t.replace('clock = "sim"', 'clock = "lunar"'), "[run] clock must be sim | wall"),
    (lambda t: t + '\n[service.controller]\nrestart = "always"\n', "the safety loop never restarts silently"),
    (lambda t: t.replace('[[link]]\nfrom = "station"\nto = "robot"\n', ""), "host station is linked to no other host"),
    (lambda t: t.replace('safety_host = "robot"', 'safety_host = "attic"'), "safety_host must name a host"),
])
def test_each_error_is_one_line(tmp_path, edit, needle):
    errors = _errors(_write(tmp_path, edit(BASE.format(split=""))))
    assert any(needle in e for e in errors), errors
    assert all("\n" not in e for e in errors)


def test_several_errors_one_line_each_exit_2(tmp_path, capsys):
    text = BASE.format(split="").replace('from = "station"\nto = "robot"', 'from = "station"\nto = "x"')
    text = text.replace('addresses = ["10.0.0.2"]', 'addresses = ["10.0.0.1"]\nfoo = 1')
    assert main([str(_write(tmp_path, text)), "--check"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) >= 3 and all(line.startswith("error: ") for line in lines), lines


def test_a_split_safety_loop_said_so_is_a_warning(tmp_path, capsys):
    text = BASE.format(split="split_safety_loop = true").replace(
        'services = ["planner", "reference"]', 'services = ["planner", "reference", "monitor"]').replace(
        '"monitor", "gains"', '"gains"')
    assert main([str(_write(tmp_path, text)), "--check"]) == 0
    assert "warning: service monitor (safety loop) is on host lab" in capsys.readouterr().err


def test_set_overrides_run_values_and_refuses_unknown_ones(tmp_path):
    path = _write(tmp_path)
    p = check_manifest(path, {"scenario": "eq28", "clock": "wall", "duration": "20"})
    assert p.values["clock"] == "wall" and [s.name for s in p.on("lab")] == ["reference"]
    assert any("--set colour: unknown run value" in e for e in _errors(path, {"colour": "red"}))


def test_generated_zenoh_configs_are_zenohs_own_and_stay_off_the_wildcard(tmp_path):
    p = check_manifest(_write(tmp_path))
    confs = write_configs(p, "lab", tmp_path / "zenoh")
    assert set(confs) == {"router", "client", "planner"}
    for path in confs.values():
        zenoh.Config.from_file(str(path))  # zenoh accepts it (an unknown key would raise)
    body = "\n".join(line for line in confs["router"].read_text().splitlines() if not line.startswith("//"))
    router = json.loads(body)
    assert router["mode"] == "router"
    assert router["listen"]["endpoints"] == ["tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert router["connect"]["endpoints"] == ["tcp/10.0.0.1:7447"]
    assert router["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert "[::]" not in confs["router"].read_text() and "0.0.0.0" not in confs["router"].read_text()
    client = json.loads("\n".join(x for x in confs["planner"].read_text().splitlines() if not x.startswith("//")))
    assert client["mode"] == "client" and client["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert client["connect"]["retry"]["period_max_ms"] <= 500


def test_security_hook_adds_nothing_for_none_and_needs_the_material_otherwise(tmp_path):
    p = check_manifest(_write(tmp_path))
    assert apply_security(p, "robot") == {}
    (tmp_path / "certs").mkdir()
    text = BASE.format(split="").replace('mode = "none"', 'mode = "usrpwd"\ndir = "certs"')
    p = check_manifest(_write(tmp_path, text))
    assert p.manifest.security.mode == "usrpwd" and p.manifest.security.dir == (tmp_path / "certs").resolve()
    with pytest.raises(ConfigError, match="no credentials"):
        apply_security(p, "robot")


def test_systemd_units_carry_the_restart_policy_and_the_config_by_path(tmp_path):
    p = check_manifest(_write(tmp_path))
    written = {}
    for host in ("robot", "station"):
        confs = write_configs(p, host, tmp_path / host / "zenoh")
        written |= units(p, host, confs, tmp_path / host)
    d = tmp_path / "units"
    d.mkdir()
    for name, text in written.items():
        (d / name).write_text(text)
    want = {"cushion-t-robot-controller.service": "no", "cushion-t-robot-twin.service": "no",
            "cushion-t-robot-monitor.service": "no", "cushion-t-robot-gains.service": "on-failure",
            "cushion-t-station-recorder.service": "on-failure", "cushion-t-robot-router.service": "always"}
    for name, restart in want.items():
        cp = configparser.ConfigParser(interpolation=None, strict=True)
        cp.read_string(written[name])
        svc = cp["Service"]
        assert svc["Restart"] == restart, name
        assert svc["KillSignal"] == "SIGINT" and svc["Type"] == "simple"
        assert "--config " + str(tmp_path) in svc["ExecStart"] and ".json5" in svc["ExecStart"]
        assert cp["Install"]["WantedBy"].endswith(".target")
    ctl = configparser.ConfigParser(interpolation=None)
    ctl.read_string(written["cushion-t-robot-controller.service"])
    assert ctl["Unit"]["OnFailure"] == "cushion-t-robot-estop.service"
    assert "ExecStartPre" in written["cushion-t-station-recorder.service"]
    target = configparser.ConfigParser(interpolation=None)
    target.read_string(written["cushion-t-robot.target"])
    assert "cushion-t-robot-twin.service" in target["Unit"]["Wants"].split()
    if shutil.which("systemd-analyze"):
        r = subprocess.run(["systemd-analyze", "verify", *map(str, sorted(d.iterdir()))], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr


def test_set_aside_keeps_every_recording(tmp_path):
    from services.deploy.aside import set_aside

    f = tmp_path / "run.mcap"
    f.write_text("a")
    (tmp_path / "run.1.mcap").write_text("old")
    assert set_aside([str(f), str(tmp_path / "missing.rrd")]) == [tmp_path / "run.2.mcap"]
    assert not f.exists() and (tmp_path / "run.1.mcap").read_text() == "old"


def test_per_service_parameters_arguments_and_restart(tmp_path):
    params = tmp_path / "planner.toml"
    params.write_text("")
    text = BASE.format(split="") + f"""
[service.planner]
params = "{params.name}"
args = ["--log-level", "DEBUG"]

[service.ultrasonics]
restart = "never"
"""
    p = check_manifest(_write(tmp_path, text))
    planner = next(s for s in p.services if s.name == "planner")
    assert planner.args[-4:] == ("--log-level", "DEBUG", "--params", str(params.resolve()))
    assert next(s for s in p.services if s.name == "ultrasonics").restart == "never"
    assert next(s for s in p.services if s.name == "recorder").restart == "on-failure"
    assert all(s.restart == "never" for s in p.services if s.name in ("twin", "controller", "monitor", "planner"))


def test_a_launcher_started_on_the_wrong_host_is_refused_with_one_line(tmp_path):
    from services.deploy.cli import foreign_addresses

    # 10.0.0.2 (the base manifest's lab host) is not this machine's: launching that host here is refused
    # before anything starts (exit 2 by service_main), naming the address.
    assert foreign_addresses(["127.0.0.1", "robot.local"]) == []
    assert foreign_addresses(["10.0.0.2"]) == ["10.0.0.2"]
    with pytest.raises(ConfigError, match=r"--host lab: this machine does not have lab's address 10\.0\.0\.2: "
                                          r"started on the wrong host\?"):
        main([str(_write(tmp_path)), "--host", "lab", "--out", str(tmp_path / "out")])
