"""Controller node: `state/plant` (or `state/estimate`) + `plan/reference` (+ `safety/estop`) -> `cmd/wheels`.

`--state-key state/estimate` closes the loop through the camera and the estimator instead of the
plant's true state; both messages carry X, Xdot and the tick's stamp, and the node treats them alike.

The algorithm is `services.controller.core`; this node only moves messages
between the bus and the core. Callbacks run on zenoh threads and only hand
over; every plant state is answered with one command stamped for the same
tick: on the wall clock by the main loop (which also brings the robot to a
stop when states stop coming); on the sim clock, once the node has started
(a latched e-stop adopted), at once on the state subscriber's own zenoh
thread (each subscriber has its own, so the waits below do not hold up the
reference, e-stop or monitor callbacks; the twin sends the next state only
once this one is answered, so states never queue; and a hand-over to the
main thread would cost a thread wake-up per tick on the lockstep's critical
path). In sim lockstep, before answering the tick at which the
reference source promised its next sample, the node waits (bounded) for
that sample, so no result depends on which process ran first. A wait that
runs out is logged and counted, the reference is then treated as lost and
the core's staleness deadline brings the robot to a controlled stop
(`services.runtime.lockstep.LockstepWait`; its bound, 2 s by default, nests
between the monitor's and the twin's, see `services.common.timeouts.WAITS`).

E-stop: engaged by anyone; a reset is obeyed only with a valid, fresh tag (the
deployment key, `--auth-key`; `services.common.auth`) from one of the plant
gate's reset sources, else refused and counted. The controller serves the
e-stop it obeys on `safety/estop` (a queryable), and at start adopts an
engaged one that anyone serves, so a controller started after an e-stop
starts stopped. With `--monitor-timeout S` (enforcing stacks) a lost safety
monitor is an e-stop (`services.runtime.monitor_watch`); on the sim clock the
controller first waits, at most MONITOR_WAIT_S of wall time, for the
monitor's status to come within S of the tick, so the lockstep never runs
ahead of the monitor (that wait follows the reference wait: 2 s + 1 s stays
under the twin's 4 s wait for the command, `services.common.timeouts.WAITS`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import replace

import msgspec
import numpy as np

from schemas import EStop, Gains, Load, PlantState, Reference, WheelForces
from services.common import auth
from services.common.gains import GAIN_PRESETS
from services.common.gains import Gains as GainSet
from services.common.gate import RESET_SOURCES
from services.common.reference import RefSample
from services.common.stamps import STATE_HORIZON_S, state_rejection
from services.common.timeouts import default_timeout
from services.gains.verify import GainRequirements, check_gains
from services.runtime.lockstep import LockstepWait
from services.runtime.monitor_watch import MonitorWatch

from . import core

SERVICE = "controller"
#: Received gain sets that may wait for their certificate check (more are refused, counted).
GAINS_INBOX = 16
MONITOR_WAIT_S = 1.0  # sim: wall bound on waiting for the monitor's status to catch up with a tick


def ref_sample(msg: Reference) -> RefSample:
    return RefSample(msg.stamp_ns, msg.Xd, msg.Xd_dot, msg.Xd_ddot, msg.next_ns, msg.mode)


class ControllerNode:
    def __init__(self, node, params: core.ControllerParams, clock: str, lockstep_timeout_s: float,
                 blend_s: float = 0.5, follow_gains: bool = True, state_key: str = "state/plant"):
        self.node, self.params, self.clock = node, params, clock
        self.blend_s = blend_s
        self.pending_gains: Gains | None = None
        # What received gains must be certified for: our model, m_nom, f_max and the loads we were told.
        self.requirements = GainRequirements(plant=params.nominal_plant, m_nom=float(params.m_nom),
                                             loads=tuple(map(float, params.load_range)),
                                             f_max=float(params.f_max)).validate()
        self.loads = self.requirements.loads
        self._checked: tuple[Gains, tuple[float, float], list[str]] | None = None
        self.state = core.ControllerState()
        self.states: queue.Queue[PlantState] = queue.Queue()
        self.cond = threading.Condition()
        self.ref: RefSample | None = None
        self.reference = LockstepWait(node, self.cond, lockstep_timeout_s, sample="reference for",
                                      source="reference source", resumed="reference")
        self.estop = False
        self.fresh = auth.Freshness()
        self.t_ns: int | None = None  # the newest state's stamp: this node's clock
        self.watch: MonitorWatch | None = None
        self.answered: dict[int, WheelForces] = {}
        self.state_key, self.last_answered_ns = state_key, None  # newest state answered (ns): see answer()
        self.pub = node.publisher("cmd/wheels")
        # Sim clock: states are answered on the subscriber's thread once run() has started (after an e-stop
        # latched on the bus has been adopted); the ones before wait in `states` and run() answers them first.
        self._direct = False
        self._direct_lock = threading.Lock()
        node.subscribe(state_key, self.on_state if clock == "sim" else self.states.put)
        node.subscribe("plan/reference", self.on_ref)
        node.subscribe("safety/estop", self.on_estop)
        # Received gains are checked on their own thread, so no number of them delays a command; every
        # one is checked (none is overwritten unchecked: a forged set must not hide a genuine one).
        self.gains_inbox: queue.Queue[Gains] = queue.Queue(maxsize=GAINS_INBOX)
        if follow_gains:
            threading.Thread(target=self._screen_loop, name="gains-check", daemon=True).start()
            node.subscribe("control/gains", self.on_gains)
            node.subscribe("control/load", self.on_load)

    def on_gains(self, msg: Gains) -> None:
        try:
            self.gains_inbox.put_nowait(msg)
        except queue.Full:
            self.node.reject("control/gains", f"more than {GAINS_INBOX} gain sets waiting for their check: dropped")

    def _screen_loop(self) -> None:
        while True:
            msg = self.gains_inbox.get()
            try:
                self.screen(msg)
            except Exception as exc:  # noqa: BLE001 - a check that raises refuses the set, the thread lives on
                self.node.reject("control/gains", f"gains check failed: {exc!r}")
                self.node.log.exception("gains check failed")

    def screen(self, msg: Gains) -> bool:
        """Check received gains; a certified set becomes the pending switch, any other is refused."""
        failures = self.verify(msg)
        if failures:
            self.refuse(msg, failures)
            return False
        with self.cond:
            self.pending_gains = msg
        return True

    def on_load(self, msg: Load) -> None:
        """A load report: gains adopted from now on must be certified for it (the interval, or the point)."""
        loads = (msg.m_min, msg.m_max) if msg.m_min is not None and msg.m_max is not None else (msg.m, msg.m)
        if loads[0] > loads[1]:
            self.node.reject("control/load", f"empty load interval {loads} kg")
            return
        with self.cond:
            self.loads = (float(loads[0]), float(loads[1]))

    def verify(self, msg: Gains) -> list[str]:
        """Re-check the certificate of received gains (services/gains/verify.py); the failed items."""
        with self.cond:
            loads = self.loads
        if self._checked is not None and self._checked[:2] == (msg, loads):
            return self._checked[2]  # the same message again (a flood): the same verdict, without the eigenvalues
        failures = check_gains(msg, self.requirements.for_loads(loads))
        self._checked = (msg, loads, failures)
        return failures

    def refuse(self, msg: Gains, failures: list[str], keeping: str | None = None) -> None:
        """Count and log refused gains; the previous good gains stay."""
        keeping = keeping or f"keeping {(self.state.gains or self.params.gains).source!r}"
        more = f" (+{len(failures) - 1} more: {'; '.join(failures[1:3])})" if len(failures) > 1 else ""
        self.node.extra["gains_refused"] = self.node.extra.get("gains_refused", 0) + 1
        self.node.reject("control/gains", f"uncertified gains from {msg.source!r} Kp={msg.kp} Kd={msg.kd} refused, "
                         f"{keeping}: {failures[0]}{more}")
        self.node.publish_status()

    def first_gains(self, timeout_s: float) -> Gains | None:
        """The newest latched gains whose certificate checks out, waiting up to timeout_s (wall s) for one.

        Every answer is checked: any session may answer the query, so an uncertified set is refused
        (counted once) and the wait goes on for a certified one.
        """
        deadline = time.monotonic() + timeout_s
        refused: set[bytes] = set()
        while (left := deadline - time.monotonic()) > 0:
            good = None
            for g in self.node.get("control/gains", timeout=min(left, 1.0), wait=True):
                failures = self.verify(g)
                if not failures:
                    good = g
                elif (key := msgspec.json.encode(g)) not in refused:
                    refused.add(key)
                    self.refuse(g, failures, keeping="not starting on them")
            if good is not None:
                return good
            time.sleep(min(0.2, max(deadline - time.monotonic(), 0.0)))  # only refused answers: ask again later
        return None

    def report_gains(self, g: GainSet, received: bool) -> None:
        """The gains in use, in the diagnostics: the monitor judges them independently."""
        for i, axis in enumerate(("x", "y", "theta")):
            self.node.extra[f"gain_kp_{axis}"] = g.kp[i]
            self.node.extra[f"gain_kd_{axis}"] = g.kd[i]
        self.node.extra["gains_received"] = 1.0 if received else 0.0

    def adopt(self, msg: Gains, t_ns: int) -> None:
        """Switch to screened gains (their certificate checked out), blended over blend_s (bumpless)."""
        try:
            g = GainSet(kp=msg.kp, kd=msg.kd, source=msg.source)
            self.state = core.switch_gains(self.state, g, t_ns, self.params, self.blend_s)
        except ValueError as exc:
            self.node.reject("control/gains", f"gains refused: {exc}")
            return
        bound = "none" if msg.certified_bound is None else f"{msg.certified_bound:.3f} rad/s"
        self.node.event(f"gains from {msg.source} at t={t_ns / 1e9:.3f} s: Kp={msg.kp} Kd={msg.kd} "
                        f"(certified |θ̇| ≤ {bound}, {msg.status})", logging.INFO)
        self.node.extra["gain_switches"] = self.state.gain_switches
        self.report_gains(g, received=True)
        self.node.publish_status()

    def on_ref(self, msg: Reference) -> None:
        sample = ref_sample(msg)
        with self.cond:
            if core.accept_reference(self.ref, sample, self.state.est_ns, self.params, self.node.reject):
                self.ref = sample
            self.cond.notify_all()

    def on_estop(self, msg: EStop) -> None:
        """Engage from anyone; reset only with a valid, fresh tag from an allowed source (a refused reset is
        counted); serve the e-stop obeyed."""
        if not msg.engaged:
            if msg.source not in RESET_SOURCES:
                why = f"allowed: {list(RESET_SOURCES)}"
            else:
                with self.cond:
                    why = auth.check_reset(self.node.auth_key, self.node.robot, msg, self.fresh, self.t_ns)
            if why is not None:
                self.node.reject("safety/estop", f"reset from {msg.source!r} refused ({why})")
                return
        with self.cond:
            was = self.estop
            if msg.engaged:
                self.estop = True
            else:
                self.estop = False
                self.state = core.reset_estop(self.state)
        if msg.engaged and was:
            return  # engaged again (the monitor adopting it): keep serving the cause
        self.node.serve("safety/estop", msg)
        if not msg.engaged and self.watch is not None:
            self.watch.rearm()
        self.node.event(f"e-stop {'engaged' if msg.engaged else 'reset'} by {msg.source}: {msg.reason}")

    def watch_monitor(self, bound_s: float) -> None:
        """Treat a lost safety monitor as an e-stop (see services.runtime.monitor_watch)."""
        self.watch = MonitorWatch(self.node, bound_s, self.clock, self.on_monitor_lost)

    def on_monitor_lost(self, why: str) -> None:
        with self.cond:
            was, self.estop = self.estop, True
            t = self.t_ns or 0
        self.node.event(f"e-stop {'still engaged' if was else 'engaged'} at t={t / 1e9:.3f} s: {why}")
        self.node.extra["monitor_losses"] = float(self.watch.losses if self.watch else 1)
        if was:
            return  # stopped already: keep serving the e-stop's cause
        self.node.serve("safety/estop", self.node.sign_estop(EStop(stamp_ns=t, engaged=True, source=SERVICE,
                                                                    reason=why[:512])))

    def reference_for(self, t_ns: int) -> RefSample | None:
        """Sim lockstep: the reference valid at t_ns, waiting (bounded) for a promised sample."""
        def due() -> bool:
            r = self.ref
            return r is None or (r.stamp_ns < t_ns and 0 < r.next_ns <= t_ns)

        with self.cond:
            if self.clock == "sim":
                self.reference.wait(lambda: not due(), t_ns)
            return self.ref

    def answer(self, st: PlantState) -> None:
        t = st.stamp_ns
        if t in self.answered:  # the twin re-sent a state it is still waiting on
            self.pub.put(self.answered[t])
            return
        # One state stamped far ahead must not be answered: in sim lockstep the node would wait (its
        # lockstep bound, 2 s of wall time) for a reference at that stamp and stall the loop.
        last = self.last_answered_ns
        why = state_rejection(t, last, self.clock, time.time_ns(), STATE_HORIZON_S)
        if why is not None:
            self.node.reject(self.state_key, why)
            return
        self.last_answered_ns = t if last is None else max(last, t)
        with self.cond:
            self.t_ns = t if self.t_ns is None else max(self.t_ns, t)
        ref = self.reference_for(t)
        if self.watch is not None:
            if self.clock == "sim":
                self.watch.wait_fresh(t, MONITOR_WAIT_S)
            else:
                self.watch.check(t)
        with self.cond:
            estop = self.estop
            pending, self.pending_gains = self.pending_gains, None
        if pending is not None:
            self.adopt(pending, t)
        prev = self.state.mode
        self.state, u, mode = core.step(self.state, t, np.array(st.X), np.array(st.Xdot), ref, estop, self.params)
        self.publish(t, u, mode, prev)

    def publish(self, t: int, u, mode: str, prev: str) -> None:
        msg = self.pub.put(WheelForces(stamp_ns=t, f1=float(u[0]), f2=float(u[1]), f3=float(u[2]), mode=mode))
        self.answered = {t: msg}
        if mode != prev:
            self.node.event(f"mode {prev} -> {mode} at t={t / 1e9:.3f} s", logging.INFO)
            self.node.extra["mode_changes"] = self.node.extra.get("mode_changes", 0) + 1

    def on_state(self, st: PlantState) -> None:
        """Sim clock: answer on the state subscriber's thread, or leave the state for run() if it has not started."""
        if not self._direct:
            with self._direct_lock:
                if not self._direct:
                    self.states.put(st)
                    return
        self.answer(st)

    def run(self, stop: threading.Event) -> None:
        if self.clock == "sim":  # the state subscriber answers (see the module docstring), from now on
            with self._direct_lock:  # what came before start-up ended first, in order; new states wait for it
                while not self.states.empty():
                    self.answer(self.states.get_nowait())
                self._direct = True
            stop.wait()
            return
        timeout = self.params.state_timeout_s
        while not stop.is_set():
            try:
                st = self.states.get(timeout=timeout)
            except queue.Empty:
                if self.state.last_state_ns is not None:
                    # No fresh state: controlled stop on the dead-reckoned estimate.
                    prev = self.state.mode
                    with self.cond:
                        estop = self.estop
                    t = time.time_ns()
                    if self.watch is not None and self.watch.check(t) is not None:
                        estop = True
                    self.state, u, mode = core.stale_state_step(self.state, t, estop, self.params)
                    self.publish(t, u, mode, prev)
                continue
            self.answer(st)


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import auth_key, load_params, service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from services.runtime.monitor_watch import add_monitor_timeout

    p = service_parser("cushion controller", "Computed-torque controller, eq. (6) of Sun & Yu.")
    p.add_argument("--gains", help="gain preset (" + ", ".join(GAIN_PRESETS) + ") or `lmi`: wait for the "
                   "gain manager's latched control/gains and follow its updates")
    p.add_argument("--gains-timeout", type=float, default=60.0, help="lmi: bound on waiting for the first gains (s)")
    p.add_argument("--blend", type=float, default=0.5, help="gain switch blend time (s), bumpless transfer")
    p.add_argument("--m-nom", type=float, help="load the controller assumes (kg), default 60")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim")
    p.add_argument("--state-key", choices=["state/plant", "state/estimate"], default="state/plant",
                   help="feedback: the plant's state (default) or the estimator's (camera)")
    p.add_argument("--lockstep-timeout", type=float, default=default_timeout(SERVICE),
                   help="sim: wall bound on waiting for a reference (s, default %(default)g)")
    add_monitor_timeout(p)
    args = p.parse_args(argv)
    params = load_params(core.ControllerParams, args.params, {"m_nom": args.m_nom})
    if args.gains is not None and args.gains != "lmi":
        if args.gains not in GAIN_PRESETS:
            raise ConfigError(f"unknown gain preset {args.gains!r} (known: {', '.join(GAIN_PRESETS)}, lmi)")
        params = replace(params, gains=GAIN_PRESETS[args.gains])
    if not (0 <= args.blend <= 10):
        raise ConfigError(f"--blend must be in [0, 10] s, got {args.blend:g}")
    if not (args.lockstep_timeout > 0):
        raise ConfigError("--lockstep-timeout must be positive")
    key = auth_key(args)
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log, auth_key=key) as node:
        lmi = args.gains == "lmi"
        ctl = ControllerNode(node, params, args.clock, args.lockstep_timeout, args.blend, follow_gains=lmi,
                             state_key=args.state_key)
        if lmi:
            g = ctl.first_gains(args.gains_timeout)
            if g is None:
                node.state = "fault"
                node.event(f"no certified gains on control/gains within {args.gains_timeout} s: not starting")
                return 1
            params = replace(params, gains=GainSet(kp=g.kp, kd=g.kd, source=g.source).validate())
            ctl.params = params
            ctl.pending_gains = None  # the latched value is the starting set, not a switch
            node.event(f"starting with gains from {g.source}: certified |θ̇| ≤ {g.certified_bound}", logging.INFO)
        ctl.report_gains(params.gains, received=lmi)
        if args.monitor_timeout > 0:
            ctl.watch_monitor(args.monitor_timeout)
        for e in node.get("safety/estop", timeout=0.5):  # an e-stop engaged before we started still holds
            if e.engaged:  # (a served reset is history: whoever serves an engaged one wins)
                ctl.on_estop(e)
        node.ready()
        if ctl.watch is not None:
            ctl.watch.arm()
        log.info("gains %s: Kp=%s Kd=%s, m_nom=%.1f kg", args.gains or "config", params.gains.kp, params.gains.kd,
                 params.m_nom)
        ctl.run(stop)
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
