"""The plant twin node: subscribes `cmd/wheels` and `safety/estop`, publishes `state/plant` and `sim/truth`.

It presents the plant contract that the motor bridge presents too, so
nothing upstream knows which one it drives. Clocks (see the README, "Clocks"):

- sim: the twin owns time. Each tick it publishes the state stamped t and
  waits, bounded in wall time, for the command stamped t. A wait that runs
  out is a fault, logged and counted: the command source is then treated as
  lost (the watchdog zeroes the force once the last command is older than
  its deadline) and the twin stops waiting until commands come back. The
  loss of the commander's liveliness token ends the wait at once.
  With `--verdicts-from monitor` (an enforcing monitor in the stack) the tick
  also waits, bounded (`verdict_timeout_s`), for the monitor's verdict on the
  state it just published (`safety/verdict`, it travels while the controller
  computes), and an engaged e-stop in it is applied before integrating: a
  latch acts at the next tick, and e-stop runs are repeatable. A lost monitor
  (token gone, or a wait that ran out) is logged once and no longer waited for,
  so it cannot stall the run; its next verdict resumes the wait.
- wall: ticks on real time; the latest command is used, subject to the
  same watchdog.

E-stop: engaged by anyone; a reset is obeyed only with a valid, fresh tag
(the deployment key, `--auth-key`; `services.common.auth`) from an allowed
source, else refused and counted. The twin serves the e-stop it obeys on
`safety/estop` (a queryable), so the latch outlives any one process: a
monitor or controller started later finds it. At start it adopts an engaged
e-stop that anyone serves. With `--monitor-timeout S` (enforcing stacks) a
lost safety monitor is an e-stop too (`services.runtime.monitor_watch`): the
twin engages, publishes and serves it.

`--role active|standby` (wall clock only; `cushion run --standby`): the twin is one of two plants of a run
(`services.runtime.handover`, `cushion switch`). On standby it publishes no state and integrates nothing; it
keeps its e-stop latch, its diagnostics and its liveliness, and takes over from the pose it is handed.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from schemas import EStop, PlantState, SimTruth, Verdict, WheelForces
from services.common import auth
from services.runtime.lockstep import LockstepWait
from services.runtime.monitor_watch import MonitorWatch

from .catalog import UnknownScenario, resolve
from .plant import PlantCore, TwinParams

SERVICE = "twin"


class TwinNode:
    def __init__(self, node, core: PlantCore, clock: str, t_end_ns: int, commander: str = "controller", world=None,
                 load_at: tuple[int, float] | None = None, judge: str | None = None):
        self.node, self.core, self.clock, self.t_end_ns = node, core, clock, t_end_ns
        self.load_at = load_at
        self.world = world
        self.commander = commander
        self.cond = threading.Condition()
        self.cmds: dict[int, WheelForces] = {}
        self.latest: WheelForces | None = None
        self.commander_alive = False
        p = core.params  # the loss of the commander's token ends a wait at once (not before its first command)
        self.commands = LockstepWait(node, self.cond, p.lockstep_timeout_s, sample="command for tick",
                                     source="command source", resumed="commands", heartbeat_s=p.heartbeat_s,
                                     alive=lambda: self.commander_alive or self.core.cmd is None,
                                     not_alive="commander not alive")
        self.judge = judge if clock == "sim" else None  # whose per-state verdict each tick waits for
        self.verdicts: dict[int, Verdict] = {}
        self.verdicts_seen, self.judge_alive, self.verdict_estops = 0, False, 0
        self.verdict_wait = None
        if self.judge is not None:  # the judge's loss ends a wait at once (not before its first verdict)
            self.verdict_wait = LockstepWait(node, self.cond, p.verdict_timeout_s, sample="verdict on state",
                                             source=f"{self.judge} verdicts", resumed="verdicts",
                                             alive=lambda: self.judge_alive or self.verdicts_seen == 0,
                                             not_alive=f"{self.judge} not alive", progress=lambda: self.verdicts_seen)
            node.subscribe("safety/verdict", self.on_verdict, direct=True)  # hand-over only: see on_cmd
            node.watch_alive(self._on_judge_alive)
        self.pub = node.publisher("state/plant")
        self.truth_pub = node.publisher("sim/truth")
        # Hand-over only (under the short-held tick lock), so on zenoh's network thread: one thread wake-up less on
        # the lockstep's critical path each tick.
        node.subscribe("cmd/wheels", self.on_cmd, direct=True)
        node.subscribe("safety/estop", self.on_estop)
        node.watch_alive(self.on_alive)
        self.report = None
        self.fresh = auth.Freshness()
        self.watch: MonitorWatch | None = None
        self.finished = threading.Event()
        self.handover = None  # with --role: the handover endpoint (services.runtime.handover)
        self.last_state: PlantState | None = None
        self.published_ns = 0  # the newest state published: the diagnostics' stamp, so a "done" names the
        node.clock = lambda: self.published_ns  # last state the monitor can have seen (the run's end)

    # -- callbacks (zenoh threads): hand over, nothing else ------------------------------
    def on_cmd(self, msg: WheelForces) -> None:
        with self.cond:
            self.latest = msg
            if self.clock == "sim":
                self.cmds[msg.stamp_ns] = msg
                if len(self.cmds) > 64:  # late or duplicate commands must not pile up
                    for k in sorted(self.cmds)[:-32]:
                        del self.cmds[k]
            self.cond.notify_all()

    def on_verdict(self, msg: Verdict) -> None:
        if msg.source != self.judge:
            self.node.reject("safety/verdict", f"verdict from {msg.source!r}, not the judge {self.judge!r}")
            return
        with self.cond:
            self.verdicts[msg.stamp_ns] = msg
            self.verdicts_seen += 1
            if len(self.verdicts) > 64:  # verdicts on states no tick waits for any more must not pile up
                for k in sorted(self.verdicts)[:-32]:
                    del self.verdicts[k]
            self.cond.notify_all()

    def _on_judge_alive(self, service: str, alive: bool) -> None:
        if service != self.judge:
            return
        with self.cond:
            self.judge_alive = alive
            self.cond.notify_all()

    def on_estop(self, msg: EStop) -> None:
        """Hand the e-stop to the core's gate: engage from anyone, reset only with a valid, fresh tag from an
        allowed source (`GateParams.reset_sources`; a refused reset is counted); serve what is obeyed."""
        why = None
        with self.cond:
            was = self.core.estop_since_ns is not None
            if not msg.engaged:
                why = auth.check_reset(self.node.auth_key, self.node.robot, msg, self.fresh, self.core.t_ns)
            obeyed = self.core.set_estop(msg.engaged, msg.source, why is None)
        if not obeyed:
            allowed = sorted(self.core.gate.params.reset_sources)
            self.node.reject("safety/estop", f"reset from {msg.source!r} refused ({why or f'allowed: {allowed}'})")
            return
        if msg.engaged and was:
            return  # latched already (our own e-stop's echo, the monitor adopting it): keep serving the cause
        self.node.serve("safety/estop", msg)
        if not msg.engaged and self.watch is not None:
            self.watch.rearm()
        self.node.event(f"e-stop {'engaged' if msg.engaged else 'reset'} by {msg.source}: {msg.reason}")

    def on_monitor_lost(self, why: str) -> None:
        """A lost safety monitor: engage the e-stop, publish it (signed) and serve it."""
        with self.cond:
            was = self.core.estop_since_ns is not None
            self.core.set_estop(True, SERVICE)
            t = self.core.t_ns
        self.node.event(f"e-stop {'still engaged' if was else 'engaged'} at t={t / 1e9:.3f} s: {why}")
        self.node.extra["monitor_losses"] = float(self.watch.losses if self.watch else 1)
        if was:
            return  # stopped already: keep serving the e-stop's cause
        self.node.latch("safety/estop", EStop(stamp_ns=t, engaged=True, source=SERVICE, reason=why[:512]),
                        sign=self.node.sign_estop)

    def watch_monitor(self, bound_s: float, stop: threading.Event) -> None:
        """Watch the safety monitor (see services.runtime.monitor_watch) from a thread, every 20 ms of wall."""
        # The controller paces the lockstep to the monitor's status (bound_s); the twin runs a tick ahead of
        # it and sees the statuses by another path: 50 ms of run clock and 0.5 s of wall more before it judges.
        self.watch = MonitorWatch(self.node, bound_s, self.clock, self.on_monitor_lost, slack_s=0.5, lead_s=0.05)

        def loop() -> None:
            while not (stop.wait(0.02) or self.finished.is_set()):
                self.watch.check(self.core.t_ns)

        self.watch_thread = threading.Thread(target=loop, name="monitor-watch", daemon=True)

    def start_watch(self) -> None:
        if self.watch is not None:
            self.watch.arm(self.core.t_ns)
            self.watch_thread.start()

    def on_alive(self, service: str, alive: bool) -> None:
        if service != self.commander:
            return
        with self.cond:
            self.commander_alive = alive
            self.cond.notify_all()
        if not alive:
            self.node.event(f"commander {service!r} liveliness token vanished")

    # -- main loop -----------------------------------------------------------------------
    def publish_state(self) -> None:
        """In a world, the tick's `sim/truth` (what only a simulator knows), then its `state/plant` (what the
        hardware knows), both stamped t: a subscriber that needs the truth of a state has it when the state
        arrives. On a fixed path there is no world, so nothing the state does not say: no truth (it would cost
        a message per tick on every subscriber of the loop; eq28 on the sim clock ran ~40% longer with it)."""
        c, rep = self.core, self.report
        X, Xdot = tuple(map(float, c.X)), tuple(map(float, c.Xdot))
        if self.world is not None:
            clearance = float(self.world.clearance(float(c.X[0]), float(c.X[1])))
            self.truth_pub.put(SimTruth(stamp_ns=c.t_ns, X=X, Xdot=Xdot, clearance=clearance,
                                        collision=clearance <= 0.0, source="twin"))
        self.last_state = self.pub.put(PlantState(
            stamp_ns=c.t_ns, X=X, Xdot=Xdot,
            u_applied=tuple(map(float, rep.u_applied)) if rep else (0.0, 0.0, 0.0),
            saturated=bool(rep.saturated) if rep else False,
            cmd_stale=bool(rep.cmd_stale) if rep else False,
            estop=c.estop_since_ns is not None, wheel_speeds=tuple(map(float, c.wheel_speeds())), source="twin"))
        self.published_ns = c.t_ns

    # -- handover (--role) -------------------------------------------------------------------
    def enable_handover(self, active: bool) -> None:
        from services.runtime.handover import HandoverAgent

        def facts():
            with self.cond:
                return self.core.estop_since_ns is not None, self.last_state

        self.handover = HandoverAgent(self.node, "twin", active, facts, self._stand_down, self._take_over)

    def _stand_down(self) -> None:
        with self.cond:
            self.core.cmd, self.latest = None, None

    def _take_over(self, X, Xdot) -> None:
        """Start from the old plant's last state, under a latched e-stop (motion needs an authenticated reset)."""
        with self.cond:
            c = self.core
            c.X, c.Xdot = np.asarray(X, dtype=float), np.asarray(Xdot, dtype=float)
            c.cmd, self.latest, c.zero_since_ns = None, None, None
            if c.estop_since_ns is None:
                c.set_estop(True, "switch")

    def wait_command(self, stop: threading.Event) -> WheelForces | None:
        """Sim clock: the command stamped for this tick, waiting (bounded, heartbeat) unless the source is lost."""
        t = self.core.t_ns
        with self.cond:
            if self.commands.wait(lambda: t in self.cmds, t, stop=stop):
                return self.cmds.pop(t)
            return None

    def wait_verdict(self, stop: threading.Event) -> None:
        """Sim clock with a judge: its verdict on the state stamped now (bounded, unless the judge is lost); an
        engaged e-stop in it latches the plant's e-stop before this tick is integrated."""
        if self.verdict_wait is None:
            return
        c = self.core
        t = c.t_ns
        with self.cond:
            if not self.verdict_wait.wait(lambda: t in self.verdicts, t, stop=stop):
                return
            v = self.verdicts.pop(t)
            engage = v.engaged and c.estop_since_ns is None
            if engage:
                c.set_estop(True, v.source)  # engaging is obeyed from anyone; a verdict never resets
                self.verdict_estops += 1
        if engage:
            self.node.event(f"e-stop engaged by {v.source}'s verdict on the state t={t / 1e9:.3f} s, "
                            "applied from this tick")

    def run(self, stop: threading.Event) -> None:
        c = self.core
        period = 1.0 / c.params.control_hz
        t0_wall = time.monotonic()
        if self.clock == "wall":  # stamps are wall ns, on the tick schedule
            c.t_ns = time.time_ns()
            self.t_end_ns += c.t_ns
        t_start = c.t_ns
        if self.handover is not None:
            self.handover.start()
        while not stop.is_set():
            if self.handover is not None and not self.handover.tick():
                if c.t_ns >= self.t_end_ns:  # standby (wall clock): no state, no physics, no force
                    break
                with self.cond:
                    self.latest = None
                c.t_ns += c.params.dt_ns
                t0_wall += period
                time.sleep(max(0.0, t0_wall - time.monotonic()))
                continue
            self.publish_state()
            if c.t_ns >= self.t_end_ns:
                break
            if self.clock == "sim":
                msg = self.wait_command(stop)
                self.wait_verdict(stop)
            else:
                with self.cond:
                    msg, self.latest = self.latest, None
            if msg is not None:
                with self.cond:
                    c.command(msg.stamp_ns, (msg.f1, msg.f2, msg.f3), msg.mode)
            if self.load_at is not None and c.t_ns - t_start >= self.load_at[0]:
                c.set_load(self.load_at[1])
                self.node.event(f"true load {self.load_at[1]:g} kg from t={(c.t_ns - t_start) / 1e9:.3f} s", 20)
                self.load_at = None
            was_stale = self.report.cmd_stale if self.report else False
            self.report = c.step()
            if self.report.cmd_stale and not was_stale and c.cmd is not None:
                self.node.event(f"command stale at t={c.t_ns / 1e9:.3f} s: applying zero force, holding after "
                                f"{c.params.hold_after_s:g} s")
            first_stale = -1.0 if c.first_stale_ns is None else (c.first_stale_ns - t_start) / 1e9
            self.node.extra.update(saturated_steps=c.saturated_steps, stale_steps=c.stale_steps,
                                   hold_steps=c.hold_steps, lockstep_timeouts=self.commands.timeouts,
                                   first_stale_t_s=first_stale, motor_limited_steps=c.motor_limited_steps,
                                   max_rim_speed=c.max_rim_speed)
            if self.verdict_wait is not None:
                self.node.extra.update(verdict_timeouts=self.verdict_wait.timeouts, verdict_estops=self.verdict_estops)
            if self.clock == "wall":
                t0_wall += period
                time.sleep(max(0.0, t0_wall - time.monotonic()))


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node, wait_alive
    from services.runtime.config import auth_key, load_params, service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from services.runtime.monitor_watch import add_monitor_timeout

    p = service_parser("cushion twin", "The plant twin: eq. (1) with RK4, watchdog, e-stop, saturation.")
    p.add_argument("--scenario", default="eq28", help="scenario name or file (start pose and duration)")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim")
    p.add_argument("--load-kg", type=float, help="true user load m (kg), unknown to the controller")
    p.add_argument("--duration", type=float, help="run length (s, run clock); default: the scenario's")
    p.add_argument("--wait-for", default="controller", help="comma-separated services that must be alive first")
    p.add_argument("--commander", default="controller", help="service whose commands the twin waits for (sim)")
    p.add_argument("--verdicts-from", metavar="SERVICE", help="sim: also wait (bounded) for this enforcing monitor's "
                   "verdict on each state and obey an engaged e-stop from the next tick")
    p.add_argument("--start-timeout", type=float, default=60.0, help="bound on waiting for --wait-for (s)")
    p.add_argument("--load-at", metavar="T:KG", help="the true load becomes KG at run time T (s)")
    p.add_argument("--role", choices=["active", "standby"],
                   help="one of two plants of a run (wall clock; `cushion switch` hands over): active publishes "
                        "state/plant, standby publishes none and drives nothing until it takes over")
    add_monitor_timeout(p)
    args = p.parse_args(argv)
    if args.role is not None and args.clock != "wall":
        raise ConfigError("--role (a run with a standby plant) needs --clock wall: both plants keep real time")
    try:
        scenario = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    load = args.load_kg if args.load_kg is not None else (scenario.source.load_kg if scenario.kind == "world" else None)
    params = load_params(TwinParams, args.params, {"load_kg": load})
    X0, Xdot0 = scenario.X0, scenario.Xdot0
    duration = args.duration if args.duration is not None else scenario.duration_s
    if not (duration > 0):
        raise ConfigError(f"--duration must be positive, got {duration}")
    load_at = None
    if args.load_at:
        try:
            t_s, kg = (float(v) for v in args.load_at.split(":"))
        except ValueError:
            raise ConfigError(f"--load-at expects T:KG, got {args.load_at!r}") from None
        if not (t_s >= 0 and 0 <= kg <= 500):
            raise ConfigError(f"--load-at needs T >= 0 s and 0 <= KG <= 500 kg, got {args.load_at!r}")
        load_at = (round(t_s * 1e9), kg)
    key = auth_key(args)
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    core = PlantCore(params, np.asarray(X0), np.asarray(Xdot0))
    with Node(SERVICE, args.robot, zenoh_config(args), log, auth_key=key) as node:
        world = scenario.source.world() if scenario.kind == "world" else None
        twin = TwinNode(node, core, args.clock, round(duration * 1e9), args.commander, world, load_at,
                        args.verdicts_from)
        if args.monitor_timeout > 0:
            twin.watch_monitor(args.monitor_timeout, stop)
        if args.role is not None:
            twin.enable_handover(args.role == "active")
        for e in node.get("safety/estop", timeout=0.5):  # an e-stop engaged before we started still holds
            if e.engaged:  # (a served reset is history: whoever serves an engaged one wins)
                twin.on_estop(e)
        node.ready()
        want = [s for s in args.wait_for.split(",") if s]
        missing = wait_alive(node, want, args.start_timeout, stop)
        if missing and not stop.is_set():
            node.state = "fault"
            node.event(f"services not alive after {args.start_timeout} s: {', '.join(sorted(missing))}")
            return 1
        log.info("start: clock=%s load=%.1f kg duration=%.1f s", args.clock, params.load_kg, duration)
        twin.start_watch()
        try:
            twin.run(stop)
        finally:
            twin.finished.set()
        node.state = "done"
        node.publish_status()
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
