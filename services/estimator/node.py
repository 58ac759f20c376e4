"""Estimator node: camera poses + the plant's applied forces and wheel odometry -> `state/estimate`.

The filter is `services.estimator.core.Estimator`; this node moves messages. Per plant state
(`state/plant`, control rate) at tick t it

1. predicts to t with the force the plant applied over the step that ended at t (`u_applied`,
   through the model of eq. 1 with the nominal load `--m-nom`, or with `--estimate-load` with the
   load the filter learns from the motion it sees; its value and std go to the diagnostics,
   `load_kg`, `load_std_kg`);
2. fuses the wheel encoders (`wheel_speeds`, rim speeds in m/s → body velocity, no heading needed)
   as a body-frame velocity measurement, unless `--no-odometry`;

The defaults follow what the encoders give (see ODOMETRY_ACCEL_PSD): with them the model error
is taken as large and the measured velocity leads; without them the velocity is predicted through
the model, so the model's load must be right, and the filter learns it (`--estimate-load`).
3. fuses the camera poses (`sense/pose`, stamped with the frame's time) that are due, with
   latency compensation in the core (the filter re-runs from the frame's time);
4. publishes `state/estimate` stamped t: X, Ẋ, their std, the age of the newest fused pose and a
   degraded flag (pose older than `--max-pose-age`, or the core's covariance thresholds).

It never reads the plant's X or Ẋ: the twin's true state reaches the controller only through the
camera, the localiser and this filter.

Clocks
------
Sim lockstep: the camera renders the first state at or after each grid point
(`services.common.ticks.TickGrid`); this node runs the same grid, so it knows which frames exist. A
frame taken at t_f is fused at the first tick t ≥ t_f + `--camera-latency` (a modelled latency,
default 50 ms): before answering that tick the node waits (bounded, `--lockstep-timeout` of wall
time, `services.runtime.lockstep.LockstepWait`) for the frame's outcome, a Pose2D or a PoseLost, so
the run does not depend on which process ran first. Until the first fix the node waits for every
frame at once (no latency) and publishes nothing: the filter starts from the camera. A wait that
runs out marks the camera lost (logged, counted); the filter coasts, the estimate turns degraded,
and each later frame is waited for only briefly (`LOST_POLL_S`), so a dead camera slows the run
instead of stalling it, until any new outcome arrives: then the camera is alive (perhaps behind,
after a stall of the machine) and the node waits in full again, so the run is back in lockstep a few
frames later. The localiser answers frames in order, so an outcome newer than the awaited frame
means that frame was skipped (counted, not waited for).

Wall clock: poses are fused as they arrive, at their own stamps.

Waits nest: this node's 0.5 s < the monitor's 1 s bound on a silent plant < the controller's 2 s <
the twin's 4 s; the bounds and the reasons for their order are declared once, in
`services.common.timeouts.WAITS` and `NESTING`.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

from schemas import PlantState, Pose2D, PoseLost, StateEstimate
from services.common.model import body_velocity_from_wheels
from services.common.ticks import TickGrid
from services.common.timeouts import default_timeout
from services.runtime.lockstep import LockstepWait

from .core import Estimator, EstimatorError, EstimatorParams

SERVICE = "estimator"
ODOMETRY_ACCEL_PSD = 0.02
"""Model-error PSD ((m/s²)²/Hz per axis) with the encoders, 10x the core's default. With the core's 0.002
the filter trusts its force model over the encoders, so with the cushion empty (the model assumes 60 kg)
its velocity lagged the robot by 0.12 rad/s on clutter's first turn and the monitor stopped the run at
0.98 s; with 0.02 the run is as on the true state (|θ̇| 0.426) and eq28-room's estimate error is unchanged
(0.171 mm rms). Learning the load instead is biased with the encoders (eq28-room at 60 kg: 0-20 kg found),
so with them it is off by default."""
LOST_POLL_S = 0.05
"""Sim, camera lost: how long each due frame is still waited for (wall s). Long enough for a camera that
fell behind to catch up (the sim then runs at most ~20 frames a second), short enough that a dead one
only slows the run down."""


@dataclass(frozen=True)
class NodeParams:
    """fps: camera frame rate (Hz, the sim frame grid); camera_latency_s: sim latency of a pose (s);
    odometry: fuse the wheel encoders; odometry_std: body-velocity std (m/s, m/s, rad/s);
    max_pose_age_s: degraded when the newest fused pose is older (s); lockstep_timeout_s: sim, wall
    bound on waiting for a frame's outcome (s)."""

    fps: float = 30.0
    camera_latency_s: float = 0.05
    odometry: bool = True
    odometry_std: tuple[float, float, float] = (0.01, 0.01, 0.02)
    max_pose_age_s: float = 0.2
    lockstep_timeout_s: float = default_timeout(SERVICE)


class EstimatorNode:
    def __init__(self, node, params: EstimatorParams, np_: NodeParams, clock: str):
        self.node, self.p, self.clock = node, np_, clock
        self.est = Estimator(params)
        self.l = params.plant.l
        self.latency_ns = round(np_.camera_latency_s * 1e9)
        self.states: queue.Queue[PlantState] = queue.Queue()
        self.cond = threading.Condition()
        self.outcomes: dict[int, Pose2D | PoseLost] = {}  # frame stamp -> outcome not yet fused
        self.newest_outcome_ns = -1
        self.grid = TickGrid.per_second(np_.fps)
        self.expected: deque[int] = deque()  # sim: frame stamps whose outcome has not been taken
        # Lost: each later frame is waited for only briefly, until any newer outcome shows the camera alive.
        self.camera = LockstepWait(node, self.cond, np_.lockstep_timeout_s, sample="localiser outcome for the frame of",
                                   source="camera", lost_suffix=", coasting", resumed="camera outcomes",
                                   resumed_level=logging.INFO, lost_wait_s=LOST_POLL_S,
                                   progress=lambda: self.newest_outcome_ns)
        self.last_t: int | None = None
        self.degraded = False
        self.last_lost = ""
        self.pub = node.publisher("state/estimate")
        node.extra.update(poses_fused=0, poses_rejected=0, frames_lost=0, degraded_ticks=0, degraded_episodes=0,
                          frame_waits_timed_out=0, frames_skipped=0, pose_age_max_s=0.0, frame_wait_s=0.0)
        node.subscribe("sense/pose", self.on_outcome)
        node.subscribe("sense/pose_lost", self.on_outcome)
        node.subscribe("state/plant", self.states.put)

    # -- zenoh threads ---------------------------------------------------------------------
    def on_outcome(self, msg: Pose2D | PoseLost) -> None:
        with self.cond:
            self.outcomes[msg.stamp_ns] = msg
            self.newest_outcome_ns = max(self.newest_outcome_ns, msg.stamp_ns)
            self.cond.notify_all()

    # -- main thread -------------------------------------------------------------------------
    def due(self, t: int) -> list[int]:
        """Sim: frame stamps whose outcome must be fused at tick t (all of them before the first fix)."""
        lag = self.latency_ns if self.est.ready else 0
        out = []
        while self.expected and self.expected[0] + lag <= t:
            out.append(self.expected.popleft())
        return out

    def _answered(self, tf: int) -> bool:
        """The frame's outcome is here, or a newer one is: the localiser answers in order, so then it skipped tf."""
        return tf in self.outcomes or self.newest_outcome_ns > tf

    def wait_frames(self, frames: list[int], t: int) -> None:
        """Sim: wait for the outcome of each frame due at tick t (the camera lost: coast, see the module doc).
        `extra["frame_wait_s"]` sums the wall time spent here: what the camera chain still holds the loop up."""
        if not frames:
            return
        t0 = time.perf_counter()
        with self.cond:
            for tf in frames:
                if self.camera.wait(lambda tf=tf: self._answered(tf), tf, now_ns=t) and tf not in self.outcomes:
                    self.node.extra["frames_skipped"] += 1
            self.node.extra["frame_waits_timed_out"] = self.camera.timeouts
        self.node.extra["frame_wait_s"] += time.perf_counter() - t0

    def take_outcomes(self, t: int) -> list[Pose2D | PoseLost]:
        """Outcomes to fuse at tick t, oldest first: sim only those past the modelled latency."""
        lag = self.latency_ns if (self.clock == "sim" and self.est.ready) else 0
        with self.cond:
            ready = sorted(s for s in self.outcomes if s + lag <= t)
            return [self.outcomes.pop(s) for s in ready]

    def fuse(self, msgs: list[Pose2D | PoseLost]) -> None:
        for m in msgs:
            if isinstance(m, PoseLost):
                self.node.extra["frames_lost"] += 1
                self.last_lost = m.reason
                continue
            try:
                ok = self.est.update_pose(m.stamp_ns, (m.x, m.y, m.theta), tuple(max(s, 1e-6) for s in m.std))
            except EstimatorError as exc:
                self.node.reject("sense/pose", f"pose refused: {exc}")
                continue
            if ok:
                self.node.extra["poses_fused"] += 1
            else:
                self.node.extra["poses_rejected"] += 1

    def step(self, st: PlantState) -> None:
        t = st.stamp_ns
        if self.last_t is not None and t <= self.last_t:
            return  # a re-sent or old state: answered already
        self.last_t = t
        try:
            if self.est.t_ns is None or t > self.est.t_ns:
                self.est.predict(t, forces=st.u_applied)
            if self.p.odometry and st.wheel_speeds is not None and self.est.ready:
                v = body_velocity_from_wheels(st.wheel_speeds, self.l)
                self.est.update_velocity(t, v, self.p.odometry_std)
        except EstimatorError as exc:
            self.node.reject("state/plant", f"state refused: {exc}")
            return
        if self.clock == "sim":
            if self.grid.offer(t):
                self.expected.append(t)
            self.wait_frames(self.due(t), t)
        self.fuse(self.take_outcomes(t))
        if self.est.ready:
            self.publish(t)

    def publish(self, t: int) -> None:
        e = self.est.estimate(max(t, self.est.t_ns))
        last = self.est.last_pose_ns
        age = (t - last) / 1e9 if last is not None else 1e6
        age = min(max(age, 0.0), 1e6)
        reasons = []
        if age > self.p.max_pose_age_s:
            why = f", last frame {self.last_lost}" if self.last_lost else ""
            reasons.append(f"no camera pose for {age:.3f} s{why}")
        if e.degraded:
            reasons.append(f"position std {self.est.position_std():.3f} m or heading std {e.std[2]:.3f} rad high")
        degraded = bool(reasons)
        if degraded != self.degraded:
            self.degraded = degraded
            if degraded:
                self.node.extra["degraded_episodes"] += 1
                self.node.event(f"degraded at t={t / 1e9:.3f} s: {'; '.join(reasons)}")
            else:
                self.node.event(f"estimate good again at t={t / 1e9:.3f} s", logging.INFO)
        self.node.extra["degraded_ticks"] += degraded
        if self.est.params.estimate_load:
            self.node.extra["load_kg"], self.node.extra["load_std_kg"] = e.load_kg, e.load_std_kg
        if age < 1e6:
            self.node.extra["pose_age_max_s"] = max(self.node.extra["pose_age_max_s"], age)
        self.pub.put(StateEstimate(
            stamp_ns=t, X=tuple(map(float, e.X)), Xdot=tuple(map(float, e.Xdot)),
            std=tuple(float(min(s, 1e6)) for s in e.std), pose_age_s=float(age), degraded=degraded,
            poses=int(self.node.extra["poses_fused"]), reason="; ".join(reasons)[:512]))

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                st = self.states.get(timeout=0.2)
            except queue.Empty:
                continue
            self.step(st)
        s = self.est.stats
        self.node.extra.update(predicts=s.predicts, replayed_steps=s.replayed_steps, poses_stale=s.poses_stale,
                               resets=s.resets)


def main(argv: list[str]) -> int:
    from services.common.model import PlantParams
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError

    p = service_parser("cushion estimator", "Kalman filter: camera poses + wheel odometry -> state/estimate.")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim")
    p.add_argument("--fps", type=float, default=30.0, help="camera frame rate (Hz): the sim frame grid")
    p.add_argument("--camera-latency", type=float, default=0.05,
                   help="sim: a frame's pose is fused this long after it was taken (s, default 0.05)")
    p.add_argument("--no-odometry", dest="odometry", action="store_false", help="do not fuse the wheel encoders")
    p.add_argument("--max-pose-age", type=float, default=0.2, help="degraded when the newest pose is older (s)")
    p.add_argument("--m-nom", type=float, default=60.0, help="load the model assumes (kg, default 60)")
    p.add_argument("--estimate-load", action=argparse.BooleanOptionalAction, default=None,
                   help="learn the load (kg) as a filter state, starting from --m-nom (default: on with "
                        "--no-odometry, off with the encoders)")
    p.add_argument("--accel-psd", type=float, default=None,
                   help=f"model-error acceleration PSD per axis ((m/s²)²/Hz, default {ODOMETRY_ACCEL_PSD:g} "
                        "with the encoders, the core's 0.002 without)")
    p.add_argument("--lockstep-timeout", type=float, default=default_timeout(SERVICE),
                   help="sim: wall bound on waiting for a frame's outcome (s, default %(default)g)")
    args = p.parse_args(argv)
    for name, lo, hi in (("fps", 0.0, 1000.0), ("camera_latency", -1e-12, 5.0), ("max_pose_age", 0.0, 60.0),
                         ("m_nom", -1e-12, 500.0), ("lockstep_timeout", 0.0, 60.0)):
        v = getattr(args, name)
        if not (math.isfinite(v) and lo < v <= hi):
            raise ConfigError(f"--{name.replace('_', '-')} must be in ({max(lo, 0):g}, {hi:g}], got {v:g}")
    try:
        if args.estimate_load is None:
            args.estimate_load = not args.odometry
        psd = args.accel_psd if args.accel_psd is not None else (ODOMETRY_ACCEL_PSD if args.odometry else None)
        kw = {} if psd is None else {"accel_psd": (psd,) * 3}
        kw["estimate_load"] = args.estimate_load
        params = EstimatorParams(plant=PlantParams().with_load(args.m_nom), **kw).validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    nparams = NodeParams(fps=args.fps, camera_latency_s=args.camera_latency, odometry=args.odometry,
                         max_pose_age_s=args.max_pose_age, lockstep_timeout_s=args.lockstep_timeout)
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        est = EstimatorNode(node, params, nparams, args.clock)
        node.ready()
        log.info("clock %s, camera %g fps, latency %g s, odometry %s, m_nom %.1f kg%s", args.clock, args.fps,
                 args.camera_latency, "on" if args.odometry else "off", args.m_nom,
                 " (load estimated)" if args.estimate_load else "")
        est.run(stop)
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
