"""`cushion run`'s services and their exact arguments, for a representative set of argument combinations;
stack files checked on load; the service registry behind the verbs, the launcher and the monitor.

The expectations are literal: they were captured from the code that built the stack before the
topology moved to `deploy/stacks/` (`services_for` and the twin's arguments in `run()`), so the
stack files must start the same services, in the same order, with the same argument lists.
OUT is the run directory, NAME its name, CAL the default roof-camera calibration.
"""

import importlib.util
import re
import shlex
import subprocess
import sys

import pytest

from services.cli import VERBS
from services.common.registry import ENTRIES
from services.monitor.core import PRODUCERS
from services.run.cli import check_args, parser, run_dir
from services.run.stack import VARIABLES, build, load_stack, run_values
from services.runtime.config import DEPLOY_DIR
from services.runtime.errors import ConfigError
from services.runtime.launch import MODULES

CAL = str(DEPLOY_DIR / "camera" / "roof_camera.toml")

CASES = [
    ('', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28 --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller --feedback state',
        'gains',
        'controller --gains lmi --clock sim',
        'reference --scenario eq28 --clock sim',
        'twin --scenario eq28 --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,reference --verdicts-from monitor',
    ]),
    ('--gains paper-safe --no-record', [
        'monitor --mode enforce --clock sim --critical twin,controller --feedback state',
        'controller --gains paper-safe --clock sim',
        'reference --scenario eq28 --clock sim',
        'twin --scenario eq28 --clock sim --load-kg 60.0 --wait-for monitor,controller,reference '
        '--verdicts-from monitor',
    ]),
    ('--view --duration 5 --monitor observe', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28 --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim --view',
        'monitor --mode observe --clock sim --critical twin,controller --feedback state',
        'gains',
        'controller --gains lmi --clock sim',
        'reference --scenario eq28 --clock sim',
        'twin --scenario eq28 --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,reference --duration 5.0',
    ]),
    ('--load-change 20:15 --load-kg 0 --clock wall', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28 --recording-id NAME --meta '
        'gains=lmi --meta load_kg=0 --meta clock=wall',
        'monitor --mode enforce --clock wall --critical twin,controller --feedback state',
        'gains',
        'controller --gains lmi --clock wall',
        'reference --scenario eq28 --clock wall',
        'twin --scenario eq28 --clock wall --load-kg 0.0 --wait-for '
        'recorder,monitor,gains,controller,reference --verdicts-from monitor --load-at 20:15',
    ]),
    ('--scenario eq13-step --gains paper-unconstrained --no-record', [
        'monitor --mode enforce --clock sim --critical twin,controller --feedback state',
        'controller --gains paper-unconstrained --clock sim',
        'reference --scenario eq13-step --clock sim',
        'twin --scenario eq13-step --clock sim --load-kg 60.0 --wait-for monitor,controller,reference '
        '--verdicts-from monitor',
    ]),
    ('--scenario paper-sim', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario paper-sim --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,planner,ultrasonics --feedback '
        'state',
        'gains',
        'controller --gains lmi --clock sim',
        'ultrasonics --scenario paper-sim --clock sim',
        'planner --scenario paper-sim --clock sim --planner fuzzy --gains-wait 60',
        'twin --scenario paper-sim --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,ultrasonics,planner --verdicts-from monitor',
    ]),
    ('--scenario paper-sim --gains paper-safe --planner apf --no-record --view', [
        'monitor --mode enforce --clock sim --critical twin,controller,planner,ultrasonics --feedback '
        'state',
        'controller --gains paper-safe --clock sim',
        'ultrasonics --scenario paper-sim --clock sim',
        'planner --scenario paper-sim --clock sim --planner apf',
        'twin --scenario paper-sim --clock sim --load-kg 60.0 --wait-for '
        'monitor,controller,ultrasonics,planner --verdicts-from monitor',
    ]),
    ('--scenario corridor --load-change 10:30 --duration 30', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario corridor --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,planner,ultrasonics --feedback '
        'state',
        'gains',
        'controller --gains lmi --clock sim',
        'ultrasonics --scenario corridor --clock sim',
        'planner --scenario corridor --clock sim --planner fuzzy --gains-wait 60',
        'twin --scenario corridor --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,ultrasonics,planner --verdicts-from monitor --duration 30.0 --load-at 10:30',
    ]),
    ('--scenario eq28-room --feedback camera', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28-room --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,estimator --feedback camera',
        'gains',
        'controller --gains lmi --clock sim --state-key state/estimate',
        'reference --scenario eq28-room --clock sim',
        'camera --scenario eq28-room --clock sim --camera CAL',
        'localiser --clock sim --calibration CAL',
        'estimator --clock sim --no-estimate-load',
        'twin --scenario eq28-room --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator --verdicts-from monitor',
    ]),
    ('--scenario eq28-room --feedback camera --gains paper-safe --no-odometry --occlude 3:1.5', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28-room --recording-id NAME --meta '
        'gains=paper-safe --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,estimator --feedback camera',
        'controller --gains paper-safe --clock sim --state-key state/estimate',
        'reference --scenario eq28-room --clock sim',
        'camera --scenario eq28-room --clock sim --camera CAL --occlude-from 3.0 --occlude-for 1.5',
        'localiser --clock sim --calibration CAL',
        'estimator --clock sim --no-odometry --estimate-load',
        'twin --scenario eq28-room --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,controller,reference,camera,localiser,estimator --verdicts-from monitor',
    ]),
    ('--scenario eq28-room --feedback camera --estimate-load --duration 5 --no-record', [
        'monitor --mode enforce --clock sim --critical twin,controller,estimator --feedback camera',
        'gains',
        'controller --gains lmi --clock sim --state-key state/estimate',
        'reference --scenario eq28-room --clock sim',
        'camera --scenario eq28-room --clock sim --camera CAL',
        'localiser --clock sim --calibration CAL',
        'estimator --clock sim --estimate-load',
        'twin --scenario eq28-room --clock sim --load-kg 60.0 --wait-for '
        'monitor,gains,controller,reference,camera,localiser,estimator --verdicts-from monitor --duration 5.0',
    ]),
    ("--scenario eq28-room --feedback camera --no-odometry --no-estimate-load --calibration ''", [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28-room --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,estimator --feedback camera',
        'gains',
        'controller --gains lmi --clock sim --state-key state/estimate',
        'reference --scenario eq28-room --clock sim',
        'camera --scenario eq28-room --clock sim',
        'localiser --clock sim',
        'estimator --clock sim --no-odometry --no-estimate-load',
        'twin --scenario eq28-room --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator --verdicts-from monitor',
    ]),
    ('--scenario clutter --feedback camera --gains paper-safe --view', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario clutter --recording-id NAME --meta '
        'gains=paper-safe --meta load_kg=60 --meta clock=sim --view',
        'monitor --mode enforce --clock sim --critical twin,controller,planner,ultrasonics,estimator '
        '--feedback camera',
        'controller --gains paper-safe --clock sim --state-key state/estimate',
        'ultrasonics --scenario clutter --clock sim',
        'planner --scenario clutter --clock sim --planner fuzzy --state-key state/estimate',
        'camera --scenario clutter --clock sim --camera CAL',
        'localiser --clock sim --calibration CAL',
        'estimator --clock sim --no-estimate-load',
        'twin --scenario clutter --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,controller,ultrasonics,planner,camera,localiser,estimator --verdicts-from monitor',
    ]),
    ('--scenario eq28-room --feedback camera --camera-fit --occlude 2:1', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq28-room --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,estimator --feedback camera',
        'gains',
        'controller --gains lmi --clock sim --state-key state/estimate',
        'reference --scenario eq28-room --clock sim',
        'camera --scenario eq28-room --clock sim --marker-size 0.2 --camera OUT/camera.toml '
        '--occlude-from 2.0 --occlude-for 1.0',
        'localiser --clock sim --marker-size 0.2 --calibration OUT/camera.toml',
        'estimator --clock sim --no-estimate-load',
        'twin --scenario eq28-room --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator --verdicts-from monitor',
    ]),
    ('--scenario eq13-step --feedback camera --camera-fit', [
        'recorder --mcap OUT/run.mcap --rrd OUT/run.rrd --scenario eq13-step --recording-id NAME --meta '
        'gains=lmi --meta load_kg=60 --meta clock=sim',
        'monitor --mode enforce --clock sim --critical twin,controller,estimator --feedback camera',
        'gains',
        'controller --gains lmi --clock sim --state-key state/estimate',
        'reference --scenario eq13-step --clock sim',
        'camera --scenario eq13-step --clock sim --marker-size 0.2 --camera OUT/camera.toml',
        'localiser --clock sim --marker-size 0.2 --calibration OUT/camera.toml',
        'estimator --clock sim --no-estimate-load',
        'twin --scenario eq13-step --clock sim --load-kg 60.0 --wait-for '
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator --verdicts-from monitor',
    ]),
    ('--scenario paper-sim --feedback camera --camera-fit --no-record', [
        'monitor --mode enforce --clock sim --critical twin,controller,planner,ultrasonics,estimator '
        '--feedback camera',
        'gains',
        'controller --gains lmi --clock sim --state-key state/estimate',
        'ultrasonics --scenario paper-sim --clock sim',
        'planner --scenario paper-sim --clock sim --planner fuzzy --gains-wait 60 --state-key '
        'state/estimate',
        'camera --scenario paper-sim --clock sim --marker-size 0.335 --camera OUT/camera.toml',
        'localiser --clock sim --marker-size 0.335 --calibration OUT/camera.toml',
        'estimator --clock sim --no-estimate-load',
        'twin --scenario paper-sim --clock sim --load-kg 60.0 --wait-for '
        'monitor,gains,controller,ultrasonics,planner,camera,localiser,estimator --verdicts-from monitor',
    ]),
]


#: Arguments added after the capture, checked on their own (test_the_key_and_the_monitor_watch_go_to_...).
SAFETY_ARGS = ("--auth-key", "--monitor-timeout", "--collisions")


def without_safety_args(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in SAFETY_ARGS:
            skip = True
        else:
            out.append(a)
    return out


def started(argv: str, out) -> list[list[str]]:
    """[name, *args] of every service the run starts, in order, from the default stack file."""
    args = parser().parse_args([*shlex.split(argv), "--out", str(out)])
    spec, _ = check_args(args)
    out = run_dir(args, spec)
    return [[s.name, *s.args] for s in build(load_stack(args.stack), run_values(args, spec, out))]


@pytest.mark.parametrize(("argv", "expected"), CASES, ids=[c[0] or "defaults" for c in CASES])
def test_services_and_arguments_are_the_captured_ones(argv, expected, tmp_path):
    out = tmp_path / "OUT"
    want = [line.replace("OUT/", f"{out}/").replace(" NAME ", f" {out.name} ").replace("CAL", CAL).split(" ")
            for line in expected]
    assert [without_safety_args(s) for s in started(argv, out)] == want


@pytest.mark.parametrize("argv", [c[0] for c in CASES], ids=[c[0] or "defaults" for c in CASES])
def test_the_key_and_the_monitor_watch_go_to_the_monitor_the_controller_and_the_twin(argv, tmp_path):
    out = tmp_path / "OUT"
    enforce = "--monitor observe" not in argv
    for name, *args in started(argv, out):
        pairs = {a: args[i + 1] for i, a in enumerate(args) if a in SAFETY_ARGS}
        want = {}
        if name in ("monitor", "controller", "twin"):
            want["--auth-key"] = str(out / "auth.key")
        if name in ("controller", "twin") and enforce:
            want["--monitor-timeout"] = "0.3"
        if name == "monitor":  # a world's plant is simulated: collisions are seen on sim/truth (a path has none)
            world = any(w in argv for w in ("paper-sim", "corridor", "clutter"))
            want["--collisions"] = "truth" if world else "auto"
        assert pairs == want, (name, args)


def write(tmp_path, text: str):
    f = tmp_path / "s.toml"
    f.write_text(text)
    return f


PLANT = '[[service]]\nname = "twin"\nargs = ["--wait-for", "{started}"]\n'


@pytest.mark.parametrize(("text", "needle"), [
    ('[[service]]\nname = "controller"\nhost = "robot"\n' + PLANT, "service controller: unknown key host"),
    ('[[service]]\nname = "nosuch"\n' + PLANT, "service nosuch: unknown service"),
    ('[[service]]\nname = "Controller 2"\n' + PLANT, "service #1 needs a name of [a-z0-9_] characters"),
    ('[[service]]\nname = "controller"\nargs = ["{nope}"]\n' + PLANT, "unknown placeholder {nope}"),
    ('[[service]]\nname = "controller"\nargs = ["{clock!r}"]\n' + PLANT, "unknown placeholder {clock}"),
    ('[[service]]\nname = "controller"\nargs = ["{clock"]\n' + PLANT, "bad placeholder"),
    ('[[service]]\nname = "controller"\nwhen = "sometimes"\n' + PLANT, "when must name a run value"),
    ('[[service]]\nname = "controller"\nwhen = "critical"\n' + PLANT, "when must name a run value"),
    ('[[service]]\nname = "controller"\nargs = [{when = "camera"}]\n' + PLANT, "an argument group is"),
    ('[[service]]\nname = "controller"\nargs = [1]\n' + PLANT, "arguments are strings"),
    ('[[service]]\nname = "controller"\ncritical = "yes"\n' + PLANT, "critical must be true or false"),
    ('[[service]]\nname = "controller"\nparams = "missing.toml"\n' + PLANT, "params must name a parameter file"),
    ('[[service]]\nname = "controller"\n', "the last service, controller, must be a plant"),
    ('[[service]]\nname = "controller"\n' + PLANT + '[[service]]\nname = "recorder"\n', "recorder must be the first"),
    ('[[service]]\nname = "controller"\n[[service]]\nname = "controller"\n' + PLANT, "declared twice"),
    ('title = "x"\n' + PLANT, "unknown key title"),
    ('[[service]]\nname = "controller"\nargs = ["a"\n', "invalid TOML"),
])
def test_bad_stack_files_are_one_line_config_errors(tmp_path, text, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)) as exc:
        load_stack(write(tmp_path, text))
    assert "\n" not in str(exc.value) and str(tmp_path) in str(exc.value)


def test_a_user_stack_file(tmp_path):
    """Conditions, format specs, a module of one's own, a parameter file, {critical} in registry order."""
    (tmp_path / "ctl.toml").write_text("")
    stack = load_stack(write(tmp_path, '''
[[service]]
name = "monitor"
args = ["--critical", "{critical}", {when = "not camera", args = ["--load={load_kg:.1f}", "{{x}}"]}]
[[service]]
name = "planner"
critical = true
[[service]]
name = "mine"
module = "my.node"
critical = true
when = "duration"
[[service]]
name = "controller"
critical = true
params = "ctl.toml"
''' + PLANT))
    values = {name: None for name in VARIABLES} | {"camera": False, "load_kg": 60, "duration": 5.0}
    got = [(s.name, s.module, s.args) for s in build(stack, values)]
    assert got == [
        ("monitor", "services.monitor.node", ["--critical", "controller,planner,mine", "--load=60.0", "{x}"]),
        ("planner", "services.planner.node", []),
        ("mine", "my.node", []),
        ("controller", "services.controller.node", ["--params", str(tmp_path / "ctl.toml")]),
        ("twin", "twin.node", ["--wait-for", "monitor,planner,mine,controller"]),
    ]
    assert [s.name for s in build(stack, values | {"duration": None})] == ["monitor", "planner", "controller", "twin"]


def test_a_placeholder_without_a_value_is_a_config_error(tmp_path):
    stack = load_stack(write(tmp_path, '[[service]]\nname = "controller"\nargs = ["{duration}"]\n' + PLANT))
    with pytest.raises(ConfigError, match=re.escape('{duration} has no value in this run (guard it with when')):
        build(stack, {name: None for name in VARIABLES})


def test_cushion_run_refuses_a_bad_stack_file_with_exit_2(tmp_path):
    bad = write(tmp_path, '[[service]]\nname = "nosuch"\n' + PLANT)
    proc = subprocess.run([sys.executable, "-m", "services.cli", "run", "--stack", str(bad), "--out",
                           str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "unknown service" in proc.stderr
    assert not (tmp_path / "x").exists()


def test_the_registry_gives_the_verbs_the_launcher_and_the_monitor_producers():
    assert VERBS["run"][0] == "services.run.cli" and VERBS["gains"][0] == "services.gains.cli"
    assert VERBS["gains-node"][0] == MODULES["gains"] == "services.gains.node"
    assert set(MODULES) == {e.service for e in ENTRIES if e.service and e.module}
    assert VERBS["bridge"][0] == MODULES["bridge"] == "services.bridge.node"
    assert VERBS["odrive-sim"][0] == MODULES["odrive"] == "twin.odrive_node"
    assert PRODUCERS == {"state/plant": ("twin", "bridge"), "cmd/wheels": ("controller",),
                         "plan/reference": ("reference", "planner"), "sense/ranges": ("ultrasonics",),
                         "state/estimate": ("estimator",)}
    for e in ENTRIES:
        if e.module is not None:
            assert importlib.util.find_spec(e.module) is not None, e.module


def test_a_declared_service_without_a_module_is_not_implemented_yet(tmp_path, monkeypatch):
    from services.common.registry import SERVICES, Entry

    monkeypatch.setitem(SERVICES, "lidar", Entry(None, None, "a lidar (not implemented yet)", service="lidar"))
    with pytest.raises(ConfigError, match="service lidar: not implemented yet"):
        load_stack(write(tmp_path, '[[service]]\nname = "lidar"\n' + PLANT))


def test_plant_robot_starts_the_simulated_odrive_and_the_bridge_last(tmp_path):
    """--plant robot: the wall clock, a loopback CAN link on a free port, the simulated ODrive before the bridge."""
    got = started("--plant robot --gains paper-safe --duration 5 --no-record", tmp_path / "OUT")
    can = got[-1][got[-1].index("--can") + 1]
    assert re.fullmatch(r"cushion_loopback:127\.0\.0\.1:\d+", can)
    key = str(tmp_path / "OUT" / "auth.key")
    assert got == [
        ["monitor", "--mode", "enforce", "--clock", "wall", "--critical", "controller,bridge", "--feedback", "state",
         "--auth-key", key, "--collisions", "auto"],
        ["controller", "--gains", "paper-safe", "--clock", "wall", "--auth-key", key, "--monitor-timeout", "0.3"],
        ["reference", "--scenario", "eq28", "--clock", "wall"],
        ["odrive", "--can", can, "--scenario", "eq28", "--load-kg", "60.0"],
        ["shadow"],
        ["bridge", "--can", can, "--scenario", "eq28", "--wait-for", "monitor,controller,reference,odrive,shadow",
         "--auth-key", key, "--monitor-timeout", "0.3", "--duration", "5.0",
         "--params", str(DEPLOY_DIR / "params" / "bridge.toml")],
    ]
    without = started("--plant robot --gains paper-safe --duration 5 --no-record --no-shadow", tmp_path / "OUT2")
    assert [g[0] for g in without] == ["monitor", "controller", "reference", "odrive", "bridge"]


@pytest.mark.parametrize(("argv", "needle"), [
    ("--plant robot --clock sim", "--plant robot runs on the wall clock only"),
    ("--plant robot --scenario eq28-room --feedback camera", "--feedback camera needs the twin alone"),
    ("--plant robot --load-change 10:30", "--load-change needs the twin alone"),
    ("--plant twin --standby robot --load-change 10:30", "--load-change needs the twin alone"),
    ("--plant twin --standby robot --clock wall --feedback camera --scenario eq28-room",
     "--feedback camera needs the twin alone"),
])
def test_plant_robot_refuses_what_it_cannot_do(argv, needle, tmp_path):
    with pytest.raises(ConfigError, match=re.escape(needle)):
        started(argv, tmp_path / "OUT")


def test_conditions_must_choose_exactly_one_plant_last(tmp_path):
    both = load_stack(write(tmp_path, PLANT.replace('"twin"', '"bridge"') + PLANT))
    with pytest.raises(ConfigError, match=re.escape("this run would start 2 plants (bridge, twin)")):
        build(both, {name: None for name in VARIABLES})
    none = load_stack(write(tmp_path, '[[service]]\nname = "controller"\n' + PLANT.replace(
        'name = "twin"', 'name = "twin"\nwhen = "robot"')))
    with pytest.raises(ConfigError, match=re.escape("this run would start 0 plants (none)")):
        build(none, {name: None for name in VARIABLES})
