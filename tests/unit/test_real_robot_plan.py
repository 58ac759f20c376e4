"""The real robot's stack plan: `cushion run --plant robot --can IFACE:CHANNEL` and a manifest's `can` start no
simulated ODrive, give the bridge that bus and the monitor `--collisions none`, take the rangers from the board;
what only a simulator can do is refused in one line; a bus that cannot be opened is named before anything starts."""

from __future__ import annotations

import re
import shlex
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from services.deploy.manifest import SIM_CAN_LINK, ManifestError, check_manifest
from services.run.cli import check_args, parser, run_dir
from services.run.real_robot import ARPHRD_CAN, probe_can
from services.run.stack import build, load_stack, run_values
from services.runtime.config import DEPLOY_DIR
from services.runtime.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
STACK = ROOT / "deploy" / "stacks" / "twin.toml"
BRIDGE_PARAMS = str(DEPLOY_DIR / "params" / "bridge.toml")


def started(argv: str, out) -> dict[str, list[str]]:
    """{name: args} of every service the run starts, in order, from the default stack file."""
    args = parser().parse_args([*shlex.split(argv), "--out", str(out)])
    spec, _ = check_args(args)
    out = run_dir(args, spec)
    return {s.name: s.args for s in build(load_stack(args.stack), run_values(args, spec, out))}


def test_with_can_the_run_starts_no_simulated_odrive_and_the_bridge_gets_the_bus(tmp_path):
    got = started("--plant robot --can socketcan:can0 --gains paper-safe --duration 5 --no-record", tmp_path / "O")
    key = str(tmp_path / "O" / "auth.key")
    assert list(got) == ["monitor", "controller", "reference", "shadow", "bridge"]
    assert got["monitor"] == ["--mode", "enforce", "--clock", "wall", "--critical", "controller,bridge", "--feedback",
                              "state", "--auth-key", key, "--collisions", "none"]
    assert got["bridge"] == ["--can", "socketcan:can0", "--scenario", "eq28", "--wait-for",
                             "monitor,controller,reference,shadow", "--auth-key", key, "--monitor-timeout", "0.3",
                             "--duration", "5.0", "--params", BRIDGE_PARAMS]
    # A simulated ODrive someone else started, on its loopback link: the same plan.
    loop = started("--plant robot --can cushion_loopback:127.0.0.1:5999 --no-record", tmp_path / "L")
    assert "odrive" not in loop and loop["bridge"][:2] == ["--can", "cushion_loopback:127.0.0.1:5999"]
    assert loop["monitor"][-2:] == ["--collisions", "none"]


def test_without_can_the_robot_plant_still_starts_the_simulated_odrive(tmp_path):
    got = started("--plant robot --no-record", tmp_path / "O")
    assert list(got)[-3:] == ["odrive", "shadow", "bridge"]
    assert got["odrive"][1] == got["bridge"][1] and got["monitor"][-2:] == ["--collisions", "auto"]
    world = started("--plant robot --scenario paper-sim --no-record", tmp_path / "W")
    assert world["monitor"][-2:] == ["--collisions", "truth"]
    assert world["ultrasonics"] == ["--scenario", "paper-sim", "--clock", "wall"]


def test_a_world_on_the_real_robot_reads_the_ranger_board(tmp_path):
    got = started("--plant robot --can socketcan:can0 --scenario paper-sim --rangers /dev/ttyUSB0 --no-record",
                  tmp_path / "O")
    assert "odrive" not in got and got["monitor"][-2:] == ["--collisions", "none"]
    assert got["ultrasonics"] == ["--clock", "wall", "--source", "serial", "--port", "/dev/ttyUSB0"]
    assert got["planner"][:2] == ["--scenario", "paper-sim"]


@pytest.mark.parametrize(("argv", "needle"), [
    ("--plant robot --can socketcan:can0 --scenario paper-sim",
     "scenario paper-sim is a world: with --can the rangers are the robot's board, give --rangers PORT"),
    ("--plant robot --can socketcan:can0 --rangers /dev/ttyUSB0", "--rangers is for world scenarios"),
    ("--plant robot --scenario paper-sim --rangers /dev/ttyUSB0", "--rangers needs --plant robot --can"),
    ("--can socketcan:can0", "--can needs --plant robot"),
    ("--plant robot --can socketcan:can0 --load-kg 20", "--load-kg sets the simulated ODrive's true load"),
    ("--plant robot --can socketcan:can0 --load-change 3:20", "--load-change needs the twin alone"),
    ("--plant robot --can socketcan:can0 --scenario eq28-room --feedback camera",
     "--feedback camera needs the twin alone"),
    ("--plant robot --can socketcan:can0 --standby twin", "--can does not go with --standby"),
    ("--plant robot --can can0", "--can expects INTERFACE:CHANNEL"),
    ("--plant robot --can socketcan:can0 --clock sim", "--plant robot runs on the wall clock only"),
])
def test_what_the_real_robot_cannot_do_is_refused(argv, needle, tmp_path):
    with pytest.raises(ConfigError, match=re.escape(needle)):
        started(argv, tmp_path / "O")


def fake_net(root: Path, name: str, kind: int, flags: int) -> Path:
    (root / name).mkdir(parents=True)
    (root / name / "type").write_text(f"{kind}\n")
    (root / name / "flags").write_text(f"{flags:#x}\n")
    return root


def test_probe_names_a_socketcan_interface_that_is_missing_not_can_or_down(tmp_path):
    with pytest.raises(ConfigError, match=re.escape("--can socketcan:can0: no network interface 'can0'")):
        probe_can("socketcan:can0", tmp_path)
    fake_net(tmp_path, "eth9", 1, 0x1003)
    with pytest.raises(ConfigError, match=re.escape("eth9 is not a CAN interface (link type 1")):
        probe_can("socketcan:eth9", tmp_path)
    fake_net(tmp_path, "can1", ARPHRD_CAN, 0x80)
    with pytest.raises(ConfigError, match=re.escape("CAN interface can1 is down: ip link set can1 up type can")):
        probe_can("socketcan:can1", tmp_path)
    fake_net(tmp_path, "can2", ARPHRD_CAN, 0xC1)
    probe_can("socketcan:can2", tmp_path)  # up: fine


def test_probe_needs_someone_hosting_a_loopback_link():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        probe_can(f"cushion_loopback:127.0.0.1:{port}")  # bound: the hub is there
    with pytest.raises(ConfigError, match=re.escape(f"127.0.0.1:{port}: nothing hosts this loopback CAN link")):
        probe_can(f"cushion_loopback:127.0.0.1:{port}")


def test_cushion_run_on_a_missing_can_interface_fails_fast_naming_it(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "run", "--plant", "robot", "--can", "socketcan:can0",
                           "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "socketcan:can0" in proc.stderr and "no network interface 'can0'" in proc.stderr
    assert not (tmp_path / "x").exists()  # nothing started, no run directory


# -- manifests ---------------------------------------------------------------------------------------------

MANIFEST = f"""
[deployment]
name = "t"
stack = "{STACK}"
plant = "robot"
safety_host = "robot"
auth_key = "k.key"

[run]
scenario = "{{scenario}}"
{{run}}

[security]
mode = "none"

[[host]]
name = "robot"
addresses = ["10.0.0.1"]
services = ["recorder", "monitor", "gains", "controller", "ultrasonics", "odrive", "shadow", "bridge", "planner",
            "reference"]
router = {{{{ listen = ["tcp/10.0.0.1:7447"] }}}}
"""


def manifest(tmp_path: Path, run: str, scenario: str = "eq28") -> Path:
    path = tmp_path / "m.toml"
    path.write_text(MANIFEST.format(run=run, scenario=scenario))
    return path


def test_a_manifest_with_can_drives_the_real_robot_and_starts_no_simulator(tmp_path):
    p = check_manifest(manifest(tmp_path, 'can = "socketcan:can0"'))
    got = {s.name: list(s.args) for s in p.services}
    assert "odrive" not in got and got["bridge"][:2] == ["--can", "socketcan:can0"]
    assert got["monitor"][got["monitor"].index("--collisions") + 1] == "none"
    world = check_manifest(manifest(tmp_path, 'can = "socketcan:can0"\nrangers = "/dev/ttyUSB0"', "paper-sim"))
    ult = next(s for s in world.services if s.name == "ultrasonics")
    assert list(ult.args) == ["--clock", "wall", "--source", "serial", "--port", "/dev/ttyUSB0"]


def test_a_manifest_asks_for_the_simulated_odrive_explicitly(tmp_path):
    p = check_manifest(manifest(tmp_path, 'can = "sim"'))
    got = {s.name: list(s.args) for s in p.services}
    assert got["odrive"][:2] == got["bridge"][:2] == ["--can", SIM_CAN_LINK]
    assert got["monitor"][got["monitor"].index("--collisions") + 1] == "auto"


@pytest.mark.parametrize(("run", "scenario", "needle"), [
    ("", "eq28", 'can: plant = "robot" needs the ODrives\' CAN bus: can = "socketcan:can0" drives the real robot'),
    ('can = "can0"', "eq28", "[run] can: expects INTERFACE:CHANNEL"),
    ('can = "socketcan:can0"', "paper-sim", "[run] rangers: scenario paper-sim is a world: on the real robot"),
    ('can = "sim"\nrangers = "/dev/ttyUSB0"', "paper-sim", "[run] rangers: the ranger board is the real robot's"),
])
def test_check_refuses_a_robot_manifest_without_its_bus(tmp_path, run, scenario, needle):
    with pytest.raises(ManifestError) as exc:
        check_manifest(manifest(tmp_path, run, scenario))
    assert any(needle in e for e in exc.value.errors), exc.value.errors


def test_can_on_a_twin_manifest_is_refused(tmp_path):
    path = manifest(tmp_path, 'can = "socketcan:can0"')
    path.write_text(path.read_text().replace('plant = "robot"', 'plant = "twin"').replace('"bridge"', '"twin"'))
    with pytest.raises(ManifestError) as exc:
        check_manifest(path)
    assert any('can and rangers are for plant = "robot"' in e for e in exc.value.errors), exc.value.errors


def old_style_stack(tmp_path: Path) -> Path:
    """The stack file with its simulated ODrive conditioned on robot_up (as before --can): it would start it."""
    text = STACK.read_text()
    assert 'name = "odrive"\nwhen = "odrive_sim"' in text
    path = tmp_path / "old.toml"
    path.write_text(text.replace('name = "odrive"\nwhen = "odrive_sim"', 'name = "odrive"\nwhen = "robot_up"')
                    .replace('"../params/bridge.toml"', f'"{BRIDGE_PARAMS}"'))
    return path


def test_a_stack_that_would_put_a_simulator_on_the_given_bus_is_refused(tmp_path):
    from services.run.cli import run

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as hub:  # the probe finds the link hosted
        hub.bind(("127.0.0.1", 0))
        can = f"cushion_loopback:127.0.0.1:{hub.getsockname()[1]}"
        args = parser().parse_args(["--plant", "robot", "--can", can, "--stack", str(old_style_stack(tmp_path)),
                                    "--out", str(tmp_path / "O")])
        with pytest.raises(ConfigError, match=re.escape(f"--can {can}: this stack would start the simulator odrive")):
            run(args)
    path = manifest(tmp_path, 'can = "socketcan:can0"')
    path.write_text(path.read_text().replace(str(STACK), str(old_style_stack(tmp_path))))
    with pytest.raises(ManifestError) as exc:
        check_manifest(path)
    assert any("[run] can: --can socketcan:can0: this stack would start the simulator odrive" in e
               for e in exc.value.errors), exc.value.errors


def test_the_summary_line_says_collisions_were_not_observed_on_the_given_bus():
    from services.run.summary import collisions_line

    s = {"can": "socketcan:can0", "safety": {"collisions": {"truth_samples": 0, "monitor": "unobserved",
                                                           "mode": "none"}}}
    assert collisions_line(s) == ("  collisions        NOT OBSERVED: --can socketcan:can0: no simulator, nothing on "
                                  "the bus knows the obstacles (the monitor runs --collisions none)")
