"""Safety monitor node: watches the robot's keys and services, publishes `safety/status`, latches `safety/estop`.

The rules are `services.monitor.core`; this node only moves messages. Every
zenoh callback (subscribers, liveliness, diagnostics) only stamps the
sample with the wall time of receipt and puts it on one queue; the main
thread takes them and runs the core, so rules run one input at a time, in
the order the inputs arrived within each of two classes: liveliness,
diagnostics and e-stops go before data, so a lost service is acted on even
while a plant that lost its commander floods the queue with states (seen
here: ~20 ms of backlog). When the queue is empty for a moment the main
thread ticks the core with the wall time (deadlines, heartbeat).

Subscriptions and the liveliness watcher are declared, and the latched
e-stop (if anyone serves one) is fetched, before the node's own liveliness
token: once `alive/monitor` shows, the monitor sees everything.

In enforce mode the monitor answers every plant state with a `safety/verdict`
(stamped as the state, after judging it: has the e-stop latched since the
previous verdict?); on the sim clock the twin waits for it before its next
tick, so a latch acts at the next tick. The e-stop is latched with
`Node.latch` (reliable BLOCK publisher plus a queryable, so a late joiner gets it); the monitor also
re-latches an e-stop engaged by someone else (`cushion estop`), whose own
process is gone a moment later, and on start re-asserts one that the plant
or the controller still holds (they serve the e-stop they obey). The diagnostics count rejected messages
(undecodable ones, resets that are not authenticated, fresh and from an allowed source, and "done"
statuses that are not authenticated) and carry the monitor's figures.

Proofs (`services.common.auth`, the deployment key of `--auth-key`): the
node checks every reset's tag and freshness and every "done" status's tag,
and hands the core the verdict (`Sample.verified`, `Diag.verified`); it signs
every e-stop it publishes and keeps the tags, so that it tells its own echo
by its tag (`Sample.own`): a message naming the monitor proves nothing.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import queue
import threading
import time
from collections import deque
from functools import partial

from schemas import EStop, PlantActive, ServiceStatus, Verdict
from services.common import auth
from services.common.handover import active_fields

from . import core

SERVICE = "monitor"
# The plant state last: the inputs judged against it are subscribed before it starts to flow.
WATCHED = ("safety/estop", "control/gains", "control/load", "cmd/wheels", "plan/reference", "sense/ranges",
           "state/estimate", "plant/active", "shadow/residual", "sim/truth", "state/plant")
#: The service whose diagnostics name the gains it runs (GainsRule).
CONTROLLER = "controller"
TICK_S = 0.02  # wall: tick the core when no input arrived for this long
TRAIL = 24  # inputs logged with an e-stop
OWN_TAGS = 256  # tags of the e-stops this monitor published, to tell its own echo


class MonitorNode:
    def __init__(self, node, params: core.MonitorParams, clock: str = "sim"):
        self.node, self.params, self.clock = node, params, clock
        self.state = core.initial_state(params)
        self.q: queue.PriorityQueue = queue.PriorityQueue()
        self._seq = itertools.count()
        self.lag_max_s = 0.0
        # The inputs before a latch, for the log: kept as they came, described only when a latch is logged
        # (formatting each of 2 per tick cost more than judging it).
        self.trail: deque = deque(maxlen=TRAIL)
        self.own_tags: deque[str] = deque(maxlen=OWN_TAGS)
        self.fresh = auth.Freshness()
        self.refusal = ""  # why the node refused the last reset (its tag or freshness)
        self.status_pub = node.publisher("safety/status")
        # Enforcing: one verdict per plant state, after judging it, so a sim-clock twin obeys a latch at its next tick.
        self.verdict_pub = node.publisher("safety/verdict") if params.mode == "enforce" else None
        self._verdict_latches = 0  # latches already told in a verdict
        # On zenoh's network thread (direct): the samples of every watched key go on the queue in the order they
        # came off the wire. On a thread per subscriber, a starved thread could hold back one key's samples
        # behind another's (a loaded machine once held commands 0.35 s of the run's clock behind the states in
        # the sim lockstep, and the staleness rule latched); and it is one wake-up less per message.
        for rel in WATCHED:
            node.subscribe(rel, partial(self._on_msg, rel), direct=True)
        for svc in params.watched_services:
            node.subscribe(f"diag/{svc}", partial(self._on_diag, svc), ServiceStatus)
        node.watch_alive(self._on_alive)

    # -- zenoh threads: stamp and hand over, nothing else ------------------------------
    def _run_ns(self) -> int | None:
        return time.time_ns() if self.clock == "wall" else None

    def _put(self, urgent: bool, ev) -> None:
        self.q.put((0 if urgent else 1, next(self._seq), ev))

    def _on_msg(self, rel: str, msg) -> None:
        self._put(rel == "safety/estop", core.Sample(rel, msg, time.monotonic(), self._run_ns()))

    def _on_diag(self, service: str, msg: ServiceStatus) -> None:
        # Verified here (cheap, stateless): the tag must name this service, on this robot, with this state.
        ok = msg.service == service and self.node.verified(msg)
        self._put(True, core.Diag(service, msg.state, time.monotonic(), ok, msg.stamp_ns))
        x = msg.extra
        names = [f"gain_{k}_{a}" for k in ("kp", "kd") for a in ("x", "y", "theta")]
        # Which gains the controller runs is taken only from its own signed diagnostics: a forged diag could
        # otherwise make the gains rule stop the robot (or vouch for gains the controller does not run).
        if ok and service == CONTROLLER and "gains_received" in x and all(n in x for n in names):
            self._put(True, core.Running(tuple(x[n] for n in names[:3]), tuple(x[n] for n in names[3:]),
                                         x["gains_received"] > 0, time.monotonic()))

    def _on_alive(self, service: str, alive: bool) -> None:
        self._put(True, core.Alive(service, alive, time.monotonic()))

    # -- main thread ---------------------------------------------------------------------
    def fetch_latched(self, timeout: float = 0.5) -> None:
        """Adopt an e-stop that is already latched on the bus (e.g. the monitor restarted: the plant and the
        controller serve the one they obey). Only engaged ones: a served reset is history, not a request."""
        for msg in self.node.get("safety/estop", EStop, timeout=timeout):
            if msg.engaged:
                self._on_msg("safety/estop", msg)

    def _sign(self, msg: EStop) -> EStop:
        signed = self.node.sign_estop(msg)
        if signed.auth:
            self.own_tags.append(signed.auth)
        return signed

    def _verdict(self, ev: core.Sample) -> core.Sample:
        """An EStop's proofs: our own echo (its tag is one we made), and for a reset a valid, fresh tag."""
        msg = ev.msg
        if msg.auth and msg.auth in self.own_tags:
            return dataclasses.replace(ev, own=True)
        if msg.engaged:
            return ev
        now = ev.run_ns if ev.run_ns is not None else self.state.now_ns
        why = auth.check_reset(self.node.auth_key, self.node.robot, msg, self.fresh, now)
        self.refusal = why or ""
        return dataclasses.replace(ev, verified=why is None)

    def fetch_active(self, timeout: float = 0.5) -> None:
        """The active plant already announced (a run with a standby plant; the plants serve it)."""
        for msg in sorted(self.node.get("plant/active", PlantActive, timeout=timeout), key=lambda m: m.epoch):
            self._on_msg("plant/active", msg)

    def fetch_gains(self, timeout: float = 0.5) -> None:
        """Re-check the latched gains already on the bus (the monitor joined after the gain manager)."""
        for msg in self.node.get("control/gains", timeout=timeout):
            self._on_msg("control/gains", msg)

    def handle(self, ev) -> None:
        """Run one input through the core and carry out its outputs (e-stop first: it matters most)."""
        refused = self.state.refused_resets
        if isinstance(ev, core.Sample) and isinstance(ev.msg, EStop):
            ev = self._verdict(ev)
        elif isinstance(ev, core.Sample) and isinstance(ev.msg, PlantActive):  # in order with the states
            fields = active_fields(self.node.robot, ev.msg)
            ev = dataclasses.replace(ev, verified=auth.verify(self.node.auth_key, fields, ev.msg.auth))
        if isinstance(ev, core.Diag) and ev.state == "done" and not ev.verified:
            self.node.reject(f"diag/{ev.service}", "'done' without a valid authenticator: no exemption")
        self.state, out = core.step(self.state, ev, self.params)
        if out.estop is not None:
            self.node.latch("safety/estop", out.estop, sign=self._sign)
        if out.status is not None:
            self.status_pub.put(out.status)
        if self.verdict_pub is not None and isinstance(ev, core.Sample) and ev.rel == "state/plant":
            # Only a latch not yet told: a verdict on a state judged before a reset, arriving after it, must not
            # engage the plant again (the reset itself travels on safety/estop).
            new = self.state.latched and self.state.latches > self._verdict_latches
            self._verdict_latches = self.state.latches
            self.verdict_pub.put(Verdict(stamp_ns=ev.msg.stamp_ns, engaged=new, source=self.params.name))
        done = time.monotonic()
        if isinstance(ev, core.Sample):
            self.lag_max_s = max(self.lag_max_s, done - ev.wall_s)
        if not isinstance(ev, core.Tick):
            self.trail.append(ev)
        for text in out.events:
            self.node.event(text, logging.WARNING if _is_warning(text) else logging.INFO)
        if out.estop is not None and out.estop.engaged:
            lag = 1e3 * (done - getattr(ev, "wall_s", done))
            self.node.extra["latch_lag_ms"] = lag  # input received -> e-stop sent (wall)
            self.node.log.info("e-stop sent %.2f ms after its input arrived; inputs before it (oldest first): %s",
                               lag, "; ".join(map(_describe, self.trail)))
        if self.state.refused_resets > refused:
            why = f": {self.refusal}" if self.refusal else ""
            self.node.reject("safety/estop", f"reset from {ev.msg.source!r} refused{why}")
        for rel, why in out.rejected:  # stamped beyond the horizon of the run's clock, or not the active plant's
            self.node.reject(rel, why)
            self.node.extra["foreign_states"] = self.state.foreign_states
        if out.events or out.estop is not None:
            self._update_extra()
            self.node.publish_status()

    def _update_extra(self) -> None:
        st = self.state
        th = st.theta
        self.node.extra.update(
            peak=th.peak, violations=th.violations, latches=st.latches, resets=st.resets,
            refused_resets=st.refused_resets, reasserts=st.reasserts, collisions=st.collisions, truths=st.truths,
            duplicates=st.duplicates, estop=float(st.latched), lag_max_ms=1e3 * self.lag_max_s,
            foreign_states=st.foreign_states, active_epoch=st.active_epoch,
            estimate_degraded_episodes=st.estimate_episodes, gains_checked=st.gains.checked,
            gains_uncertified=st.gains.refused, rejected_future=st.rejected_future,
            tracking_episodes=st.track.episodes, residual_peak_n=st.residual_peak, **{f"tracking_peak_{tag}": v
                                                    for (tag, _, _), v in zip(core.TRACK_ERRORS, st.track.peaks,
                                                                              strict=True)})
        fv = th.first_violation_ns
        if fv is not None and fv / 1e6 <= 1e9:  # ServiceStatus.extra is bounded: sim stamps fit, epoch ns do not
            self.node.extra["first_violation_ms"] = fv / 1e6

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                _, _, ev = self.q.get(timeout=TICK_S)
            except queue.Empty:
                ev = core.Tick(time.monotonic(), self._run_ns())
            self.handle(ev)
        self._update_extra()


def _describe(ev) -> str:
    if isinstance(ev, core.Sample):
        return f"{ev.rel} {ev.msg.stamp_ns} @{ev.wall_s:.4f}"
    if isinstance(ev, core.Alive):
        return f"alive/{ev.service}={ev.alive} @{ev.wall_s:.4f}"
    if isinstance(ev, core.Running):
        return f"diag/controller gains Kp={ev.kp} received={ev.received} @{ev.wall_s:.4f}"
    return f"diag/{ev.service}={ev.state} @{ev.wall_s:.4f}"


def _is_warning(text: str) -> bool:
    return any(w in text for w in ("latched", "violation", "collision", "vanished", "refused", "lost", "engaged",
                                   "does not report", "restarted", "degraded", "uncertified"))


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import (
        _Parser,
        auth_key,
        load_params,
        service_parser,
        setup_logging,
        stop_event,
        zenoh_config,
    )

    prog, about = "cushion monitor", ("Live safety monitor: |θ̇| ≤ a, collisions, lost or stale critical services; "
                                      "latches safety/estop in enforce mode.")
    # The common service flags, except that the monitor's --mode is observe|enforce: zenoh's is --zenoh-mode.
    p = _Parser(prog=prog, description=about, parents=[service_parser(prog, about)], conflict_handler="resolve")
    p.add_argument("--zenoh-mode", dest="zenoh_mode", choices=["client", "peer", "router"],
                   help="zenoh mode (default client)")
    p.add_argument("--mode", choices=["observe", "enforce"], help="observe: report only; enforce (default): latch "
                   "the e-stop on a violation, a collision or a lost/stale critical service")
    p.add_argument("--a", type=float, help="safe angular velocity a (rad/s), default π/6")
    p.add_argument("--tolerance", type=float, help="a sample violates when |θ̇| > a + tolerance (rad/s), default 0")
    p.add_argument("--critical", help="comma-separated critical services (default twin,controller; "
                   "also planner, reference, ultrasonics)")
    p.add_argument("--reset-sources", help="comma-separated EStop sources allowed to reset (default user)")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim",
                   help="wall: the run's clock is wall time, so run-clock deadlines advance without data")
    p.add_argument("--feedback", choices=["state", "camera"], default="state",
                   help="camera: the controller runs on state/estimate; watch its freshness (0.1 s) and how long "
                        "it is degraded")
    p.add_argument("--collisions", choices=["auto", "truth", "none"],
                   help="where collisions are seen: truth (a simulated plant: sim/truth expected, its loss reported), "
                        "none (the real robot: collisions are not observed, sim/truth ignored), auto (default: "
                        "sim/truth judged once it appears)")
    p.add_argument("--max-degraded", type=float, help="camera feedback: degraded estimate for longer than this "
                   "stops (s, default 2)")
    args = p.parse_args(argv)

    def csv(text):
        return None if text is None else [s.strip() for s in text.split(",") if s.strip()]

    params = load_params(core.MonitorParams, args.params, {
        "mode": args.mode, "a": args.a, "tolerance": args.tolerance, "critical": csv(args.critical),
        "reset_sources": csv(args.reset_sources), "max_degraded_s": args.max_degraded,
        "collisions": args.collisions})
    if args.feedback == "camera" and params.deadlines.state_estimate == 0:
        from dataclasses import replace

        params = replace(params, deadlines=replace(params.deadlines, state_estimate=0.1)).validate()
    conf = zenoh_config(args, mode=args.zenoh_mode)
    key = auth_key(args)
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, conf, log, auth_key=key) as node:
        mon = MonitorNode(node, params, args.clock)
        if key is None:
            log.warning("no deployment key (--auth-key): no reset and no 'done' can be verified; e-stops stay latched")
        mon.fetch_latched()
        mon.fetch_active()
        mon.fetch_gains()
        node.ready()
        log.info("mode %s: a=%.4f rad/s tolerance=%.4f critical=%s reset by %s collisions %s", params.mode, params.a,
                 params.tolerance, ",".join(params.critical), ",".join(params.reset_sources), params.collisions)
        mon.run(stop)
        node.state = "done"
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
