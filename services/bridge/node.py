"""The motor bridge node: the plant contract on the real robot (three ODrive axes over CANSimple).

Subscribes `cmd/wheels` and `safety/estop`, publishes `state/plant` (source "robot") at the control rate on the
wall clock, like the twin on `--clock wall`: X from the encoder odometry, Ẋ and `wheel_speeds` from the
encoder rim speeds, `u_applied` the forces whose torques went to the motors. What only a simulator knows (the
true pose, clearance, collision: `sim/truth`) the robot cannot measure; the deprecated PlantState fields
`clearance` and `collision` stay None / False. The core (`services.bridge.core`) arms the axes, runs the plant
gate and judges the axes; a fault it finds is published as an engaged `safety/estop` (source "bridge") with
its reason, so the controller stops under control and the monitor sees why. A dead bridge stops feeding the
axis watchdogs (every Set_Input_Torque feeds them), and the ODrives disarm by themselves. With
`--monitor-timeout S` (enforcing stacks) it watches the safety monitor as the controller does
(`services.runtime.monitor_watch`, wall clock): its token gone, or no `safety/status` for S s, is the bridge's
e-stop (latched, reason "monitor lost: ..."), a controlled stop through the gate, then IDLE.

`--role active|standby` (`cushion run --standby`, `services.runtime.handover`): one of two plants of a run. On
standby the bridge publishes no state, accepts no wheel force and sends no torque (the axes stay unarmed, IDLE),
and an e-stop reset does not arm them; it keeps reading the axes and answers its diagnostics. It takes over
from the pose it is handed (the odometry goes on from there) under a latched e-stop: the reset arms the axes.

`--can INTERFACE:CHANNEL`: `socketcan:can0` on the robot, `cushion_loopback:127.0.0.1:PORT` against the
simulated ODrive (`twin/odrive_node.py`).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from schemas import EStop, PlantState, WheelForces
from services.common import auth
from services.runtime.monitor_watch import MonitorWatch

from .core import BridgeCore, BridgeParams

SERVICE = "bridge"


class BridgeNode:
    def __init__(self, node, core: BridgeCore, bus, t_end_ns: int):
        self.node, self.core, self.bus, self.t_end_ns = node, core, bus, t_end_ns
        self.lock = threading.RLock()  # send() may report a bus error while the lock is held
        self.t_ns = time.time_ns()
        self.rearm = False
        self.fresh = auth.Freshness()  # the newest accepted reset stamp per source (replays refused)
        self.skipped = 0  # control periods skipped because the loop fell behind (wall clock)
        self.pub = node.publisher("state/plant")
        node.subscribe("cmd/wheels", self.on_cmd)
        node.subscribe("safety/estop", self.on_estop)
        self._state = core.state
        self.handover = None  # with --role: the handover endpoint (services.runtime.handover)
        self.last_state: PlantState | None = None
        # The diagnostics' stamp is the newest state published, so a "done" names the last state the monitor can
        # have seen (the run's end), as the twin's does; stamped 0 the monitor refused it and latched on the exit.
        node.clock = lambda: self.last_state.stamp_ns if self.last_state is not None else 0
        self.watch: MonitorWatch | None = None

    def watch_monitor(self, bound_s: float) -> None:
        """Treat a lost safety monitor as an e-stop (judged every period once the run starts)."""
        self.watch = MonitorWatch(self.node, bound_s, "wall", self.on_monitor_lost)

    def on_monitor_lost(self, why: str) -> None:
        with self.lock:
            self.core.monitor_lost(self.t_ns, why)  # published by the next period (pending_estop)
        self.node.extra["monitor_losses"] = float(self.watch.losses if self.watch else 1)

    # -- callbacks (zenoh threads): hand over to the core under the lock ------------------
    def on_cmd(self, msg: WheelForces) -> None:
        with self.lock:
            accepted = self.core.command(msg.stamp_ns, (msg.f1, msg.f2, msg.f3), msg.mode)
        if not accepted:
            n = self.core.counters["refused_forces"]
            if n <= 3 or n % 100 == 0:
                self.node.event(f"refused wheel forces #{n}: the axes are {self.core.state}, not armed")

    def on_estop(self, msg: EStop) -> None:
        """Engage from anyone; reset only with a valid, fresh tag from an allowed source (as the twin does)."""
        why = None
        with self.lock:
            if not msg.engaged:
                why = auth.check_reset(self.node.auth_key, self.node.robot, msg, self.fresh, self.t_ns)
            obeyed = self.core.set_estop(self.t_ns, msg.engaged, msg.source, why is None)
            if obeyed and not msg.engaged and self.core.state in ("estop", "fault") and not self.core.standby:
                self.rearm = True
            if obeyed and not msg.engaged and self.watch is not None:
                self.watch.rearm()
        if not obeyed:
            allowed = sorted(self.core.gate.params.reset_sources)
            self.node.reject("safety/estop", f"reset from {msg.source!r} refused ({why or f'allowed: {allowed}'})")
            return
        if msg.source != SERVICE:
            self.node.event(f"e-stop {'engaged' if msg.engaged else 'reset'} by {msg.source}: {msg.reason}")

    # -- CAN -----------------------------------------------------------------------------
    def send(self, frames) -> None:
        import can

        for f in frames:
            try:
                self.bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_remote_frame=f.rtr,
                                          is_extended_id=False, dlc=0 if f.rtr else len(f.data)))
            except can.CanError as exc:
                with self.lock:
                    self.core.bus_error(self.t_ns, f"send failed: {exc}")
                return

    def drain(self) -> None:
        """Hand every frame waiting on the bus to the core (stamped with this tick's time)."""
        import can

        while True:
            try:
                m = self.bus.recv(0.0)
            except can.CanError as exc:
                with self.lock:
                    self.core.bus_error(self.t_ns, f"receive failed: {exc}")
                return
            if m is None:
                return
            with self.lock:
                self.core.on_frame(self.t_ns, m.arbitration_id, bytes(m.data), m.is_remote_frame, m.is_error_frame,
                                   m.is_extended_id)

    # -- handover (--role) -------------------------------------------------------------------
    def enable_handover(self, active: bool) -> None:
        from services.runtime.handover import HandoverAgent

        def facts():
            with self.lock:
                return self.core.estop_since_ns is not None, self.last_state

        self.core.standby = not active
        self.handover = HandoverAgent(self.node, "robot", active, facts, self._stand_down, self._take_over)

    def _stand_down(self) -> None:
        with self.lock:
            self.core.standby, self.rearm, self.core.cmd = True, False, None
            frames = [] if self.core.disarmed else self.core.disarm()
        self.send(frames)  # every axis IDLE

    def _take_over(self, X, Xdot) -> None:  # noqa: ARG002 - the encoders say how fast the robot goes
        """Start the odometry from the old plant's last pose, under a latched e-stop: the reset arms the axes."""
        with self.lock:
            c = self.core
            c.X = np.asarray(X, dtype=float).copy()
            c.standby, c.cmd = False, None
            c.set_estop(self.t_ns, True, "switch")

    # -- the loop --------------------------------------------------------------------------
    def step(self) -> None:
        """One period: frames in, the monitor judged, the core's step, torques out, state out, faults reported."""
        publish = self.handover is None or self.handover.tick()
        self.drain()
        if self.watch is not None:
            self.watch.check(None)
        with self.lock:
            if self.rearm:
                self.rearm = False
                self.send(self.core.arm(self.t_ns))
                self.node.event("e-stop reset: re-arming the axes", 20)
            frames, rep = self.core.step(self.t_ns)
            c = self.core
            X, Xdot, w = c.X.copy(), c.Xdot(), c.rim_speeds()
            estop = c.estop_since_ns is not None
            pending, c.pending_estop = c.pending_estop, None
        self.send(frames)
        if publish:
            self.last_state = self.pub.put(PlantState(
                stamp_ns=self.t_ns, X=tuple(map(float, X)), Xdot=tuple(map(float, Xdot)),
                u_applied=tuple(map(float, rep.u_applied)), saturated=bool(rep.saturated),
                cmd_stale=bool(rep.cmd_stale), estop=estop, collision=False, clearance=None,
                wheel_speeds=tuple(map(float, w)), source="robot"))
        if pending is not None:
            self.node.event(f"{'fault, ' if c.state == 'fault' else ''}e-stop: {pending}")
            self.node.latch("safety/estop", EStop(stamp_ns=self.t_ns, engaged=True, reason=pending[:512],
                                                  source=SERVICE))
        if c.state != self._state:
            self.node.event(f"axes {self._state} -> {c.state}" + (f" ({c.reason})" if c.reason else ""), 20)
            self._state = c.state
        self.node.extra.update({k: float(v) for k, v in c.counters.items()},
                               armed=float(c.state == "armed"), disarmed=float(c.disarmed))

    def run(self, stop: threading.Event) -> bool:
        """Arm the axes and run to the end on the wall clock; False if arming failed.

        States are published from the first period on, as the twin's are (the reference's clock starts with
        them), while the axes arm; wheel forces are refused, and counted, until every axis is armed. Under an
        e-stop engaged before the start the axes stay unarmed until it is reset."""
        period = self.core.params.dt_ns / 1e9
        self.t_ns = time.time_ns()
        t_end = self.t_ns + self.t_end_ns
        if self.handover is not None:
            self.handover.start()
        if self.watch is not None:
            self.watch.arm()
        with self.lock:
            if self.core.standby:
                self.node.event("standby: the axes stay unarmed until this plant takes over", 20)
            elif self.core.estop_since_ns is None:
                self.send(self.core.arm(self.t_ns))
            else:
                self.node.event("e-stop engaged before the start: the axes stay unarmed until it is reset")
        wall = time.monotonic()
        while not stop.is_set():
            was = self.core.state
            self.step()
            if was == "arming" and self.core.state == "fault" and self.core.disarmed:
                return False  # arming failed: the motors never moved, the run cannot go on
            if self.t_ns >= t_end:
                break
            self.t_ns += self.core.params.dt_ns
            wall += period
            late = time.monotonic() - wall
            if late > 2 * period:  # fell behind: skip the missed periods, so stamps and frame ages keep real time
                n = int(late / period)
                self.t_ns += n * self.core.params.dt_ns
                wall += n * period
                self.skipped += n
                self.node.extra["skipped_periods"] = float(self.skipped)
            time.sleep(max(0.0, wall - time.monotonic()))
        return True

    def finish(self) -> None:
        """The run is over: the axes go IDLE."""
        with self.lock:
            frames = [] if self.core.disarmed else self.core.disarm()
        self.send(frames)


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node, wait_alive
    from services.runtime.canlink import open_bus
    from services.runtime.config import auth_key, load_params, service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from services.runtime.monitor_watch import add_monitor_timeout
    from twin.catalog import UnknownScenario, resolve

    p = service_parser("cushion bridge", "The motor bridge: three ODrive axes (CANSimple, firmware 0.6.10) "
                                         "behind the plant contract.")
    p.add_argument("--can", default="socketcan:can0", metavar="INTERFACE:CHANNEL",
                   help="the CAN bus: socketcan:can0 (the robot) or cushion_loopback:127.0.0.1:PORT (the simulated "
                        "ODrive)")
    p.add_argument("--scenario", default="eq28", help="scenario name or file: the start pose and the run length")
    p.add_argument("--duration", type=float, help="run length (s, wall); default: the scenario's")
    p.add_argument("--wait-for", default="controller", help="comma-separated services that must be alive first")
    p.add_argument("--start-timeout", type=float, default=60.0, help="bound on waiting for --wait-for (s)")
    p.add_argument("--role", choices=["active", "standby"],
                   help="one of two plants of a run (`cushion switch` hands over): active publishes state/plant, "
                        "standby publishes none and keeps the axes unarmed until it takes over")
    add_monitor_timeout(p, "silent for S s of wall time")
    args = p.parse_args(argv)
    try:
        scenario = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    params = load_params(BridgeParams, args.params)
    duration = args.duration if args.duration is not None else scenario.duration_s
    if not (duration > 0):
        raise ConfigError(f"--duration must be positive, got {duration}")
    key = auth_key(args)
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    bus = open_bus(args.can)
    try:
        core = BridgeCore(params, np.asarray(scenario.X0, dtype=float))
        with Node(SERVICE, args.robot, zenoh_config(args), log, auth_key=key) as node:
            bridge = BridgeNode(node, core, bus, round(duration * 1e9))
            if args.role is not None:
                bridge.enable_handover(args.role == "active")
            if args.monitor_timeout > 0:
                bridge.watch_monitor(args.monitor_timeout)
            for e in node.get("safety/estop", timeout=0.5):  # an e-stop engaged before we started still holds
                bridge.on_estop(e)
            node.ready()
            missing = wait_alive(node, [s for s in args.wait_for.split(",") if s], args.start_timeout, stop)
            if missing and not stop.is_set():
                node.state = "fault"
                node.event(f"services not alive after {args.start_timeout} s: {', '.join(sorted(missing))}")
                return 1
            log.info("start: %s, nodes %s, duration %.1f s", args.can, params.node_ids, duration)
            try:
                ok = bridge.run(stop)
            finally:
                bridge.finish()
            node.state = "done" if ok else "fault"
            node.publish_status()
            if not ok:
                return 1
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
