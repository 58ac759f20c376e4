"""Ultrasonics node: publishes `sense/ranges` (d_left, d_front, d_right) at 20 Hz.

Two sources behind the same output, chosen by `--source`:

- `twin`: ray casts against the scenario's world (twin/ultrasonic.py) from the
  *true* pose, `sim/truth` (what a real ranger sees is the world, not the
  odometry in `state/plant`), on the plant's clock: a reading at every
  `state/plant` tick on the 50 ms grid, stamped as that state, cast from its
  truth: the twin's of the same stamp (so sim lockstep runs stay repeatable),
  or the simulated ODrive's newest within `TRUTH_MAX_AGE_S` (100 Hz: ~10 ms
  apart). No truth for a tick: no reading (counted, `no_truth`), so the
  planner's ranges go stale and it stops the robot. Noise is drawn from one
  generator seeded by the scenario, in reading order.
- `serial`: the robot's sensor board over a serial line (CRNG protocol,
  services/ultrasonics/serial_protocol.py), stamped on the wall clock; bad
  lines are counted as rejected, a lost port is a fault in the diagnostics.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from schemas import PlantState, Ranges, SimTruth
from services.common.ticks import TickGrid

SERVICE = "ultrasonics"
TRUTH_MAX_AGE_S = 0.1
"""The newest `sim/truth` may be this much older than the state a reading answers (s, the run's clock): ten of the
simulated ODrive's periods; at 0.6 m/s the robot moves 6 cm in it."""


class TwinRangers:
    """Sim/wall twin source: one reading per tick on the ranger grid, cast from the true pose (`sim/truth`).

    A grid tick's state and its truth may arrive in either order (two subscriptions, two callback threads), so
    a tick waits, pending, for its truth: from the twin (source "twin", one per tick) the truth stamped as the
    state, so a sim lockstep run casts from the same pose whatever the arrival order; from the simulated ODrive
    (its own 100 Hz clock) the newest truth within TRUTH_MAX_AGE_S of the state. A tick still pending when the
    next one comes got no truth: no reading, counted (`no_truth`).
    """

    def __init__(self, node, world, rangers, seed: int, period_s: float):
        self.node, self.world, self.rangers = node, world, rangers
        self.rng = np.random.default_rng(seed)
        self.grid = TickGrid.every(period_s)
        self.lock = threading.Lock()
        self.truth: SimTruth | None = None  # the newest
        self.by_stamp: dict[int, SimTruth] = {}  # the twin's, per tick (bounded)
        self.pending: int | None = None  # a grid tick's stamp waiting for its truth
        self.no_truth = 0
        self.max_age_ns = round(TRUTH_MAX_AGE_S * 1e9)
        self.pub = node.publisher("sense/ranges")
        node.subscribe("sim/truth", self.on_truth)
        node.subscribe("state/plant", self.on_state)

    def on_truth(self, msg: SimTruth) -> None:
        with self.lock:
            if self.truth is None or msg.stamp_ns > self.truth.stamp_ns:
                self.truth = msg
            if msg.source == "twin":
                self.by_stamp[msg.stamp_ns] = msg
                if len(self.by_stamp) > 64:
                    for k in sorted(self.by_stamp)[:-32]:
                        del self.by_stamp[k]
            self._answer()

    def on_state(self, st: PlantState) -> None:
        with self.lock:
            t = st.stamp_ns
            if not self.grid.offer(t):
                return  # between grid ticks, or a re-sent state already answered
            if self.pending is not None:
                self._missed(self.pending)
            self.pending = t
            self._answer()

    def _truth_for(self, t: int) -> SimTruth | None:
        exact = self.by_stamp.get(t)
        if exact is not None:
            return exact
        tr = self.truth
        if tr is None or tr.source == "twin":
            return None  # the twin's truth of this tick is still on its way (or lost: the next tick counts it)
        return tr if abs(t - tr.stamp_ns) <= self.max_age_ns else None

    def _missed(self, t: int) -> None:
        self.no_truth += 1
        self.node.extra["no_truth"] = float(self.no_truth)
        if self.no_truth <= 3 or self.no_truth % 100 == 0:
            tr = self.truth
            age = "none yet" if tr is None else f"newest stamped {(t - tr.stamp_ns) / 1e9:+.3f} s before it"
            self.node.event(f"no reading #{self.no_truth} at t={t / 1e9:.3f} s: no sim/truth for that state "
                            f"({age}; limit {TRUTH_MAX_AGE_S:g} s); the twin source casts from the true pose only")

    def _answer(self) -> None:
        t = self.pending
        if t is None:
            return
        truth = self._truth_for(t)
        if truth is None:
            return
        self.pending = None
        x, y, th = truth.X
        r = self.rangers.measure(self.world, x, y, th, self.rng)
        self.pub.put(Ranges(stamp_ns=t, d_left=r.d_left, d_front=r.d_front, d_right=r.d_right,
                            max_range=r.max_range, dropouts=r.dropouts))


def serial_loop(node, port: str, baud: int, stop: threading.Event) -> int:
    """Read the sensor board until stopped; a lost port is reported and ends the service with 1.

    The port is opened before the liveliness token is declared: opening flushes the input
    buffer, and a token must mean the service is reading.
    """
    import serial

    from .serial_protocol import SerialRangerSource

    pub = node.publisher("sense/ranges")
    try:
        src = SerialRangerSource(port, baud, timeout=0.1)
    except (serial.SerialException, OSError) as exc:
        node.state = "fault"
        node.event(f"cannot open serial port {port}: {exc}")
        return 1
    node.ready()
    with src:
        rejected = 0
        while not stop.is_set():
            try:
                r = src.read()
            except (serial.SerialException, OSError) as exc:
                node.state = "fault"
                node.event(f"serial port {port} lost: {exc}")
                return 1
            if src.rejected > rejected:
                node.reject("serial", src.last_error)
                rejected = src.rejected
            if r is None:
                continue
            pub.put(Ranges(stamp_ns=time.time_ns(), d_left=r.d_left, d_front=r.d_front, d_right=r.d_right,
                           max_range=r.max_range, dropouts=r.dropouts))
            node.extra.update(missed_frames=src.missed, resyncs=src.resyncs)
    return 0


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from twin.catalog import UnknownScenario, rangers_for, resolve

    p = service_parser("cushion ultrasonics", "Ultrasonic rangers: twin ray casts or the robot's serial board.")
    p.add_argument("--source", choices=["twin", "serial"], default="twin")
    p.add_argument("--scenario", default="paper-sim", help="twin source: the world to sense")
    p.add_argument("--clock", choices=["sim", "wall"],
                   help="the run's clock (the twin source follows the plant's; the serial source is wall only)")
    p.add_argument("--rate", type=float, default=20.0, help="readings per second (Hz), default 20")
    p.add_argument("--port", help="serial source: device or pyserial URL, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=115200)
    args = p.parse_args(argv)
    if not (0 < args.rate <= 200):
        raise ConfigError(f"--rate must be in (0, 200] Hz, got {args.rate:g}")
    world = rangers = None
    seed = 0
    if args.source == "serial" and args.clock == "sim":
        raise ConfigError("--source serial stamps readings on the wall clock: it cannot serve a --clock sim run")
    if args.source == "twin" and args.port:
        raise ConfigError("--port is for --source serial; the twin source casts rays in --scenario's world")
    if args.source == "twin":
        try:
            spec = resolve(args.scenario)
        except UnknownScenario as exc:
            raise ConfigError(str(exc)) from None
        if spec.kind != "world":
            raise ConfigError(f"scenario {args.scenario!r} has no world to sense")
        world, rangers, seed = spec.source.world(), rangers_for(spec.source), spec.source.seed
    elif not args.port:
        raise ConfigError("--source serial needs --port")
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        if args.source == "twin":
            TwinRangers(node, world, rangers, seed, 1.0 / args.rate)
            node.ready()
            stop.wait()
            return 0
        return serial_loop(node, args.port, args.baud, stop)


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
