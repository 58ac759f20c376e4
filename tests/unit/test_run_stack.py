"""`cushion run`'s services and their exact arguments, for a representative set of argument combinations.

The expectations are literal: they were captured from the code that built the stack before the
topology moved to `deploy/stacks/`, so the stack files must start the same services, in the same
order, with the same argument lists (the twin's included). OUT is the run directory, NAME its
name, CAL the default roof-camera calibration.
"""

import shlex

import pytest

from services import run as R
from services.runtime.config import DEPLOY_DIR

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
        'recorder,monitor,gains,controller,reference',
    ]),
    ('--gains paper-safe --no-record', [
        'monitor --mode enforce --clock sim --critical twin,controller --feedback state',
        'controller --gains paper-safe --clock sim',
        'reference --scenario eq28 --clock sim',
        'twin --scenario eq28 --clock sim --load-kg 60.0 --wait-for monitor,controller,reference',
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
        'recorder,monitor,gains,controller,reference --load-at 20:15',
    ]),
    ('--scenario eq13-step --gains paper-unconstrained --no-record', [
        'monitor --mode enforce --clock sim --critical twin,controller --feedback state',
        'controller --gains paper-unconstrained --clock sim',
        'reference --scenario eq13-step --clock sim',
        'twin --scenario eq13-step --clock sim --load-kg 60.0 --wait-for monitor,controller,reference',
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
        'recorder,monitor,gains,controller,ultrasonics,planner',
    ]),
    ('--scenario paper-sim --gains paper-safe --planner apf --no-record --view', [
        'monitor --mode enforce --clock sim --critical twin,controller,planner,ultrasonics --feedback '
        'state',
        'controller --gains paper-safe --clock sim',
        'ultrasonics --scenario paper-sim --clock sim',
        'planner --scenario paper-sim --clock sim --planner apf',
        'twin --scenario paper-sim --clock sim --load-kg 60.0 --wait-for '
        'monitor,controller,ultrasonics,planner',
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
        'recorder,monitor,gains,controller,ultrasonics,planner --duration 30.0 --load-at 10:30',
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
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator',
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
        'recorder,monitor,controller,reference,camera,localiser,estimator',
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
        'monitor,gains,controller,reference,camera,localiser,estimator --duration 5.0',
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
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator',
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
        'recorder,monitor,controller,ultrasonics,planner,camera,localiser,estimator',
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
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator',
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
        'recorder,monitor,gains,controller,reference,camera,localiser,estimator',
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
        'monitor,gains,controller,ultrasonics,planner,camera,localiser,estimator',
    ]),
]


def started(argv: str, out) -> list[list[str]]:
    """[name, *args] of every service the run starts, the twin last."""
    args = R.parser().parse_args([*shlex.split(argv), "--out", str(out)])
    spec, _ = R.check_args(args)
    if args.load_kg is None:
        args.load_kg = spec.source.load_kg if spec.kind == "world" else 60.0
    if args.fitted_camera is not None:
        args.calibration = str(out / "camera.toml")
    services = R.services_for(args, spec, out)
    twin = ["--scenario", args.scenario, "--clock", args.clock, "--load-kg", str(args.load_kg),
            "--wait-for", ",".join(n for n, _ in services)]
    if args.duration is not None:
        twin += ["--duration", str(args.duration)]
    if args.load_change is not None:
        twin += ["--load-at", args.load_change]
    return [[n, *a] for n, a in services] + [["twin", *twin]]


@pytest.mark.parametrize(("argv", "expected"), CASES, ids=[c[0] or "defaults" for c in CASES])
def test_services_and_arguments_are_the_captured_ones(argv, expected, tmp_path):
    out = tmp_path / "OUT"
    want = [line.replace("OUT/", f"{out}/").replace(" NAME ", f" {out.name} ").replace("CAL", CAL).split(" ")
            for line in expected]
    assert started(argv, out) == want
