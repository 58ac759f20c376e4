"""`cushion run`: the distributed stack end to end, every service in its own process.

An embedded router (or `--connect` to an existing one), then the
controller, the reference source and the plant twin, each a separate OS
process; a supervisor session watches the bus (it counts every message on
every key and keeps the states and references), waits for the twin to
finish the scenario, collects every service's diagnostics, stops everything
with SIGTERM and writes `runs/<name>/summary.json`.

Exit codes: 0 the run completed; 1 the run failed (a service died, a wait
ran out, a fault was reported); 2 bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from schemas import (
    EStop,
    Gains,
    Load,
    PlantState,
    Reference,
    SafetyStatus,
    SchemaError,
    ServiceStatus,
    StateEstimate,
    codec,
    relative,
    type_for,
)
from services.common.limits import A_SAFE, MARKER_HEIGHT, REST_SPEED
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.config import _Parser
from services.runtime.errors import ConfigError, RunError
from services.runtime.launch import Stack

A_DEFAULT = A_SAFE
CAMERA_MARKER_HEIGHT = MARKER_HEIGHT  # m, the marker on top of the robot
CAMERA_MIN_MARKER_PX = 20  # px: the 4x4 ArUco marker's 6 cells need ~3 px each
CAMERA_VIEW_MARGIN_PX = 10  # px: most of the marker's black square (27 px wide at 3 m) inside the image
DEFAULT_CALIBRATION = Path(__file__).resolve().parents[1] / "deploy" / "camera" / "roof_camera.toml"


@dataclass
class BusWatch:
    """Everything the supervisor saw on the bus: counts per key, states, references, diagnostics."""

    robot: str
    counts: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)
    states: dict[int, PlantState] = field(default_factory=dict)
    estimates: dict[int, StateEstimate] = field(default_factory=dict)
    refs: dict[int, Reference] = field(default_factory=dict)
    diags: dict[str, ServiceStatus] = field(default_factory=dict)
    gains: list[tuple[int, Gains]] = field(default_factory=list)
    safety: SafetyStatus | None = None
    estops: list[EStop] = field(default_factory=list)
    last_state_ns: int = -1
    lock: threading.Lock = field(default_factory=threading.Lock)
    cond: threading.Condition = field(default_factory=threading.Condition)
    goal: tuple[float, float, float] | None = None  # world runs: (x, y, tolerance) to detect arrival
    arrived: threading.Event = field(default_factory=threading.Event)
    _ref_mode: str = "hold"

    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        rel = relative(self.robot, str(sample.key_expr))
        with self.lock:
            self.counts[rel] = self.counts.get(rel, 0) + 1
        try:
            tp = type_for(rel)
            msg = codec.decode(tp, sample.payload.to_bytes())
        except (SchemaError, ValueError):
            with self.lock:
                self.bad[rel] = self.bad.get(rel, 0) + 1
            return
        if isinstance(msg, PlantState):
            self.states[msg.stamp_ns] = msg  # a re-sent state has the same stamp: keep one
            if self.goal is not None and self._ref_mode == "arrived":
                gx, gy, tol = self.goal
                if (math.hypot(msg.X[0] - gx, msg.X[1] - gy) <= tol
                        and math.hypot(msg.Xdot[0], msg.Xdot[1]) < REST_SPEED):
                    self.arrived.set()
            with self.cond:
                self.last_state_ns = max(self.last_state_ns, msg.stamp_ns)
                self.cond.notify_all()
        elif isinstance(msg, StateEstimate):
            self.estimates[msg.stamp_ns] = msg
        elif isinstance(msg, Reference):
            self.refs[msg.stamp_ns] = msg
            self._ref_mode = msg.mode
        elif isinstance(msg, SafetyStatus):
            self.safety = msg
        elif isinstance(msg, EStop):
            with self.lock:
                self.estops.append(msg)
        elif isinstance(msg, Gains):
            with self.lock:
                self.gains.append((len(self.gains), msg))
        elif isinstance(msg, ServiceStatus):
            with self.cond:
                self.diags[msg.service] = msg
                self.cond.notify_all()

    def wait_diag(self, service: str, timeout: float) -> bool:
        """Wait for a final ("done" or "fault") status of `service`."""
        with self.cond:
            return self.cond.wait_for(
                lambda: service in self.diags and self.diags[service].state in ("done", "fault"), timeout)

    def wait_state(self, stamp_ns: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.last_state_ns >= stamp_ns, timeout)


def metrics_from(watch: BusWatch, a: float, scenario=None) -> tuple[dict, dict | None]:
    """Tracking (and, for a world, navigation) metrics from the recorded states and references.

    Order-independent: each state is paired with the newest reference stamped at or before
    it, as the controller paired them. A world run is cut at the first arrival, so how long
    the twin ran on before the supervisor stopped it does not change the result.
    """
    from services.common.reference import RefSample, reference_at
    from services.sim.metrics import RunMetrics, WorldMetrics

    m = RunMetrics(a)
    w = WorldMetrics(scenario.goal, scenario.goal_tolerance, REST_SPEED) if scenario is not None else None
    ref_stamps = sorted(watch.refs)
    t0 = min(watch.states) if watch.states else 0  # wall-clock stamps are epoch ns
    j, r = 0, None
    for t in sorted(watch.states):
        s = watch.states[t]
        while j < len(ref_stamps) and ref_stamps[j] <= t:
            r = watch.refs[ref_stamps[j]]
            if w is not None:
                w.add_reference(r.Xd_dot[2], r.mode)
            j += 1
        Xd = None
        if r is not None:
            Xd, _, _ = reference_at(RefSample(r.stamp_ns, np.array(r.Xd), np.array(r.Xd_dot),
                                              np.array(r.Xd_ddot), r.next_ns, r.mode), t)
        m.add((t - t0) / 1e9, np.array(s.X), np.array(s.Xdot), Xd, saturated=s.saturated, cmd_stale=s.cmd_stale,
              u=np.array(s.u_applied))
        if w is not None and w.add_state((t - t0) / 1e9, s.X, s.Xdot, s.clearance, s.collision):
            break
    return m.result(), (w.result() if w is not None else None)


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cushion run", description="Run a scenario on the distributed stack (every service a process).")
    p.add_argument("--scenario", default="eq28",
                   help="eq28 | eq13-step (fixed paths of the paper), a world (paper-sim, paper-experiment, corridor, "
                        "doorway, clutter) or a scenario file")
    p.add_argument("--planner", default="fuzzy", choices=["fuzzy", "apf"], help="planner for world scenarios")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim", help="sim: lockstep, repeatable (default)")
    p.add_argument("--load-kg", type=float,
                   help="true user load m in kg (default: 60, or the world scenario's); the controller assumes 60")
    p.add_argument("--gains", default="lmi",
                   help="lmi (default: the gain manager's certified gains) | paper-safe | paper-unconstrained")
    p.add_argument("--load-change", metavar="T:KG",
                   help="at run time T (s) the true load becomes KG; control/load reports it to the gain manager")
    p.add_argument("--out", help="run directory (default runs/<scenario>-<gains>-<load>kg-<clock>)")
    p.add_argument("--connect", help="use this router endpoint instead of starting an embedded one")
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


def camera_area(spec) -> tuple[np.ndarray, tuple[float, float, float, float], str]:
    """Where the scenario may take the robot: outline points (N, 2) (m), their box (x0, y0, x1, y1) and a
    description. A world: the room, every pose 0.1 m clear of the walls (closer is a collision, which stops
    the run anyway); a fixed path: its points."""
    if spec.kind == "world":
        w, h, r = spec.source.room[0], spec.source.room[1], spec.source.robot_radius + 0.1
        from services.vision.camera import rect_outline

        return rect_outline(r, r, w - r, h - r), (r, r, w - r, h - r), f"room {w:g} × {h:g} m"
    ts = np.linspace(0.0, spec.source.duration, 401)
    pts = np.array([spec.source.sample(t)[0][:2] for t in ts])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return pts, (lo[0], lo[1], hi[0], hi[1]), f"path (x {lo[0]:.1f}–{hi[0]:.1f} m, y {lo[1]:.1f}–{hi[1]:.1f} m)"


def fit_camera(args, spec):
    """`--camera-fit`: the twin's lens mounted over the scenario's area as low as it sees all of it, and a marker
    that spans 27 px under it; refused when the marker would be too small to read."""
    from services.vision.camera import CameraError, camera_for_room, marker_size_for

    _, (x0, y0, x1, y1), what = camera_area(spec)
    pad = 0.0 if spec.kind == "world" else 0.45  # a path: its points are poses, keep the robot's top in view
    try:
        if spec.kind == "world":
            cam = camera_for_room(spec.source.room[0], spec.source.room[1], x0, CAMERA_MARKER_HEIGHT)
        else:
            cam = camera_for_room(x1 - x0 + 2 * pad, y1 - y0 + 2 * pad, pad, CAMERA_MARKER_HEIGHT,
                                  origin=(x0 - pad, y0 - pad))
    except CameraError as exc:
        raise ConfigError(f"--camera-fit: {exc}") from None
    size = marker_size_for(cam, CAMERA_MARKER_HEIGHT)
    px = size * cam.fx / (cam.mount_height - CAMERA_MARKER_HEIGHT)
    if px < CAMERA_MIN_MARKER_PX:
        raise ConfigError(f"--camera-fit: a camera that sees the whole {what} of scenario {args.scenario} hangs "
                          f"{cam.mount_height:.1f} m up, where a {size:g} m marker is {px:.0f} px wide (the localiser "
                          f"needs ≥ {CAMERA_MIN_MARKER_PX} px)")
    return cam, size


def check_camera_view(args, spec) -> None:
    """Camera feedback needs the robot's marker in view wherever the scenario may take it (`camera_area`),
    inside the image with a margin. Otherwise the run would lose the camera mid-way: refuse it before
    anything starts."""
    from services.vision.calibration import load_calibration
    from services.vision.camera import CameraModel, in_view

    if args.camera_fit:
        cam, args.marker_size = fit_camera(args, spec)
        args.fitted_camera = cam
    else:
        try:
            cam = load_calibration(args.calibration) if args.calibration else CameraModel()
        except ValueError as exc:
            raise ConfigError(f"--calibration: {exc}") from None
    pts, _, what = camera_area(spec)
    if not in_view(cam, pts, CAMERA_MARKER_HEIGHT, CAMERA_VIEW_MARGIN_PX).all():
        raise ConfigError(f"--feedback camera: the roof camera ({cam.calibration_id}) does not see the whole "
                          f"{what} of scenario {args.scenario}; use a scenario inside its view (eq28-room, clutter), "
                          "--camera-fit, or --calibration for a camera that covers it")


def check_args(args: argparse.Namespace):
    """Validate arguments before anything starts (ConfigError = one line, exit 2)."""
    from services.common.gains import GAIN_PRESETS
    from twin.catalog import UnknownScenario, resolve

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
    if args.duration is not None and not (0 < args.duration <= 3600):
        raise ConfigError(f"--duration must be in (0, 3600] s, got {args.duration:g}")
    try:
        spec = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    if args.feedback == "camera":
        check_camera_view(args, spec)
    return spec, GAIN_PRESETS.get(args.gains)


def services_for(args, spec, out: Path) -> list[tuple[str, list[str]]]:
    """The services of a run (besides the twin), with their arguments, for the scenario's kind.

    The recorder comes first, so the twin (started last, once every token is up) cannot
    publish anything it misses.
    """
    common = ["--scenario", args.scenario, "--clock", args.clock]
    rec = ["--mcap", str(out / "run.mcap"), "--rrd", str(out / "run.rrd"), "--scenario", args.scenario,
           "--recording-id", out.name, "--meta", f"gains={args.gains}", "--meta", f"load_kg={args.load_kg:g}",
           "--meta", f"clock={args.clock}"]
    if args.view:
        rec.append("--view")
    recorder = [("recorder", rec)] if args.record else []
    camera = args.feedback == "camera"
    critical = ("twin,controller" + ("" if spec.kind == "path" else ",planner,ultrasonics")
                + (",estimator" if camera else ""))
    monitor = [("monitor", ["--mode", args.monitor, "--clock", args.clock, "--critical", critical,
                            "--feedback", args.feedback])]
    ctl = ("controller", ["--gains", args.gains, "--clock", args.clock]
           + (["--state-key", "state/estimate"] if camera else []))
    lmi = [("gains", [])] if args.gains == "lmi" else []
    sensing: list[tuple[str, list[str]]] = []
    if camera:
        marker = ["--marker-size", f"{args.marker_size:g}"] if args.marker_size else []
        cam = (["--scenario", args.scenario, "--clock", args.clock] + marker
               + (["--camera", args.calibration] if args.calibration else []))
        if args.occlude_at is not None:
            cam += ["--occlude-from", str(args.occlude_at[0]), "--occlude-for", str(args.occlude_at[1])]
        loc = ["--clock", args.clock] + marker + (["--calibration", args.calibration] if args.calibration else [])
        est = (["--clock", args.clock] + ([] if args.odometry else ["--no-odometry"])
               + (["--estimate-load"] if estimate_load(args) else ["--no-estimate-load"]))
        sensing = [("camera", cam), ("localiser", loc), ("estimator", est)]
    if spec.kind == "path":
        return [*recorder, *monitor, *lmi, ctl, ("reference", common), *sensing]
    planner = ([*common, "--planner", args.planner] + (["--gains-wait", "60"] if lmi else [])
               + (["--state-key", "state/estimate"] if camera else []))
    return [*recorder, *monitor, *lmi, ctl, ("ultrasonics", common), ("planner", planner), *sensing]


def run(args: argparse.Namespace, on_started=None) -> tuple[int, dict]:
    """Run the stack; return (exit code, summary). `on_started(stack, watch)` is a test hook."""
    spec, gains = check_args(args)
    if args.load_kg is None:
        args.load_kg = spec.source.load_kg if spec.kind == "world" else 60.0
    label = f"{args.scenario}-{args.planner}" if spec.kind == "world" else args.scenario
    if args.feedback == "camera":
        label += "-camera"
    out = Path(args.out or f"runs/{Path(label).stem}-{args.gains}-{args.load_kg:g}kg-{args.clock}")
    out.mkdir(parents=True, exist_ok=True)
    if args.fitted_camera is not None:
        from services.vision.calibration import save_calibration

        args.calibration = str(out / "camera.toml")
        save_calibration(args.fitted_camera, args.calibration,
                         meta={"source": f"cushion run --camera-fit for {args.scenario}",
                               "marker_size_m": args.marker_size})
    t_wall0 = time.monotonic()
    failures: list[str] = []
    watch = BusWatch(args.robot)
    if spec.kind == "world":
        watch.goal = (*spec.source.goal, spec.source.goal_tolerance)
    services = services_for(args, spec, out)
    with Stack(out / "logs", robot=args.robot, endpoint=args.connect) as stack:
        if args.connect is None:
            stack.start_router()
        with Node("run", args.robot, build_config(connect=[stack.endpoint])) as sup:
            sup.session.declare_subscriber(sup.keys.all, watch.on_sample)
            for name, svc_args in services:
                stack.start(name, svc_args)
                if name == "recorder":  # it must be listening before anything else speaks
                    missing = wait_alive(sup, ["recorder"], 60.0)
                    if missing:
                        raise RunError(f"recorder did not start: {stack.procs['recorder'].tail(3)}")
            twin_args = ["--scenario", args.scenario, "--clock", args.clock, "--load-kg", str(args.load_kg),
                         "--wait-for", ",".join(n for n, _ in services)]
            if args.duration is not None:
                twin_args += ["--duration", str(args.duration)]
            if args.load_change is not None:
                twin_args += ["--load-at", args.load_change]
                threading.Thread(target=report_load, args=(sup, watch, *args.load_change_at), daemon=True).start()
            stack.start("twin", twin_args)
            if on_started is not None:
                on_started(stack, watch)
            code = wait_twin(stack, watch, args.timeout)
            if code is None:
                failures.append(f"twin did not finish within {args.timeout} s")
            elif code != 0:
                failures.append(f"twin exited with code {code}: {stack.procs['twin'].tail(3)}")
            for svc, proc in stack.procs.items():
                if svc != "twin" and not proc.alive():
                    failures.append(f"{svc} died (exit {proc.popen.returncode}): {proc.tail(3)}")
            for svc, _ in services:
                if stack.procs[svc].alive():
                    for st in sup.get(f"diag/{svc}", ServiceStatus, timeout=2.0):
                        watch.diags[svc] = st
            watch.wait_diag("twin", timeout=2.0)  # the twin's last word, published as it finished
        codes = stack.stop_all()
    if args.record and codes.get("recorder") not in (0, None):
        failures.append(f"recorder exited with code {codes['recorder']} (lost messages?): "
                        f"{stack.procs['recorder'].tail(3)}")
    wall = time.monotonic() - t_wall0
    summary = summarize(args, spec, gains, watch, wall, codes, failures, out)
    if args.record:
        summary["recording"] = recording_summary(out, args.robot)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return (1 if failures else 0), summary


def recording_summary(out: Path, robot: str) -> dict:
    """Per-channel counts of the run's MCAP file (read back after the recorder finished it)."""
    from services.recorder.mcap_writer import is_finished, mcap_counts

    mcap = out / "run.mcap"
    if not mcap.exists():
        return {"mcap": None, "rrd": None, "messages": {}}
    counts = {relative(robot, k) if k.startswith(f"cushion/{robot}/") else k: v
              for k, v in sorted(mcap_counts(mcap).items())}
    return {"mcap": str(mcap), "finished": is_finished(mcap), "rrd": str(out / "run.rrd") if (out / "run.rrd").exists()
            else None, "messages": counts}


def report_load(sup: Node, watch: BusWatch, t_s: float, kg: float) -> None:
    """Publish control/load when the run's clock reaches t_s (the user's report of the new load)."""
    if watch.wait_state(round(t_s * 1e9), timeout=3600):
        sup.latch("control/load", Load(stamp_ns=watch.last_state_ns, m=kg))


def wait_twin(stack: Stack, watch: BusWatch, timeout: float) -> int | None:
    """Wait for the twin to finish the scenario; a world run ends when the robot has arrived."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        code = stack.wait("twin", 0.05)
        if code is not None:
            return code
        if watch.arrived.is_set():
            return stack.stop("twin")
    return None


def gains_summary(args, preset, watch: BusWatch) -> dict:
    """The gains a run used: the preset, or (lmi) every set the gain manager published, in order."""
    if preset is not None:
        return {"kp": list(preset.kp), "kd": list(preset.kd), "source": args.gains, "note": preset.source,
                "certified_bound": None}
    sets = [g for _, g in sorted(watch.gains)]
    if not sets:
        return {"kp": None, "kd": None, "source": "lmi", "certified_bound": None, "published": []}
    first = sets[0]
    return {"kp": list(first.kp), "kd": list(first.kd), "source": "lmi", "note": first.source,
            "certified_bound": first.certified_bound, "a_plan": first.a_plan, "alpha_plan": first.alpha_plan,
            "published": [{"kp": list(g.kp), "kd": list(g.kd), "source": g.source, "status": g.status,
                           "certified_bound": g.certified_bound} for g in sets]}


def summarize(args, spec, gains, watch: BusWatch, wall_s: float, codes, failures, out_dir: Path) -> dict:
    met, nav = metrics_from(watch, A_DEFAULT, spec.source if spec.kind == "world" else None)
    twin_diag = watch.diags.get("twin")
    rejected = {svc: sum(d.rejected.values()) for svc, d in sorted(watch.diags.items())}
    if spec.kind == "path":
        final_err = None
        if watch.states:
            path_end = spec.source.sample(spec.source.duration)[0]
            final = watch.states[max(watch.states)].X
            final_err = float(math.hypot(final[0] - path_end[0], final[1] - path_end[1]))
        reached = final_err is not None and final_err <= 0.3
        sim_time = met["t_last_s"] or 0.0
    else:
        final_err = nav["final_goal_distance_m"]
        reached = nav["reached_goal"]
        sim_time = nav["arrival_t_s"] if nav["arrival_t_s"] is not None else (met["t_last_s"] or 0.0)
    summary = {
        "scenario": args.scenario,
        "kind": spec.kind,
        "run_dir": str(out_dir),
        "clock": args.clock,
        "feedback": args.feedback,
        "load_kg": args.load_kg,
        "load_change": args.load_change,
        "a": A_DEFAULT,
        "gains": gains_summary(args, gains, watch),
        "reached_goal": bool(reached and not failures),
        "sim_time_s": sim_time,
        "wall_time_s": round(wall_s, 3),
        "max_abs_theta_dot": met["max_abs_theta_dot"],
        "theta_dot_violations": met["theta_dot_violations"],
        "rmse": met["rmse"],
        "final_error_m": final_err,
        "saturated_steps": met["saturated_steps"],
        "max_abs_wheel_force": met["max_abs_wheel_force"],
        "cmd_stale": {
            "stale_steps": met.get("stale_steps", 0),
            "first_stale_t_s": met.get("first_stale_t_s"),
            "lockstep_timeouts": int(twin_diag.extra.get("lockstep_timeouts", 0)) if twin_diag else None,
            "events": list(twin_diag.events) if twin_diag else [],
        },
        "messages": dict(sorted(watch.counts.items())),
        "rejected_messages": sum(rejected.values()) + sum(watch.bad.values()),
        "rejected_by_service": rejected,
        "events": {svc: list(d.events) for svc, d in sorted(watch.diags.items()) if d.events},
        "exit_codes": codes,
        "failures": failures,
    }
    st = watch.safety
    summary["safety"] = {
        "monitor": args.monitor,
        "estop_engaged": any(e.engaged for e in watch.estops),
        "estops": [{"engaged": e.engaged, "source": e.source, "reason": e.reason, "stamp_s": e.stamp_ns / 1e9}
                   for e in watch.estops],
        "monitor_peak": st.peak if st else None,
        "monitor_violations": st.violations if st else None,
    }
    if nav is not None:
        summary["planner"] = args.planner
        summary["navigation"] = nav
    if args.feedback == "camera":
        summary["estimator"] = estimator_summary(watch, args)
        extra = watch.diags["camera"].extra if "camera" in watch.diags else {}
        summary["camera"] = {k: int(extra[k]) if k in extra else None
                             for k in ("frames", "dropped_frames", "occluded_frames")}
    return summary


def estimate_load(args) -> bool:
    """Whether the estimator learns the load: as asked, else exactly when it has no encoders. Without them the
    velocity the controller sees is predicted through the model's mass, and an empty cushion against the
    assumed 60 kg made the loop unstable (eq28-room: |θ̇| 0.53 within 2 s). With them the velocity is
    measured, and the learned load is biased by the feedback (eq28-room at 60 kg: 0-20 kg found)."""
    return (not args.odometry) if args.estimate_load is None else bool(args.estimate_load)


def estimator_summary(watch: BusWatch, args) -> dict:
    """How well the estimate (what the controller saw) matched the twin's true state, per stamp."""
    from services.common.reference import wrap_angle

    common = sorted(set(watch.states) & set(watch.estimates))
    out: dict = {"estimates": len(watch.estimates), "paired": len(common), "occlude": args.occlude,
                 "odometry": args.odometry, "load_estimated": estimate_load(args)}
    d = watch.diags.get("estimator")
    if d is not None:
        out.update({k: d.extra.get(k) for k in ("poses_fused", "poses_rejected", "frames_lost", "degraded_episodes",
                                               "degraded_ticks", "pose_age_max_s", "frame_waits_timed_out",
                                               "load_kg", "load_std_kg")})
    if common:
        X = np.array([watch.states[t].X for t in common])
        Xe = np.array([watch.estimates[t].X for t in common])
        V = np.array([watch.states[t].Xdot for t in common])
        Ve = np.array([watch.estimates[t].Xdot for t in common])
        e = Xe - X
        e[:, 2] = wrap_angle(e[:, 2])
        pos = np.hypot(e[:, 0], e[:, 1])
        out.update({
            "rmse_position_m": float(np.sqrt(np.mean(pos**2))),
            "max_position_error_m": float(pos.max()),
            "rmse_theta_rad": float(np.sqrt(np.mean(e[:, 2] ** 2))),
            "max_theta_error_rad": float(np.abs(e[:, 2]).max()),
            "rmse_theta_dot": float(np.sqrt(np.mean((Ve[:, 2] - V[:, 2]) ** 2))),
            "rmse_speed_m_s": float(np.sqrt(np.mean(np.sum((Ve[:, :2] - V[:, :2]) ** 2, axis=1)))),
            "degraded_estimates": int(sum(watch.estimates[t].degraded for t in common)),
        })
    return out


def _f(v, fmt: str = ".4f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _v(values) -> str:
    return ", ".join(f"{v:.4g}" for v in values or ())


def format_summary(s: dict) -> str:
    g = s["gains"]
    planner = f"  planner {s['planner']}" if "planner" in s else ""
    change = f" -> {s['load_change']}" if s.get("load_change") else ""
    lines = [
        f"scenario {s['scenario']}{planner}  clock {s['clock']}  true load {s['load_kg']:g} kg{change}  "
        f"gains {g['source']}",
        f"  Kp = diag({_v(g['kp'])})  Kd = diag({_v(g['kd'])})"
        + (f"  (certified |θ̇| ≤ {g['certified_bound']:.4f} rad/s)" if g.get("certified_bound") else ""),
        f"  reached goal      {'yes' if s['reached_goal'] else 'NO'}  (final error {_f(s['final_error_m'], '.3f')} m)",
        f"  sim time          {s['sim_time_s']:.2f} s in {s['wall_time_s']:.2f} s wall",
        f"  max |θ̇|           {s['max_abs_theta_dot']:.4f} rad/s  (a = {s['a']:.4f}; "
        f"{s['theta_dot_violations']} samples over a)",
        f"  RMSE              x {_f(s['rmse']['x'])} m  y {_f(s['rmse']['y'])} m  θ {_f(s['rmse']['theta'])} rad",
        f"  saturated steps   {s['saturated_steps']}  (peak wheel force {s['max_abs_wheel_force']:.1f} N)",
        f"  command stale     {s['cmd_stale']['stale_steps']} steps"
        + (f" (first at t = {s['cmd_stale']['first_stale_t_s']:.3f} s)" if s["cmd_stale"]["stale_steps"] else ""),
        f"  rejected messages {s['rejected_messages']}",
        "  messages          " + ", ".join(f"{k} {v}" for k, v in s["messages"].items()),
    ]
    nav = s.get("navigation")
    if nav:
        lines[3:3] = [
            f"  navigation        path {nav['path_length_m']:.2f} m, {nav['collisions']} collisions, "
            f"min clearance {_f(nav['min_clearance_m'], '.3f')} m, max |θ̇_d| {nav['max_abs_theta_d_dot']:.4f} rad/s",
        ]
    saf = s.get("safety")
    if saf:
        first = next((e for e in saf["estops"] if e["engaged"]), None)
        lines.append(f"  safety monitor    {saf['monitor']}: " + (
            f"E-STOP at t = {first['stamp_s']:.3f} s by {first['source']}: {first['reason']}" if first
            else "no e-stop"))
    est = s.get("estimator")
    if est and est.get("paired"):
        lines.append(f"  estimator         |X̂ − X| rms {est['rmse_position_m'] * 1e3:.2f} mm (max "
                     f"{est['max_position_error_m'] * 1e3:.2f}), θ rms {math.degrees(est['rmse_theta_rad']):.3f}° (max "
                     f"{math.degrees(est['max_theta_error_rad']):.3f}°); {_f(est.get('poses_fused'), '.0f')} poses, "
                     f"{_f(est.get('frames_lost'), '.0f')} frames lost, {est['degraded_estimates']} degraded ticks")
    cam = s.get("camera")
    if cam and cam.get("frames") is not None:
        lines.append(f"  camera            {cam['frames']} frames rendered, {cam['dropped_frames']} dropped (late), "
                     f"{cam['occluded_frames']} with the marker hidden")
    rec = s.get("recording")
    if rec and rec.get("mcap"):
        lines.append(f"  recorded          {sum(rec['messages'].values())} messages to {rec['mcap']}"
                     + (f" and {rec['rrd']}" if rec.get("rrd") else ""))
    for f in s["failures"]:
        lines.append(f"  FAILURE: {f}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    code, summary = run(args)
    print(json.dumps(summary, indent=2, sort_keys=True) if args.json else format_summary(summary))
    if not args.json:
        print(f"  summary written to {summary['run_dir']}/summary.json")
    return code


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
    sys.exit(0)
