"""The simulated ODrive node: three axes (`twin/odrive_sim.py`) on a python-can bus, the motor bridge's test peer.

It opens the CAN link first (`--can cushion_loopback:127.0.0.1:PORT`: it hosts the loopback channel, so it
starts before the bridge), runs the axes and the physics on the wall clock in 1 ms steps, and publishes what
only a simulator knows on `sim/truth` (100 Hz: the true X, Ẋ, the world's clearance and collision, the axis
states, the watchdog expiries). Its diagnostics (`diag/odrive`) carry the watchdog's trips: for each axis
`watchdog_trip_after_s_<i>`, how long after the axis's last fed frame the watchdog disarmed it; they are stamped
on the wall clock (ns, as the bridge's states), and an injected fault is published the moment it fires, as an
event naming it (`fault injected: KIND on axis N`; `faults_fired` counts them), so its stamp times the bridge's
reaction. Like an ODrive configured for 11-bit ids it ignores extended-id frames.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from schemas import SimTruth

from .catalog import UnknownScenario, resolve
from .odrive_sim import Fault, ODriveSim, ODriveSimParams

SERVICE = "odrive"
STEP_S = 0.001
TRUTH_PERIOD_S = 0.01


class ODriveNode:
    def __init__(self, node, sim: ODriveSim, bus, world=None):
        self.node, self.sim, self.bus, self.world = node, sim, bus, world
        self.pub = node.publisher("sim/truth")

    def _send(self, frames, error: bool = False) -> None:
        import can

        for f in frames:
            try:
                self.bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_remote_frame=f.rtr,
                                          is_error_frame=error, is_extended_id=False,
                                          dlc=0 if f.rtr else len(f.data)))
            except can.CanError:
                self.sim.counters["send_errors"] = self.sim.counters.get("send_errors", 0) + 1

    def publish_truth(self, stamp_ns: int) -> None:
        s = self.sim
        clearance, collision = None, False
        if self.world is not None:
            clearance = float(self.world.clearance(float(s.X[0]), float(s.X[1])))
            collision = clearance <= 0.0
        self.pub.put(SimTruth(stamp_ns=stamp_ns, X=tuple(map(float, s.X)), Xdot=tuple(map(float, s.Xdot)),
                              clearance=clearance, collision=collision, source="odrive",
                              axis_states=tuple(a.state for a in s.axes),
                              watchdog_trips=sum(a.watchdog_trips for a in s.axes),
                              stalled=tuple(i in s.stalled for i in range(3))))

    def run(self, stop: threading.Event) -> None:
        s = self.sim
        t0 = time.monotonic()
        next_truth = 0.0
        last_fed_ns = [0, 0, 0]
        fired = 0
        while not stop.is_set():
            now = time.monotonic() - t0
            while (m := self.bus.recv(0.0)) is not None:
                if m.is_error_frame or m.is_extended_id:
                    continue
                self._send(s.on_frame(m.arbitration_id, bytes(m.data), m.is_remote_frame, round(now * 1e9)))
            fed = [a.fed_ns for a in s.axes]
            frames, errors = s.advance(round(now * 1e9))
            while fired < len(s.fired):  # stamped (wall clock) before the frames that show it go out
                f, _ = s.fired[fired]
                fired += 1
                self.node.extra["faults_fired"] = float(fired)
                self.node.event(f"fault injected: {f.kind}" + ("" if f.kind in ("bus-off", "drop") else
                                                              f" on axis {f.axis}"))
                self.node.publish_status()
            self._send(errors, error=True)
            self._send(frames)
            for i, a in enumerate(s.axes):
                if a.watchdog_trip_ns is not None and a.watchdog_trip_ns > last_fed_ns[i]:
                    after = (a.watchdog_trip_ns - fed[i]) / 1e9
                    self.node.extra[f"watchdog_trip_after_s_{i + 1}"] = after
                    self.node.event(f"axis {i + 1} (node {a.node_id}): watchdog expired {after:.3f} s after its last "
                                    "frame: IDLE, WATCHDOG_TIMER_EXPIRED")
                    last_fed_ns[i] = a.watchdog_trip_ns
                    self.node.publish_status()
            if now >= next_truth:
                next_truth += TRUTH_PERIOD_S
                self.publish_truth(time.time_ns())
                self.node.extra.update({k: float(v) for k, v in s.counters.items()},
                                       started=float(s.started),
                                       **{f"axis_state_{i + 1}": float(a.state) for i, a in enumerate(s.axes)})
            time.sleep(max(0.0, STEP_S - (time.monotonic() - t0 - now)))


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.canlink import open_bus
    from services.runtime.config import load_params, service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError

    p = service_parser("cushion odrive-sim", "A simulated ODrive (CANSimple, firmware 0.6.10): three axes "
                                             "driving the twin's dynamics, the motor bridge's test peer.")
    p.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                   help="the CAN bus, e.g. cushion_loopback:127.0.0.1:PORT")
    p.add_argument("--scenario", default="eq28", help="scenario name or file (the start pose, the world)")
    p.add_argument("--load-kg", type=float, help="true user load m (kg)")
    p.add_argument("--watchdog-timeout", type=float, help="the axes' watchdog_timeout (s)")
    p.add_argument("--fault", action="append", default=[],
                   help="inject a fault T s after the robot was let go: KIND:AXIS:T (axis-error, encoder-loss, "
                        "encoder-stuck, heartbeat-loss, frozen, stall), stall:AXIS:T:N (the wheel jammed: blocked, or "
                        "resisted by up to N newtons), bus-off:T, drop:RATE")
    args = p.parse_args(argv)
    try:
        scenario = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    try:
        faults = tuple(Fault.parse(f) for f in args.fault)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    load = args.load_kg if args.load_kg is not None else (scenario.source.load_kg if scenario.kind == "world" else None)
    params = load_params(ODriveSimParams, args.params,
                         {"load_kg": load, "watchdog_timeout_s": args.watchdog_timeout})
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    bus = open_bus(args.can)
    try:
        sim = ODriveSim(params, np.asarray(scenario.X0), np.asarray(scenario.Xdot0), faults)
        with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
            node.clock = time.time_ns  # its diagnostics are stamped on the wall clock (the fault times)
            world = scenario.source.world() if scenario.kind == "world" else None
            odrive = ODriveNode(node, sim, bus, world)
            node.ready()
            log.info("simulated ODrive on %s: nodes %s, watchdog %.3f s, faults %s", args.can, params.node_ids,
                     params.watchdog_timeout_s, [f.kind for f in faults] or "none")
            odrive.run(stop)
            node.state = "done"
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
