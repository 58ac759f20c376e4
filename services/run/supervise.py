"""Supervision of a running stack: what the bus carries, the plant's end, the services' last words.

A supervisor session ("run") watches every key (it counts every message and
keeps the states, estimates and references), starts the services in order,
waits for the plant to finish the scenario (a world run ends when the robot
has arrived), collects every service's diagnostics and stops everything with
SIGTERM.

It also keeps what tells an honest run from one that only looks finished: every liveliness token
appearing and vanishing (wall time), which services answered the final diagnostics query, and whether
the router it started is the one still running at the end.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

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
    SimTruth,
    StateEstimate,
    codec,
    relative,
    type_for,
)
from services.common import auth
from services.common.limits import REST_SPEED
from services.common.stamps import STATE_HORIZON_S, state_rejection
from services.common.ticks import TickGrid
from services.runtime.bus import Node, wait_alive
from services.runtime.errors import RunError
from services.runtime.launch import Stack
from services.runtime.security import SUPERVISOR, Prepared
from services.vision.camera import CameraModel

from .stack import ENDPOINT_FILE, Launch, plant_names


@dataclass
class BusWatch:
    """Everything the supervisor saw on the bus: counts per key, states, references, diagnostics."""

    robot: str
    counts: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)
    states: dict[int, PlantState] = field(default_factory=dict)
    truths: dict[int, SimTruth] = field(default_factory=dict)  # sim/truth: what only a simulator knows
    estimates: dict[int, StateEstimate] = field(default_factory=dict)
    refs: dict[int, Reference] = field(default_factory=dict)
    diags: dict[str, ServiceStatus] = field(default_factory=dict)
    gains: list[tuple[int, Gains]] = field(default_factory=list)
    safety: SafetyStatus | None = None
    estops: list[EStop] = field(default_factory=list)
    last_state_ns: int = -1
    lock: threading.Lock = field(default_factory=threading.Lock)
    cond: threading.Condition = field(default_factory=threading.Condition)
    goal: tuple[float, float, float] | None = None  # world runs: (x, y, tolerance) in m to detect arrival
    arrived: threading.Event = field(default_factory=threading.Event)
    tokens: list[tuple[float, str, bool]] = field(default_factory=list)  # (monotonic s, service, alive)
    # The run's deployment key: a reset that does not verify under it is a forgery the plants refuse, so the
    # summary must not take it for the end of an e-stop (counted as bad instead). None: every reset is kept.
    auth_key: bytes | None = None
    answered: set[str] = field(default_factory=set)  # services that answered the final diag query
    _ref_mode: str = "hold"

    def on_alive(self, service: str, alive: bool) -> None:
        """Keep every liveliness token change (a zenoh callback): a vanished token of a running process is
        a frozen service or a lost router."""
        with self.lock:
            self.tokens.append((time.monotonic(), service, alive))

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Count, decode and keep one sample (the subscriber's callback on every key)."""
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
            if rel != "state/plant":  # the shadow's prediction (state/shadow) is a PlantState too, not the plant's
                return
            # One state stamped far ahead of the newest kept is a lie, not the run's clock: the summary
            # (sim time, metrics) would take it. Counted as bad. (Run clocks start at 0 or at wall ns:
            # judged against the newest state, as on the sim clock.)
            if state_rejection(msg.stamp_ns, self.last_state_ns if self.states else None, "sim", 0,
                               STATE_HORIZON_S) is not None:
                with self.lock:
                    self.bad[rel] = self.bad.get(rel, 0) + 1
                return
            self.states[msg.stamp_ns] = msg  # a re-sent state has the same stamp: keep one
            if self.goal is not None and self._ref_mode == "arrived":
                gx, gy, tol = self.goal
                if (math.hypot(msg.X[0] - gx, msg.X[1] - gy) <= tol
                        and math.hypot(msg.Xdot[0], msg.Xdot[1]) < REST_SPEED):
                    self.arrived.set()
            with self.cond:
                self.last_state_ns = max(self.last_state_ns, msg.stamp_ns)
                self.cond.notify_all()
        elif isinstance(msg, SimTruth):
            self.truths[msg.stamp_ns] = msg
        elif isinstance(msg, StateEstimate):
            self.estimates[msg.stamp_ns] = msg
        elif isinstance(msg, Reference):
            self.refs[msg.stamp_ns] = msg
            self._ref_mode = msg.mode
        elif isinstance(msg, SafetyStatus):
            self.safety = msg
        elif isinstance(msg, EStop):
            forged = (not msg.engaged and self.auth_key is not None
                      and not auth.verify(self.auth_key, auth.estop_fields(self.robot, msg), msg.auth))
            with self.lock:
                if forged:
                    self.bad[rel] = self.bad.get(rel, 0) + 1
                else:
                    self.estops.append(msg)
        elif isinstance(msg, Gains):
            with self.lock:
                self.gains.append((len(self.gains), msg))
        elif isinstance(msg, ServiceStatus):
            with self.cond:
                self.diags[msg.service] = msg
                self.cond.notify_all()

    def wait_diag(self, service: str, timeout: float) -> bool:
        """Wait up to `timeout` s for a final ("done" or "fault") status of `service`."""
        with self.cond:
            return self.cond.wait_for(
                lambda: service in self.diags and self.diags[service].state in ("done", "fault"), timeout)

    def wait_state(self, stamp_ns: int, timeout: float) -> bool:
        """Wait up to `timeout` s for a plant state stamped at or after `stamp_ns`."""
        with self.cond:
            return self.cond.wait_for(lambda: self.last_state_ns >= stamp_ns, timeout)


def supervise(args: argparse.Namespace, services: list[Launch], watch: BusWatch, out: Path,
              on_started: Callable[[Stack, BusWatch], None] | None = None,
              security: Prepared | None = None) -> tuple[dict[str, int | None], list[str]]:
    """Start `services` in order (the plant last), wait for the plant to finish, stop everything.

    Returns (exit code per service, failures). `on_started(stack, watch)` runs once every service has
    started (a test hook). `security`: the credentials of the router and every process (None: insecure).
    """
    failures: list[str] = []
    plants = plant_names(services) or [services[-1].name]  # the last service; with a standby plant, the last two
    plant, others = services[-1].name, services[:-len(plants)]
    with Stack(out / "logs", robot=args.robot, endpoint=args.connect, security=security) as stack:
        if args.connect is None:
            stack.start_router()
            (out / ENDPOINT_FILE).write_text(stack.endpoint + "\n")
        router = stack.procs.get("router")
        with Node("run", args.robot, stack.client_config(SUPERVISOR)) as sup:
            sup.session.declare_subscriber(sup.keys.all, watch.on_sample)
            sup.watch_alive(watch.on_alive)
            for svc in services:
                if svc.name == plant and args.load_change is not None:
                    threading.Thread(target=report_load, args=(sup, watch, *args.load_change_at), daemon=True).start()
                stack.start(svc.name, svc.args, module=svc.module)
                if svc.name == "recorder":  # it must be listening before anything else speaks
                    missing = wait_alive(sup, ["recorder"], 60.0)
                    if missing:
                        raise RunError(f"recorder did not start: {stack.procs['recorder'].tail(3)}")
            if on_started is not None:
                on_started(stack, watch)
            deadline = time.monotonic() + args.timeout
            for name in plants:  # a run with a standby plant ends when both have finished
                code = wait_plant(stack, name, watch, max(0.0, deadline - time.monotonic()))
                if code is None:
                    failures.append(f"{name} did not finish within {args.timeout} s")
                elif code != 0:
                    failures.append(f"{name} exited with code {code}: {stack.procs[name].tail(3)}")
            if args.feedback == "camera" and args.clock == "sim":
                drain_frames(stack, watch, FRAME_DRAIN_S)
            for name, proc in stack.procs.items():
                if name not in plants and not proc.alive():
                    failures.append(f"{name} died (exit {proc.popen.returncode}): {proc.tail(3)}")
            for svc in others:
                if stack.procs[svc.name].alive():
                    for st in sup.get(f"diag/{svc.name}", ServiceStatus, timeout=2.0):
                        watch.diags[svc.name] = st
                        watch.answered.add(svc.name)
            for name in plants:
                watch.wait_diag(name, timeout=2.0)  # the plant's last word, published as it finished
            failures += lost_contact(stack, [*others, services[-1]], watch, router)
        codes = stack.stop_all()
    if "recorder" in stack.procs and codes.get("recorder") not in (0, None):
        failures.append(f"recorder exited with code {codes['recorder']} (lost messages?): "
                        f"{stack.procs['recorder'].tail(3)}")
    return codes, failures


FRAME_DRAIN_S = 10.0
"""Sim, camera feedback: wall bound on waiting, once the plant has finished, for the camera to publish every
frame of the run and the localiser to answer each one (one render and one locate per frame in flight)."""


def run_frames(watch: BusWatch, fps: float = CameraModel.fps) -> int:
    """The frames the camera takes of the states the supervisor saw: its grid (fps in Hz) over their stamps."""
    grid = TickGrid.per_second(fps)
    return sum(grid.offer(t) for t in sorted(watch.states))


def drain_frames(stack: Stack, watch: BusWatch, timeout: float) -> bool:
    """Sim, camera feedback: wait (bounded, wall s) until every frame of the run is on `sense/camera` and each has
    its outcome (`sense/pose` or `sense/pose_lost`). The estimator fuses a frame 50 ms after it was taken, so no
    lockstep wait covers the frames of the run's last 50 ms: without this the run ended, and stopped counting,
    while they were still being rendered or located (a loaded machine lost one: 389 poses for 390 frames)."""
    want = run_frames(watch)

    def done() -> bool:
        with watch.lock:
            frames = watch.counts.get("sense/camera", 0)
            outcomes = watch.counts.get("sense/pose", 0) + watch.counts.get("sense/pose_lost", 0)
        return frames >= want and outcomes >= frames

    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() >= deadline or not all(stack.procs[n].alive() for n in ("camera", "localiser")
                                                   if n in stack.procs):
            return done()
        time.sleep(0.02)  # polling a count, bounded by the deadline
    return True


def lost_contact(stack: Stack, services: list[Launch], watch: BusWatch, router) -> list[str]:
    """Failures the processes' exit codes do not show: the router this run started died or was replaced (its
    clients ran on blind meanwhile), and services whose process still runs but that did not answer the final
    diagnostics query (frozen, or cut off from the router). A dead process is reported as died elsewhere."""
    out = []
    with watch.lock:
        gone = [(t, svc) for t, svc, alive in watch.tokens if not alive]
    vanished = {svc for _, svc in gone}
    silent = [svc.name for svc in services[:-1] if stack.procs[svc.name].alive() and svc.name not in watch.answered]
    if router is not None and (stack.procs.get("router") is not router or not router.alive()):
        restarted = stack.procs.get("router") is not router
        out.append(f"the router was lost during the run (exit {router.popen.poll()}"
                   + (", restarted" if restarted else "") + "): every service was cut off from the bus meanwhile"
                   + (f"; still cut off at the end: {', '.join(silent)}" if silent else ""))
        return out
    # A router that froze (or a supervisor cut off from it) takes every token at once, the live ones too; a
    # router that runs on is then the only one that can have done it.
    others = [svc.name for svc in services[:-1]]
    if router is not None and len(others) >= 2 and bus_lost(gone, others):
        out.append("the router stopped routing during the run (every service's liveliness token vanished at once, "
                   "though its process and theirs run): every service was cut off from the bus meanwhile"
                   + (f"; still cut off at the end: {', '.join(silent)}" if silent else ""))
        return out
    for name in silent:
        why = "its liveliness token vanished" if name in vanished else "no liveliness token change seen"
        out.append(f"{name} did not answer at the end of the run though its process runs "
                   f"(frozen or cut off from the router; {why})")
    return out


BUS_LOST_WINDOW_S = 0.5
"""Wall s within which the tokens of every service vanishing count as one loss of the bus (a frozen router drops
them all when the supervisor's lease on it runs out, within milliseconds of each other)."""


def bus_lost(gone: list[tuple[float, str]], services: list[str]) -> bool:
    """Whether every one of `services` lost its token within BUS_LOST_WINDOW_S of one moment (`gone`: (monotonic
    s, service) per vanished token)."""
    for t0, _ in gone:
        near = {svc for t, svc in gone if t0 <= t <= t0 + BUS_LOST_WINDOW_S}
        if all(s in near for s in services):
            return True
    return False


def report_load(sup: Node, watch: BusWatch, t_s: float, kg: float) -> None:
    """Publish control/load when the run's clock reaches t_s (s): the user's report of the new load (kg)."""
    if watch.wait_state(round(t_s * 1e9), timeout=3600):
        sup.latch("control/load", Load(stamp_ns=watch.last_state_ns, m=kg))


def wait_plant(stack: Stack, plant: str, watch: BusWatch, timeout: float) -> int | None:
    """Wait up to `timeout` s (wall) for the plant to finish the scenario; a world run ends when the robot has
    arrived. Its exit code, or None if it ran on."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        code = stack.wait(plant, 0.05)
        if code is not None:
            return code
        if watch.arrived.is_set():
            return stack.stop(plant)
    return None
