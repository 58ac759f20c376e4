"""`cushion run`: run a scenario on the distributed stack, every service in its own process.

An embedded router (or `--connect` to an existing one), then the services of
the stack file (`deploy/stacks/twin.toml`, or `--stack FILE`) in their start
order, the plant last; a supervisor session watches the bus, waits for the
plant to finish the scenario, collects every service's diagnostics, stops
everything with SIGTERM and writes `runs/<name>/summary.json`.

Exit codes (`EXIT_CODES`): 0 the run completed and nothing stopped it; 1 the run failed (a service died
or froze, the router was lost, the plant's states do not cover the run or have gaps, a wait ran out);
2 bad arguments or a bad stack file; 3 the run completed but an e-stop was engaged during it (the
summary's `stopped_by`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from services.common.auth import load_key
from services.runtime.config import DEPLOY_DIR, _Parser
from services.runtime.errors import ConfigError

from .camera_fit import check_camera_view
from .real_robot import check_can_args, check_can_launches, check_can_scenario, probe_can
from .stack import AUTH_KEY_FILE, CREDENTIALS_DIR, DEFAULT_STACK, build, load_stack, run_values
from .summary import format_summary, recording_summary, summarize
from .supervise import BusWatch, supervise

DEFAULT_CALIBRATION = DEPLOY_DIR / "camera" / "roof_camera.toml"
EXIT_OK, EXIT_FAILED, EXIT_ESTOP = 0, 1, 3
#: What `cushion run` exits with (2: ConfigError, from services.runtime.config.service_main).
EXIT_CODES = {EXIT_OK: "the run completed, no e-stop",
              EXIT_FAILED: "the run failed: a service died or froze, the router was lost, the plant's states do not "
                           "cover the run or have gaps, a wait ran out (summary: failures, observed)",
              2: "bad arguments or a bad stack file",
              EXIT_ESTOP: "the run completed but an e-stop was engaged during it (summary: stopped_by)"}


def parser() -> argparse.ArgumentParser:
    """The arguments of `cushion run` (units: s, kg)."""
    p = _Parser(prog="cushion run", description="Run a scenario on the distributed stack (every service a process).",
                epilog="exit codes: " + "; ".join(f"{k} {v}" for k, v in sorted(EXIT_CODES.items())))
    p.add_argument("--scenario", default="eq28",
                   help="eq28 | eq13-step (fixed paths of the paper), a world (paper-sim, paper-experiment, corridor, "
                        "doorway, clutter) or a scenario file")
    p.add_argument("--planner", default="fuzzy", choices=["fuzzy", "apf"], help="planner for world scenarios")
    p.add_argument("--clock", choices=["sim", "wall"],
                   help="sim: lockstep, repeatable (the default with the twin); wall: real time (--plant robot)")
    p.add_argument("--plant", choices=["twin", "robot"], default="twin",
                   help="twin: the plant twin (default); robot: the motor bridge driving a simulated ODrive over a "
                        "loopback CAN link (wall clock), or with --can the ODrives on that bus")
    p.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="--plant robot: drive the ODrives on this CAN bus and start no simulator: socketcan:can0 "
                        "(the real robot), cushion_loopback:127.0.0.1:PORT (a simulated ODrive started elsewhere); "
                        "collisions are then not observed (the monitor runs --collisions none)")
    p.add_argument("--rangers", metavar="PORT",
                   help="--can, world scenarios: the robot's ultrasonic ranger board on this serial port "
                        "(cushion ultrasonics --source serial --port PORT)")
    p.add_argument("--standby", choices=["twin", "robot"],
                   help="also start the other plant on standby (wall clock only): it publishes no state and drives "
                        "nothing until `cushion switch` hands over to it")
    p.add_argument("--no-shadow", dest="shadow", action="store_false",
                   help="--plant robot: do not run the shadow twin (residual monitor rule, load estimate)")
    p.add_argument("--load-kg", type=float,
                   help="true user load m in kg (default: 60, or the world scenario's); the controller assumes 60")
    p.add_argument("--gains", default="lmi",
                   help="lmi (default: the gain manager's certified gains) | paper-safe | paper-unconstrained")
    p.add_argument("--load-change", metavar="T:KG",
                   help="at run time T (s) the true load becomes KG; control/load reports it to the gain manager")
    p.add_argument("--out", help="run directory (default runs/<scenario>-<gains>-<load>kg-<clock>)")
    p.add_argument("--stack", default=str(DEFAULT_STACK),
                   help="stack file: the services to start, their arguments and start order "
                        "(default deploy/stacks/twin.toml)")
    p.add_argument("--connect", help="use this router endpoint instead of starting an embedded one (needs --insecure: "
                   "the run cannot give credentials to a router it did not start)")
    p.add_argument("--security", choices=["usrpwd", "mtls"], default="usrpwd",
                   help="how the run's sessions authenticate to its router, which enforces the access control "
                        "(README, Security): usrpwd (default) a random password per service, mtls a client "
                        "certificate per service from a fresh CA; credentials in <run dir>/zenoh/ (mode 0600)")
    p.add_argument("--insecure", action="store_true",
                   help="debugging only: no credentials, no access control (anyone who reaches the router may "
                        "publish anything); every log line and the summary say INSECURE")
    p.add_argument("--robot", default="r1")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--view", action="store_true", help="spawn a rerun viewer and stream the run to it live")
    p.add_argument("--monitor", choices=["enforce", "observe"], default="enforce",
                   help="safety monitor mode: enforce (default) latches the e-stop on a violation, a collision "
                        "or a lost critical service; observe only reports")
    p.add_argument("--no-record", dest="record", action="store_false",
                   help="do not start the recorder (no run.mcap / run.rrd)")
    p.add_argument("--feedback", choices=["state", "camera"], default="state",
                   help="state: the controller reads the twin's true state (default); camera: the loop closes "
                        "through the roof camera, the ArUco localiser and the Kalman estimator")
    p.add_argument("--camera-fit", action="store_true",
                   help="camera feedback: mount the twin's roof camera over the scenario's room (or path) as low as "
                        "it sees all of it, with a marker sized for that height; its calibration goes to "
                        "<run dir>/camera.toml and both the camera and the localiser use it")
    p.add_argument("--no-odometry", dest="odometry", action="store_false",
                   help="camera feedback: the estimator does not fuse the wheel encoders (camera + force model only)")
    p.add_argument("--estimate-load", action=argparse.BooleanOptionalAction, default=None,
                   help="camera feedback: the estimator learns the user's load (kg) from the motion it sees "
                        "(default: on with --no-odometry, off with the encoders)")
    p.add_argument("--occlude", metavar="T:D", help="camera feedback: hide the marker for D s from T s (fault test)")
    p.add_argument("--calibration", default=str(DEFAULT_CALIBRATION),
                   help="camera feedback: the localiser's calibration file (default deploy/camera/roof_camera.toml)")
    p.add_argument("--duration", type=float, help="run length on the run's clock (s); default: the scenario's")
    p.add_argument("--timeout", type=float, default=600.0, help="wall-time bound on the whole run (s)")
    return p


def parse_load_change(text: str) -> tuple[float, float]:
    """`T:KG` -> (t_s, kg); ConfigError on anything else."""
    try:
        t, kg = (float(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError(f"--load-change expects T:KG (seconds:kilograms), got {text!r}") from None
    if not (t > 0 and math.isfinite(t) and 0 <= kg <= 200):
        raise ConfigError(f"--load-change needs T > 0 s and 0 <= KG <= 200, got {text!r}")
    return t, kg


def parse_occlude(text: str) -> tuple[float, float]:
    """`T:D` -> (from s, for s); ConfigError on anything else."""
    try:
        t, d = (float(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError(f"--occlude expects T:D (start s:duration s), got {text!r}") from None
    if not (math.isfinite(t) and math.isfinite(d) and t >= 0 and 0 < d <= 3600):
        raise ConfigError(f"--occlude needs T >= 0 s and 0 < D <= 3600 s, got {text!r}")
    return t, d


def check_args(args: argparse.Namespace):
    """Validate arguments before anything starts (ConfigError = one line, exit 2); returns (scenario spec, gain
    preset or None for lmi). Resolves defaults in `args`: `load_kg` (the world's, else 60 kg), `estimate_load`,
    `load_change_at` and `occlude_at` (parsed, s), `marker_size` (m) and `fitted_camera` (--camera-fit)."""
    from services.common.gains import GAIN_PRESETS
    from twin.catalog import UnknownScenario, resolve

    check_can_args(args)
    check_plant(args)
    if args.load_kg is not None and not (math.isfinite(args.load_kg) and 0 <= args.load_kg <= 200):
        raise ConfigError(f"--load-kg must be between 0 and 200 kg, got {args.load_kg:g}")
    if args.gains not in GAIN_PRESETS and args.gains != "lmi":
        raise ConfigError(f"unknown --gains {args.gains!r} (known: lmi, {', '.join(sorted(GAIN_PRESETS))})")
    if args.load_change is not None:
        args.load_change_at = parse_load_change(args.load_change)
    args.occlude_at = None
    args.marker_size, args.fitted_camera = None, None
    if args.camera_fit and args.feedback != "camera":
        raise ConfigError("--camera-fit needs --feedback camera")
    if args.occlude is not None:
        if args.feedback != "camera":
            raise ConfigError("--occlude needs --feedback camera")
        args.occlude_at = parse_occlude(args.occlude)
    if args.feedback != "camera" and not args.odometry:
        raise ConfigError("--no-odometry needs --feedback camera")
    if args.feedback != "camera" and args.estimate_load is not None:
        raise ConfigError("--estimate-load and --no-estimate-load need --feedback camera")
    if not (args.timeout > 0):
        raise ConfigError("--timeout must be positive")
    if args.connect is not None and not args.insecure:
        raise ConfigError("--connect needs --insecure: the run cannot give credentials to a router it did not start")
    if args.duration is not None and not (0 < args.duration <= 3600):
        raise ConfigError(f"--duration must be in (0, 3600] s, got {args.duration:g}")
    try:
        spec = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    if args.feedback == "camera":
        check_camera_view(args, spec)
    check_can_scenario(args, spec)
    if args.load_kg is None:
        args.load_kg = spec.source.load_kg if spec.kind == "world" else 60.0
    args.estimate_load = estimate_load(args)
    return spec, GAIN_PRESETS.get(args.gains)


def check_plant(args: argparse.Namespace) -> None:
    """`--plant` and the clock: the twin defaults to the sim clock; the robot runs on the wall clock only (its
    motors keep real time), over a loopback CAN link on a free port (`args.can_link`), or with `--can` over that
    bus (services/run/real_robot.py). `--standby` (the other
    plant, started too) is wall clock only as well."""
    if args.standby is not None:
        if args.standby == args.plant:
            raise ConfigError(f"--standby {args.standby} is the --plant already; the standby is the other plant")
        if args.clock == "sim":
            raise ConfigError("--standby runs on the wall clock only (both plants keep real time, a handover "
                              "happens in real time); drop --clock sim or use --clock wall")
    if "robot" in (args.plant, args.standby):
        which = "--plant robot" if args.plant == "robot" else "--standby robot"
        if args.clock == "sim":
            raise ConfigError(f"{which} runs on the wall clock only; drop --clock sim or use --clock wall")
        for flag, given in (("--feedback camera", args.feedback == "camera"), ("--load-change", args.load_change)):
            if given:
                raise ConfigError(f"{flag} needs the twin alone (--plant twin, no --standby robot): the simulated "
                                  "ODrive has no twin camera or load step")
        from services.runtime.canlink import INTERFACE, free_udp_port

        args.clock = "wall"
        args.can_link = getattr(args, "can", None) or f"{INTERFACE}:127.0.0.1:{free_udp_port()}"
    else:
        args.clock = args.clock or "sim"
        args.can_link = None


def estimate_load(args) -> bool:
    """Whether the estimator learns the load: as asked, else exactly when it has no encoders. Without them the
    velocity the controller sees is predicted through the model's mass, and an empty cushion against the
    assumed 60 kg made the loop unstable (eq28-room: |θ̇| 0.53 within 2 s). With them the velocity is
    measured, and the learned load is biased by the feedback (eq28-room at 60 kg: 0-20 kg found)."""
    return (not args.odometry) if args.estimate_load is None else bool(args.estimate_load)


def run_dir(args: argparse.Namespace, spec) -> Path:
    """Create the run directory (`--out`, or runs/<scenario>-<gains>-<load>kg-<clock>); with --camera-fit, write
    the fitted camera's calibration there and point `args.calibration` at it."""
    label = f"{args.scenario}-{args.planner}" if spec.kind == "world" else args.scenario
    if args.feedback == "camera":
        label += "-camera"
    if args.plant == "robot":
        label += "-robot"
    if args.standby is not None:
        label += f"-standby-{args.standby}"
    out = Path(args.out or f"runs/{Path(label).stem}-{args.gains}-{args.load_kg:g}kg-{args.clock}")
    out.mkdir(parents=True, exist_ok=True)
    if args.fitted_camera is not None:
        from services.vision.calibration import save_calibration

        args.calibration = str(out / "camera.toml")
        save_calibration(args.fitted_camera, args.calibration,
                         meta={"source": f"cushion run --camera-fit for {args.scenario}",
                               "marker_size_m": args.marker_size})
    return out


def new_key(path: Path) -> None:
    """A fresh deployment key for this run (a key left by an earlier run in the same directory is replaced:
    resets signed for that run must not work in this one)."""
    from services.common.auth import create_key

    path.unlink(missing_ok=True)
    create_key(path)


def run(args: argparse.Namespace, on_started=None) -> tuple[int, dict]:
    """Run the stack; return (exit code, summary). `on_started(stack, watch)` is a test hook."""
    spec, gains = check_args(args)
    stack = load_stack(args.stack)
    if getattr(args, "can", None) is not None:
        probe_can(args.can)  # a bus that cannot be opened ends the run here, naming it
    out = run_dir(args, spec)
    new_key(out / AUTH_KEY_FILE)
    t_wall0 = time.monotonic()
    watch = BusWatch(args.robot, auth_key=load_key(out / AUTH_KEY_FILE))
    if spec.kind == "world":
        watch.goal = (*spec.source.goal, spec.source.goal_tolerance)
    services = build(stack, run_values(args, spec, out))
    check_can_launches([s.name for s in services], getattr(args, "can", None))
    security = credentials(args, services, out)
    codes, failures = supervise(args, services, watch, out, on_started, security)
    summary = summarize(args, spec, gains, watch, time.monotonic() - t_wall0, codes, failures, out)
    summary["security"] = security_summary(security)
    if getattr(args, "can", None) is not None:
        summary["can"] = args.can
        summary["load_kg"] = None  # no simulator: the load is the user's, not known to the run
        summary["safety"]["collisions"]["mode"] = "none"
    if any(s.name == "recorder" for s in services):
        summary["recording"] = recording_summary(out, args.robot)
        summary["failures"] += recording_gaps(summary["recording"], summary["messages"])
    code = exit_code(summary)
    summary["exit_code"] = code
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return code, summary


def credentials(args: argparse.Namespace, services, out: Path):
    """Fresh credentials for this run's router and every process of it in `<out>/zenoh/` (0700; each file
    0600), or None with --insecure (then the old ones are removed: they would describe another run)."""
    import shutil

    from services.runtime.security import prepare, principals_for

    shutil.rmtree(out / CREDENTIALS_DIR, ignore_errors=True)
    if args.insecure:
        print("INSECURE: --insecure: no zenoh credentials and no access control on this run's router", file=sys.stderr)
        return None
    try:
        return prepare(out / CREDENTIALS_DIR, principals_for(s.name for s in services), args.security, args.robot)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (a service the registry does not know has no principal: run it --insecure)") \
            from None


def security_summary(security) -> dict:
    """What the summary says of the run's security."""
    if security is None:
        return {"mode": "insecure", "principals": [], "credentials": None}
    return {"mode": security.mode, "principals": sorted(security.files), "credentials": str(security.directory)}


def recording_gaps(recording: dict, seen: dict[str, int]) -> list[str]:
    """Failures of a recording that lacks messages the supervisor saw on the bus (per key: recorded, seen): a
    recorder that froze or was cut off for a while misses them, yet answers at the end and exits 0. It
    subscribes before anything speaks and stops last, so a complete recording holds at least what was seen."""
    rec = recording.get("messages", {})
    short = {k: (rec.get(k, 0), n) for k, n in seen.items() if rec.get(k, 0) < n}
    if not short or recording.get("mcap") is None:
        return [] if not short else ["the recorder wrote no recording"]
    worst = ", ".join(f"{k} {r} of {n}" for k, (r, n) in sorted(short.items(), key=lambda kv: kv[1][0] - kv[1][1])[:3])
    return [f"the recording lacks messages the bus carried on {len(short)} key(s) (recorded of seen: {worst}): the "
            "recorder missed them (frozen or cut off from the router)"]


def exit_code(summary: dict) -> int:
    """1 if anything failed (the summary's failures, which include what `observed` lacks), else 3 if an e-stop
    was engaged during the run, else 0: a run stopped by its safety chain is not a clean run."""
    if summary["failures"]:
        return EXIT_FAILED
    return EXIT_ESTOP if summary.get("stopped_by") else EXIT_OK


def main(argv: list[str]) -> int:
    """`cushion run`: run, print the summary (text or --json), return the exit code."""
    args = parser().parse_args(argv)
    code, summary = run(args)
    print(json.dumps(summary, indent=2, sort_keys=True) if args.json else format_summary(summary))
    if not args.json:
        print(f"  summary written to {summary['run_dir']}/summary.json")
    return code


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
