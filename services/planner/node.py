"""Planner node: `sense/ranges` + pose (`state/plant`, or `state/estimate` with camera feedback) + `plan/goal`
-> `plan/reference` at 20 Hz.

The algorithm is the planner core (fuzzy or APF, services/planner/select.py).
The node runs on the plant's clock: at every tick on its 50 ms grid (the
tick-grid rule, `services.common.ticks.TickGrid`) it takes the ranges stamped
for that tick (in sim lockstep it waits for them, bounded:
`services.runtime.lockstep.LockstepWait`), calls the core and publishes the
reference promising the next grid tick. Ranges older than `--ranges-timeout`
are stale: the core is given no ranges and brings the reference to rest (mode
"stop"), so the controller stops the robot. The goal comes from the scenario
unless a `plan/goal` message (latched) replaces it.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import replace

from schemas import Gains, Goal, PlantState, Ranges, Reference
from services.common.ticks import TickGrid
from services.common.timeouts import default_timeout
from services.runtime.lockstep import LockstepWait

from .select import PLANNERS, Planner

SERVICE = "planner"


class PlannerNode:
    def __init__(self, node, planner: Planner, goal, clock: str, period_s: float, ranges_timeout_s: float,
                 lockstep_timeout_s: float, state_key: str = "state/plant"):
        self.node, self.planner, self.goal, self.clock = node, planner, goal, clock
        self.grid = TickGrid.every(period_s)
        self.ranges_timeout_ns = round(ranges_timeout_s * 1e9)
        self.cond = threading.Condition()
        self.ranges: Ranges | None = None
        self.sonar = LockstepWait(node, self.cond, lockstep_timeout_s, sample="ranges for", source="ultrasonics",
                                  resumed="ranges")
        self.stale = False
        self.states: queue.Queue[PlantState] = queue.Queue()
        self.pub = node.publisher("plan/reference")
        node.subscribe(state_key, self.states.put)
        node.subscribe("sense/ranges", self.on_ranges)
        node.subscribe("plan/goal", self.on_goal)
        node.subscribe("control/gains", self.on_gains)

    def on_gains(self, msg: Gains) -> None:
        """Plan within the reference class the gains' certificate covers, so the two never disagree."""
        if msg.a_plan is None or msg.alpha_plan is None:
            return
        with self.cond:
            self.planner.params = replace(self.planner.params, a_plan=msg.a_plan, alpha_plan=msg.alpha_plan)
        self.node.event(f"a_plan {msg.a_plan:.4f} rad/s, alpha_plan {msg.alpha_plan:.3f} rad/s² from {msg.source}", 20)

    def on_ranges(self, msg: Ranges) -> None:
        with self.cond:
            if self.ranges is None or msg.stamp_ns > self.ranges.stamp_ns:
                self.ranges = msg
            self.cond.notify_all()

    def on_goal(self, msg: Goal) -> None:
        with self.cond:
            self.goal = (msg.x, msg.y, msg.tolerance)
        self.node.event(f"goal ({msg.x:.2f}, {msg.y:.2f}) ± {msg.tolerance:.2f} m", 20)

    def ranges_for(self, t: int) -> Ranges | None:
        """The newest ranges; in sim lockstep first wait (bounded) for those stamped t."""
        with self.cond:
            if self.clock == "sim":
                self.sonar.wait(lambda: self.ranges is not None and self.ranges.stamp_ns >= t, t)
            return self.ranges

    def answer(self, st: PlantState) -> None:
        t = st.stamp_ns
        if not self.grid.offer(t):
            return  # between grid ticks, or a re-sent state already answered
        r = self.ranges_for(t)
        fresh = r is not None and 0 <= t - r.stamp_ns <= self.ranges_timeout_ns
        if fresh == self.stale:
            self.stale = not fresh
            self.node.event(f"ranges {'stale' if self.stale else 'fresh again'} at t={t / 1e9:.3f} s"
                            + (": stopping the robot" if self.stale else ""))
            self.node.stale_events += self.stale
        with self.cond:
            goal = self.goal
        ranges = (r.d_left, r.d_front, r.d_right) if fresh else None
        out = self.planner.step((t - self.grid.t0) / 1e9, st.X, ranges, goal)
        self.pub.put(Reference(stamp_ns=t, Xd=tuple(map(float, out.Xd)), Xd_dot=tuple(map(float, out.Xd_dot)),
                               Xd_ddot=tuple(map(float, out.Xd_ddot)), mode=out.mode, next_ns=self.grid.next_ns,
                               source=f"planner:{self.planner.name}"))

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                st = self.states.get(timeout=0.2)
            except queue.Empty:
                continue
            self.answer(st)


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import load_params, service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from twin.catalog import UnknownScenario, resolve

    p = service_parser("cushion planner", "Obstacle-avoiding planner (fuzzy, Sec. III; or the APF baseline).")
    p.add_argument("--planner", choices=PLANNERS, default="fuzzy")
    p.add_argument("--scenario", help="take the goal (and speed) from this world scenario")
    p.add_argument("--goal", help="x,y[,tolerance] in m (overrides the scenario's)")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim")
    p.add_argument("--state-key", choices=["state/plant", "state/estimate"], default="state/plant",
                   help="pose source: the plant's state (default) or the estimator's (camera feedback)")
    p.add_argument("--period", type=float, default=0.05, help="reference period (s), default 0.05 (20 Hz)")
    p.add_argument("--ranges-timeout", type=float, default=0.25, help="ranges older than this are stale (s)")
    p.add_argument("--gains-wait", type=float, default=0.0,
                   help="wait this long (s) for latched control/gains and plan within its class (0 = don't)")
    p.add_argument("--lockstep-timeout", type=float, default=default_timeout(SERVICE),
                   help="sim: wall bound on waiting for ranges (s, default %(default)g); shorter than the "
                        "controller's wait")
    args = p.parse_args(argv)
    goal = None
    overrides = {}
    if args.scenario:
        try:
            spec = resolve(args.scenario)
        except UnknownScenario as exc:
            raise ConfigError(str(exc)) from None
        if spec.kind != "world":
            raise ConfigError(f"scenario {args.scenario!r} is a fixed path; the planner needs a world")
        sc = spec.source
        goal = (sc.goal[0], sc.goal[1], sc.goal_tolerance)
        overrides["speed"] = sc.speed
    if args.goal:
        try:
            vals = [float(v) for v in args.goal.split(",")]
        except ValueError:
            raise ConfigError(f"--goal expects x,y[,tolerance], got {args.goal!r}") from None
        if len(vals) not in (2, 3) or (len(vals) == 3 and not vals[2] > 0):
            raise ConfigError(f"--goal expects x,y[,tolerance>0], got {args.goal!r}")
        goal = (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.3)
    for name, v in (("--period", args.period), ("--ranges-timeout", args.ranges_timeout),
                    ("--lockstep-timeout", args.lockstep_timeout)):
        if not (v > 0):
            raise ConfigError(f"{name} must be positive, got {v:g}")
    if args.planner == "fuzzy":
        from .core import PlannerParams

        params = load_params(PlannerParams, args.params, overrides)
    else:
        from .apf import ApfParams

        params = load_params(ApfParams, args.params, {})
    try:
        planner = Planner(args.planner, params)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        pn = PlannerNode(node, planner, goal, args.clock, args.period, args.ranges_timeout, args.lockstep_timeout,
                         state_key=args.state_key)
        for g in node.get("plan/goal", timeout=0.5):  # a latched goal outranks the scenario's
            pn.on_goal(g)
        if args.gains_wait > 0:  # the certificate's reference class, before the first reference
            got = node.get("control/gains", timeout=args.gains_wait, wait=True)
            if not got:
                node.state = "fault"
                node.event(f"no control/gains within {args.gains_wait} s: not starting")
                return 1
            pn.on_gains(got[-1])
        node.ready()
        pn.run(stop)
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
