"""Bus messages -> rerun: entity paths that mirror the key expressions, on the run's clock.

`RerunMapper` is the pure part: it turns one decoded message into `LogCall`s
(entity path, archetypes) and `ScalarRow`s (one row of a time series) and
keeps the little state the views need (latest pose, reference, a, path
segments). `RerunLogger` sends them to a rerun recording (an `.rrd` file, a
spawned viewer, a gRPC URL, or several at once) with a blueprint.

Entities, under R = `/cushion/<robot>` (units: m, rad, rad/s, N):

- R/state/plant/pose: Transform3D (x, y, θ) every `map_period_s` (PoseRow, batched), with static
  children `footprint` (circle, r = 0.35 m) and `heading` (arrow);
- R/state/plant/path/<k>: LineStrips2D, the driven path, every `path_period_s`;
- R/state/plant/theta_dot: Scalars [θ̇, +a, −a] (rad/s), every state;
- R/state/plant/error: Scalars [e_x, e_y, e_θ] = X − X_d (m, m, rad; θ wrapped)
  against the latest reference, extrapolated to the state's stamp;
- R/state/plant/events: TextLog (|θ̇| crossing a, the plant's e-stop flag);
- R/sim/truth/events: TextLog (collisions: only a simulator knows them, `sim/truth`);
- R/plan/reference/point (PointRow, batched; radius and colour static), R/plan/reference/path/<k>: Points2D,
  LineStrips2D;
- R/plan/goal: Points2D (radius = tolerance);
- R/sense/ranges: LineStrips2D, the three rays at +45°, 0°, −45° of the heading,
  from the footprint's surface out to the measured distance (latest pose);
  R/sense/ranges/d: Scalars [d_left, d_front, d_right] (m);
- R/sense/pose: Points2D (camera pose); R/sense/camera: EncodedImage every `camera_period_s`;
- R/cmd/wheels: Scalars [f1, f2, f3] (N); R/cmd/wheels/events: controller mode changes;
- R/safety/status, R/safety/estop, R/control/gains, R/control/load, R/diag/<svc>:
  TextLog (new violations, e-stop changes, gains, load, service events);
- R/world/...: static room walls, boxes, circles, start, goal (world scenario)
  or the planned path (fixed path scenario).

Paths are logged in segments: only the open segment (≤ `segment_points`
points) is re-logged, so a call's cost stays bounded and scrubbing the
timeline still shows the path driven so far.

Time: a sim stamp (ns from 0) goes on the duration timeline `run_time`; a
wall stamp (Unix ns) on the timestamp timeline `wall_time` and, relative to
the first stamp seen, on `run_time` too, so the blueprint works for both.
Diagnostics carry stamp 0 and are logged at the latest time seen.

Cost (measured here with rerun-sdk 0.41 and a file sink): `log(Scalars)` ≈ 30 µs,
a Transform3D ≈ 40 µs, a 50-point strip ≈ 70 µs, `send_columns` ≈ 1.7 µs per
row. So the time series, the pose and the reference point are batched (`batch_rows` rows per
`send_columns`, and at least every `batch_wall_s` of wall time for a live viewer), and the
map is decimated on the run's clock.

Rerun's 2D views draw y downwards and ignore view coordinates
(rerun-io/rerun#1387). The floor frame has y up, so a static transform on R
(mat3x3 = diag(1, −1, 1)) mirrors the map for display; logged values stay in
floor coordinates.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from schemas import (
    CameraFrame,
    EStop,
    Gains,
    Goal,
    Load,
    Message,
    PlantState,
    Pose2D,
    Ranges,
    Reference,
    SafetyStatus,
    ServiceStatus,
    SimTruth,
    WheelForces,
)
from services.common.limits import A_SAFE
from services.common.reference import wrap_angle

from .mcap_writer import split_key

"""Safe angular velocity a (rad/s) until a Gains or SafetyStatus message says otherwise."""
FOOTPRINT_RADIUS = 0.35  # m (twin.world.DEFAULT_ROBOT_RADIUS)
RANGER_ANGLES = (math.pi / 4, 0.0, -math.pi / 4)  # rad from the heading: left, front, right (twin.ultrasonic)
WALL_STAMP_NS = 10**17  # stamps at or above this are Unix ns (1973 on); below, sim ns from 0
RUN_TIMELINE = "run_time"
WALL_TIMELINE = "wall_time"

BLUE, RED, GREEN, GREY, ORANGE, PURPLE = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (127, 127, 127),
                                          (255, 127, 14), (148, 103, 189))


@dataclass
class LogCall:
    """One `rec.log(path, *archetypes, static=static)`."""

    path: str
    archetypes: tuple[Any, ...]
    static: bool = False


@dataclass
class ScalarRow:
    """One row of a time series entity (Scalars); the logger batches rows with `send_columns`."""

    path: str
    values: tuple[float, ...]


@dataclass
class PoseRow:
    """One row of a pose entity (Transform3D: translation (x, y, 0) m, rotation θ rad about z); batched like
    ScalarRow (building and logging a Transform3D per row cost ~40 µs, a row of columns ~2 µs)."""

    path: str
    values: tuple[float, float, float]  # x, y (m), θ (rad)


@dataclass
class PointRow:
    """One row of a one-point entity (Points2D position (x, y) m; its radius and colour are static); batched."""

    path: str
    values: tuple[float, float]


ROW_TYPES = (ScalarRow, PoseRow, PointRow)


@dataclass(frozen=True)
class Stamp:
    """When to log: run-clock ns (from the run's start) and, for wall-clock runs, Unix ns."""

    run_ns: int
    wall_ns: int | None = None


@dataclass
class _Segments:
    """A polyline logged as segments of at most `size` points under `<root>/<k>`."""

    root: str
    size: int
    k: int = 0
    points: list[tuple[float, float]] = field(default_factory=list)

    def add(self, x: float, y: float, color) -> LogCall:
        if len(self.points) >= self.size:  # freeze this segment, start the next at its last point
            self.k += 1
            self.points = self.points[-1:]
        self.points.append((x, y))
        return LogCall(f"{self.root}/{self.k}", (rr.LineStrips2D([self.points], colors=[color], radii=0.01),))


def _due(last: int | None, stamp: int, period: int) -> bool:
    """True when `period` ns have passed since `last` (or time went backwards: a new run)."""
    return last is None or stamp - last >= period or stamp < last


class RerunMapper:
    """Pure mapping from decoded bus messages to rerun log calls (see the module docstring).

    Parameters
    ----------
    robot : robot id (the `<robot>` of the keys and of R).
    scenario : a scenario name or file (twin.catalog), for the static world or planned path.
    map_period_s : run-clock period (s) of the pose and sense-pose logging (25 ms: every 5th state at 200 Hz).
    path_period_s : run-clock period (s) of a new point on the driven and planned paths.
    camera_period_s : run-clock period (s) of the camera images.
    segment_points : points per path segment.
    """

    def __init__(self, robot: str = "r1", scenario: str | None = None, map_period_s: float = 0.025,
                 path_period_s: float = 0.1, camera_period_s: float = 0.5, segment_points: int = 50):
        self.robot = robot
        self.root = f"/cushion/{robot}"
        self.scenario = scenario
        self.map_period_ns = round(map_period_s * 1e9)
        self.path_period_ns = round(path_period_s * 1e9)
        self.camera_period_ns = round(camera_period_s * 1e9)
        self.a = A_SAFE
        self.pose: tuple[float, float, float] | None = None  # latest (x, y, θ): m, m, rad
        self.ref: Reference | None = None
        self._path = _Segments(f"{self.root}/state/plant/path", segment_points)
        self._ref_path = _Segments(f"{self.root}/plan/reference/path", segment_points)
        self._last: dict[str, int] = {}
        self._over_a = False
        self._collision = False
        self._estop_flag = False
        self._ref_mode: str | None = None
        self._cmd_mode: str | None = None
        self._violations = 0
        self._status_estop = False
        self._degraded: tuple[str, ...] = ()
        self._diag_seen: dict[str, tuple[str | None, str | None]] = {}
        self.t0_wall_ns: int | None = None
        self.last_stamp_ns = 0

    # -- time ---------------------------------------------------------------------------
    def stamp(self, stamp_ns: int) -> Stamp:
        """Where a message stamp goes on the timelines; stamp 0 = the latest time seen."""
        if stamp_ns <= 0:
            stamp_ns = self.last_stamp_ns
        elif stamp_ns > self.last_stamp_ns:
            self.last_stamp_ns = stamp_ns
        if stamp_ns >= WALL_STAMP_NS:
            if self.t0_wall_ns is None:
                self.t0_wall_ns = stamp_ns
            return Stamp(stamp_ns - self.t0_wall_ns, stamp_ns)
        return Stamp(stamp_ns)

    def _every(self, what: str, stamp: int, period: int) -> bool:
        if _due(self._last.get(what), stamp, period):
            self._last[what] = stamp
            return True
        return False

    # -- static content --------------------------------------------------------------------
    def static_calls(self) -> list[LogCall]:
        """Display transform, footprint geometry, series styles and (with a scenario) the world."""
        R, r = self.root, FOOTPRINT_RADIUS
        calls = [
            LogCall(R, (rr.Transform3D(mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]),), True),
            LogCall(f"{R}/state/plant/pose/footprint",
                    (rr.Ellipses2D(centers=[(0.0, 0.0)], half_sizes=[(r, r)], colors=[BLUE]),), True),
            LogCall(f"{R}/state/plant/pose/heading",
                    (rr.Arrows2D(origins=[(0.0, 0.0)], vectors=[(r, 0.0)], colors=[BLUE]),), True),
            LogCall(f"{R}/state/plant/theta_dot",
                    (rr.SeriesLines(names=["θ̇ (rad/s)", "+a", "−a"], colors=[BLUE, RED, RED],
                                    widths=[1.5, 1.0, 1.0]),), True),
            LogCall(f"{R}/state/plant/error",
                    (rr.SeriesLines(names=["e_x (m)", "e_y (m)", "e_θ (rad)"], colors=[BLUE, ORANGE, GREEN]),), True),
            LogCall(f"{R}/cmd/wheels",
                    (rr.SeriesLines(names=["f1 (N)", "f2 (N)", "f3 (N)"], colors=[BLUE, ORANGE, GREEN]),), True),
            LogCall(f"{R}/sense/ranges/d",
                    (rr.SeriesLines(names=["d_left (m)", "d_front (m)", "d_right (m)"]),), True),
            LogCall(f"{R}/plan/reference/point", (rr.Points2D.from_fields(radii=[0.04], colors=[ORANGE]),), True),
        ]
        if self.scenario:
            calls += self._world_calls(self.scenario)
        return calls

    def _world_calls(self, name: str) -> list[LogCall]:
        from twin.catalog import resolve

        R = self.root
        spec = resolve(name)
        if spec.kind != "world":  # a fixed path of the paper: draw the planned path
            path = spec.source
            ts = np.linspace(0.0, float(path.duration), 400)
            pts = [(float(X[0]), float(X[1])) for X in (path.sample(float(t))[0] for t in ts)]
            return [LogCall(f"{R}/world/planned", (rr.LineStrips2D([pts], colors=[GREY], radii=0.01),), True)]
        s = spec.source
        w, h = s.room
        calls = [LogCall(f"{R}/world/room", (rr.LineStrips2D([[(0, 0), (w, 0), (w, h), (0, h), (0, 0)]],
                                                             colors=[GREY], radii=0.02),), True)]
        boxes = [o for o in s.obstacles if hasattr(o, "size")]
        circles = [o for o in s.obstacles if hasattr(o, "radius")]
        if boxes:
            calls.append(LogCall(f"{R}/world/boxes", (rr.Boxes2D(
                centers=[b.center for b in boxes], half_sizes=[(b.size[0] / 2, b.size[1] / 2) for b in boxes],
                colors=[GREY]),), True))
        if circles:
            calls.append(LogCall(f"{R}/world/circles", (rr.Ellipses2D(
                centers=[c.center for c in circles], half_sizes=[(c.radius, c.radius) for c in circles],
                colors=[GREY]),), True))
        calls.append(LogCall(f"{R}/world/start", (rr.Points2D([s.start[:2]], radii=0.05, colors=[GREEN],
                                                              labels=["start"]),), True))
        calls.append(LogCall(f"{R}/world/goal", (rr.Points2D([s.goal], radii=s.goal_tolerance, colors=[GREEN],
                                                             labels=["goal"]),), True))
        return calls

    # -- per message -------------------------------------------------------------------------
    def map(self, key: str, msg: Message) -> tuple[Stamp, list[LogCall | ScalarRow]]:
        """(when, what) for one message on `key` (a full key expression)."""
        parts = split_key(key)
        rel = parts[1] if parts else key
        when = self.stamp(msg.stamp_ns)
        handler = _HANDLERS.get(type(msg))
        return when, (handler(self, rel, msg) if handler is not None else [])

    def _text(self, rel: str, text: str, level: str = "INFO") -> LogCall:
        return LogCall(f"{self.root}/{rel}", (rr.TextLog(text, level=level),))

    def reference_at(self, t_ns: int) -> tuple[float, float, float] | None:
        """X_d at t_ns from the latest reference, by 2nd-order extrapolation from its stamp.

        The same formula as services.common.reference.reference_at (Xd + Ẋd Δt + ½ Ẍd Δt²),
        in plain floats: numpy costs more than the arithmetic on 3-vectors.
        """
        r = self.ref
        if r is None:
            return None
        dt = (t_ns - r.stamp_ns) / 1e9
        h = 0.5 * dt * dt
        return tuple(p + v * dt + a * h for p, v, a in zip(r.Xd, r.Xd_dot, r.Xd_ddot, strict=True))

    def _state(self, rel: str, s: PlantState) -> list[LogCall | ScalarRow | PoseRow]:
        R = f"{self.root}/{rel}"
        x, y, th = s.X
        wdot = s.Xdot[2]
        self.pose = (x, y, th)
        out: list[LogCall | ScalarRow | PoseRow] = [ScalarRow(f"{R}/theta_dot", (wdot, self.a, -self.a))]
        Xd = self.reference_at(s.stamp_ns)
        if Xd is not None:
            out.append(ScalarRow(f"{R}/error", (x - Xd[0], y - Xd[1], wrap_angle(th - Xd[2]))))
        if self._every("pose", s.stamp_ns, self.map_period_ns):
            out.append(PoseRow(f"{R}/pose", (x, y, th)))
        if self._every("path", s.stamp_ns, self.path_period_ns):
            out.append(self._path.add(x, y, BLUE))
        t = s.stamp_ns / 1e9
        over = abs(wdot) > self.a
        if over and not self._over_a:
            out.append(self._text(f"{rel}/events", f"|θ̇| = {abs(wdot):.3f} rad/s > a = {self.a:.3f} rad/s "
                                  f"at t = {t:.3f} s", "WARN"))
        elif self._over_a and not over:
            out.append(self._text(f"{rel}/events", f"|θ̇| back under a at t = {t:.3f} s"))
        self._over_a = over
        if s.estop != self._estop_flag:
            out.append(self._text(f"{rel}/events", f"plant e-stop {'engaged' if s.estop else 'released'} "
                                  f"at t = {t:.3f} s", "WARN" if s.estop else "INFO"))
        self._estop_flag = s.estop
        return out

    def _truth(self, rel: str, s: SimTruth) -> list[LogCall | ScalarRow]:
        out = []
        if s.collision and not self._collision:
            out.append(self._text(f"{rel}/events", f"collision at t = {s.stamp_ns / 1e9:.3f} s (clearance "
                                  f"{s.clearance} m)", "ERROR"))
        self._collision = s.collision
        return out

    def _reference(self, rel: str, r: Reference) -> list[LogCall | PointRow]:
        self.ref = r
        R = f"{self.root}/{rel}"
        out: list[LogCall | PointRow] = [PointRow(f"{R}/point", (r.Xd[0], r.Xd[1]))]
        if self._every("ref_path", r.stamp_ns, self.path_period_ns):
            out.append(self._ref_path.add(r.Xd[0], r.Xd[1], ORANGE))
        if r.mode != self._ref_mode:
            out.append(self._text(f"{rel}/events", f"reference mode {self._ref_mode} -> {r.mode}"))
            self._ref_mode = r.mode
        return out

    def _wheels(self, rel: str, w: WheelForces) -> list[LogCall | ScalarRow]:
        out: list[LogCall | ScalarRow] = [ScalarRow(f"{self.root}/{rel}", (w.f1, w.f2, w.f3))]
        if w.mode != self._cmd_mode:
            level = "INFO" if w.mode in ("track", "idle") else "WARN"
            out.append(self._text(f"{rel}/events", f"controller mode {self._cmd_mode} -> {w.mode}", level))
            self._cmd_mode = w.mode
        return out

    def _ranges(self, rel: str, r: Ranges) -> list[LogCall | ScalarRow]:
        d3 = (r.d_left, r.d_front, r.d_right)
        out: list[LogCall | ScalarRow] = [ScalarRow(f"{self.root}/{rel}/d", d3)]
        if self.pose is not None:
            x, y, th = self.pose
            rays = []
            for phi, d in zip(RANGER_ANGLES, d3, strict=True):
                c, s = math.cos(th + phi), math.sin(th + phi)
                r0, r1 = FOOTPRINT_RADIUS, FOOTPRINT_RADIUS + d
                rays.append([(x + r0 * c, y + r0 * s), (x + r1 * c, y + r1 * s)])
            colors = [RED if d < r.max_range else GREY for d in d3]
            out.append(LogCall(f"{self.root}/{rel}", (rr.LineStrips2D(rays, colors=colors, radii=0.01),)))
        return out

    def _pose(self, rel: str, p: Pose2D) -> list[LogCall | ScalarRow]:
        if not self._every("sense_pose", p.stamp_ns, self.map_period_ns):
            return []
        return [LogCall(f"{self.root}/{rel}", (rr.Points2D([(p.x, p.y)], radii=0.03, colors=[PURPLE]),))]

    def _camera(self, rel: str, c: CameraFrame) -> list[LogCall | ScalarRow]:
        if not self._every("camera", c.stamp_ns, self.camera_period_ns):
            return []
        return [LogCall(f"{self.root}/{rel}", (rr.EncodedImage(contents=c.data, media_type=f"image/{c.encoding}"),))]

    def _goal(self, rel: str, g: Goal) -> list[LogCall | ScalarRow]:
        return [LogCall(f"{self.root}/{rel}", (rr.Points2D([(g.x, g.y)], radii=g.tolerance, colors=[GREEN],
                                                           labels=["goal"]),)),
                self._text(f"{rel}/events", f"goal ({g.x:.2f}, {g.y:.2f}) m, tolerance {g.tolerance:.2f} m")]

    def _gains(self, rel: str, g: Gains) -> list[LogCall | ScalarRow]:
        self.a = g.a
        cert = f", certified |θ̇| ≤ {g.certified_bound:.4f} rad/s" if g.certified_bound is not None else ""
        return [self._text(rel, f"gains from {g.source}: Kp = diag{g.kp}, Kd = diag{g.kd}, a = {g.a:.4f} rad/s"
                           f"{cert} ({g.status})")]

    def _load(self, rel: str, m: Load) -> list[LogCall | ScalarRow]:
        return [self._text(rel, f"load m = {m.m:g} kg, r0 = {m.r0:g} m")]

    def _status(self, rel: str, s: SafetyStatus) -> list[LogCall | ScalarRow]:
        self.a = s.a
        out: list[LogCall | ScalarRow] = []
        if s.violations > self._violations:
            out.append(self._text(rel, f"violation #{s.violations}: θ̇ = {s.theta_dot:.3f} rad/s, a = {s.a:.3f}, "
                                  f"peak {s.peak:.3f} rad/s {s.reason}".rstrip(), "WARN"))
        self._violations = s.violations
        if s.estop != self._status_estop:
            out.append(self._text(rel, f"monitor ({s.mode}): e-stop {'latched' if s.estop else 'clear'} {s.reason}"
                                  .rstrip(), "ERROR" if s.estop else "INFO"))
        self._status_estop = s.estop
        if s.degraded != self._degraded:
            out.append(self._text(rel, f"degraded inputs: {', '.join(s.degraded) or 'none'}",
                                  "WARN" if s.degraded else "INFO"))
        self._degraded = s.degraded
        return out

    def _estop(self, rel: str, e: EStop) -> list[LogCall | ScalarRow]:
        return [self._text(rel, f"e-stop {'ENGAGED' if e.engaged else 'reset'} by {e.source}: {e.reason}",
                           "ERROR" if e.engaged else "INFO")]

    def _diag(self, rel: str, d: ServiceStatus) -> list[LogCall | ScalarRow]:
        seen_state, last_event = self._diag_seen.get(d.service, (None, None))
        out: list[LogCall | ScalarRow] = []
        if d.state != seen_state:
            out.append(self._text(rel, f"{d.service}: {d.state}", "WARN" if d.state == "fault" else "INFO"))
        events = list(d.events)
        new = events[events.index(last_event) + 1:] if last_event in events else events
        out += [self._text(rel, f"{d.service}: {e}", "WARN") for e in new]
        self._diag_seen[d.service] = (d.state, events[-1] if events else last_event)
        return out


_HANDLERS = {
    PlantState: RerunMapper._state,
    SimTruth: RerunMapper._truth,
    Reference: RerunMapper._reference,
    WheelForces: RerunMapper._wheels,
    Ranges: RerunMapper._ranges,
    Pose2D: RerunMapper._pose,
    CameraFrame: RerunMapper._camera,
    Goal: RerunMapper._goal,
    Gains: RerunMapper._gains,
    Load: RerunMapper._load,
    SafetyStatus: RerunMapper._status,
    EStop: RerunMapper._estop,
    ServiceStatus: RerunMapper._diag,
}


def blueprint(robot: str = "r1") -> rrb.Blueprint:
    """The layout shipped with every recording: the map | θ̇ with ±a, errors, forces, events."""
    R = f"/cushion/{robot}"
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="map (floor frame, y up)", origin="/cushion",
                              contents=[f"{R}/world/**", f"{R}/state/plant/pose/**", f"{R}/state/plant/path/**",
                                        f"{R}/plan/reference/point", f"{R}/plan/reference/path/**", f"{R}/plan/goal",
                                        f"{R}/sense/ranges", f"{R}/sense/pose"]),
            rrb.Vertical(
                rrb.TimeSeriesView(name="θ̇ against ±a (rad/s)", origin=f"{R}/state/plant/theta_dot"),
                rrb.TimeSeriesView(name="tracking errors X − X_d", origin=f"{R}/state/plant/error"),
                rrb.TimeSeriesView(name="wheel forces (N)", origin=f"{R}/cmd/wheels"),
                rrb.TextLogView(name="events", origin=R),
                row_shares=[3, 2, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=RUN_TIMELINE),
        collapse_panels=True,
    )


@dataclass
class _Series:
    kind: type = ScalarRow
    run_ns: list[int] = field(default_factory=list)
    wall_ns: list[int | None] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)


class RerunLogger:
    """Logs decoded bus messages to rerun through a `RerunMapper`.

    Parameters
    ----------
    rrd_path : write the recording to this `.rrd` file.
    spawn : start a local viewer (on `spawn_port`) and stream to it.
    connect_url : stream to a running viewer or proxy, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    recording_id : rerun recording id (processes that log one run share it).
    app_id : rerun application id.
    scenario : scenario name or file, for the static world (see RerunMapper).
    robot : robot id.
    batch_rows, batch_wall_s : rows (time series, poses, reference points) per `send_columns`, and the
        longest wall time (s) rows wait before they are sent.
    """

    def __init__(self, rrd_path=None, spawn: bool = False, connect_url: str | None = None,
                 recording_id: str | None = None, app_id: str = "cushion", scenario: str | None = None,
                 robot: str = "r1", spawn_port: int = 9876, batch_rows: int = 100, batch_wall_s: float = 0.25,
                 **mapper_kwargs):
        self.mapper = RerunMapper(robot, scenario, **mapper_kwargs)
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        sinks = []
        if rrd_path is not None:
            sinks.append(rr.FileSink(str(rrd_path)))
        if spawn:
            try:
                rr.spawn(port=spawn_port, connect=False)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spawn_port}/proxy"))
            except Exception as exc:  # noqa: BLE001 - no viewer (headless host): keep the other sinks
                logging.getLogger("cushion.rerun").warning("cannot spawn a rerun viewer: %s", exc)
        if connect_url:
            sinks.append(rr.GrpcSink(connect_url))
        if not sinks:
            raise ValueError("RerunLogger needs a sink: rrd_path, spawn or connect_url")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(robot))
        self.batch_rows, self.batch_wall_s = int(batch_rows), float(batch_wall_s)
        self._series: dict[str, _Series] = {}
        self._last_send = time.monotonic()
        self.messages = 0
        self.calls = 0
        self.rows = 0
        self.closed = False
        for c in self.mapper.static_calls():
            self.rec.log(c.path, *c.archetypes, static=True)

    def log(self, key: str, msg: Message) -> int:
        """Log one message on `key` (a full key expression); return the number of calls and rows it made."""
        when, items = self.mapper.map(key, msg)
        self.messages += 1
        timed = False
        for it in items:
            if isinstance(it, ROW_TYPES):
                s = self._series.get(it.path)
                if s is None:
                    s = self._series[it.path] = _Series(type(it))
                s.run_ns.append(when.run_ns)
                s.wall_ns.append(when.wall_ns)
                s.rows.append(it.values)
                self.rows += 1
                if len(s.rows) >= self.batch_rows:
                    self._send(it.path)
                continue
            if not timed:
                self.rec.set_time(RUN_TIMELINE, duration=np.timedelta64(when.run_ns, "ns"))
                if when.wall_ns is not None:
                    self.rec.set_time(WALL_TIMELINE, timestamp=np.datetime64(when.wall_ns, "ns"))
                timed = True
            self.rec.log(it.path, *it.archetypes, static=it.static)
            self.calls += 1
        if time.monotonic() - self._last_send >= self.batch_wall_s:
            self.flush_series()
        return len(items)

    def _send(self, path: str) -> None:
        s = self._series.pop(path, None)
        if s is None or not s.rows:
            return
        indexes = [rr.TimeColumn(RUN_TIMELINE, duration=np.array(s.run_ns, dtype="timedelta64[ns]"))]
        if all(w is not None for w in s.wall_ns):
            indexes.append(rr.TimeColumn(WALL_TIMELINE, timestamp=np.array(s.wall_ns, dtype="datetime64[ns]")))
        rows = np.array(s.rows, float)
        if s.kind is PoseRow:
            half = rows[:, 2] / 2
            zeros = np.zeros(len(rows))
            columns = rr.Transform3D.columns(translation=np.column_stack((rows[:, 0], rows[:, 1], zeros)),
                                             quaternion=np.column_stack((zeros, zeros, np.sin(half), np.cos(half))))
        elif s.kind is PointRow:
            columns = rr.Points2D.columns(positions=rows)
        else:
            columns = rr.Scalars.columns(scalars=rows)
        self.rec.send_columns(path, indexes=indexes, columns=columns)
        self.calls += 1

    def flush_series(self) -> None:
        """Send every buffered time-series row now."""
        for path in list(self._series):
            self._send(path)
        self._last_send = time.monotonic()

    def close(self) -> None:
        """Send the buffered rows, flush and close every sink (the .rrd gets its footer)."""
        if self.closed:
            return
        self.closed = True
        self.flush_series()
        self.rec.flush()
        self.rec.disconnect()
