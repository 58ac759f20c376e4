"""Gain manager node: solves the LMI gains, serves them latched on `control/gains`, re-solves on `control/load`.

The algorithm is services/gains/synthesizer.py; this node only schedules it. On
start it solves for the configured load interval and latches the result;
each `control/load` narrows the interval (the reported load ± a band, or
the message's own [m_min, m_max]) and re-solves on a worker thread (never
in a zenoh callback). New gains are published only after the certificate's
numpy check, and carry the certificate (services/gains/verify.py) so the
controller and the monitor re-check them; an infeasible or failed re-solve
keeps the previous gains and says so in the published status and the diagnostics.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

from schemas import Gains, Load
from services.common.limits import A_SAFE

from .bounds import DEFAULT_ALPHA_PLAN, DEFAULT_LOAD_RANGE, DEFAULT_M_NOM
from .certificate import Certificate, GainsError
from .sdp import solver_name
from .synthesizer import GainSynthesizer
from .verify import certificate_message

SERVICE = "gains"


@dataclass(frozen=True)
class GainsParams:
    """load_range: true loads covered at start (kg); band_kg: half-width of the interval around a
    reported load (kg); m_nom: the controller's nominal load (kg); a: safe |θ̇| (rad/s); a_plan:
    planned |θ̇_d| bound (rad/s, 0 = 0.8 a); alpha_plan: planned |θ̈_d| bound (rad/s²); solver."""

    load_range: tuple[float, float] = DEFAULT_LOAD_RANGE
    band_kg: float = 10.0
    m_nom: float = DEFAULT_M_NOM
    a: float = A_SAFE
    a_plan: float = 0.0
    alpha_plan: float = DEFAULT_ALPHA_PLAN
    solver: str = "clarabel"

    def validate(self) -> None:
        lo, hi = self.load_range
        if not (0 <= lo <= hi <= 200):
            raise ValueError(f"load_range must satisfy 0 <= lo <= hi <= 200 kg, got {self.load_range}")
        if not (self.band_kg >= 0 and math.isfinite(self.band_kg)):
            raise ValueError(f"band_kg must be >= 0, got {self.band_kg}")
        if not (0 < self.a <= 2):
            raise ValueError(f"a must be in (0, 2] rad/s, got {self.a}")
        if not (0 <= self.a_plan < self.a):
            raise ValueError(f"a_plan must be in [0, a), got {self.a_plan}")
        if not (self.alpha_plan > 0):
            raise ValueError(f"alpha_plan must be positive, got {self.alpha_plan}")
        solver_name(self.solver)

    def interval_for(self, msg: Load) -> tuple[float, float]:
        """The load interval a `control/load` message asks to be robust over (kg), within load_range."""
        if msg.m_min is not None and msg.m_max is not None:
            lo, hi = msg.m_min, msg.m_max
        else:
            lo, hi = msg.m - self.band_kg, msg.m + self.band_kg
        lo, hi = max(lo, 0.0), max(hi, 0.0)
        if lo > hi:
            raise ValueError(f"load interval [{lo:g}, {hi:g}] kg is empty")
        return lo, hi


def gains_message(cert: Certificate, status: str) -> Gains:
    """The `control/gains` message: the gains with their certificate, so every receiver can re-check them."""
    lo, hi = cert.reference.load_range
    g = cert.gains
    return Gains(stamp_ns=0, kp=tuple(map(float, g.kp)), kd=tuple(map(float, g.kd)), a=float(cert.a),
                 certified_bound=float(cert.theta_rate_bound), a_plan=float(cert.a_plan),
                 alpha_plan=float(cert.alpha_plan), status=status, source=f"lmi:{lo:g}-{hi:g}kg",
                 certificate=certificate_message(cert))


class GainsNode:
    def __init__(self, node, params: GainsParams):
        self.node, self.params = node, params
        self.synth = GainSynthesizer(m_nom=params.m_nom, solver=params.solver)
        self.current: Gains | None = None
        self.pending: Load | None = None
        self.cond = threading.Condition()
        self.pub = node.publisher("control/gains")
        node.subscribe("control/load", self.on_load)

    def solve(self, load_range: tuple[float, float]) -> Certificate:
        p = self.params
        return self.synth.solve(load_range=load_range, m_nom=p.m_nom, a=p.a, a_plan=p.a_plan or None,
                                alpha_plan=p.alpha_plan)

    def publish(self, cert: Certificate, status: str) -> None:
        self.current = self.node.latch("control/gains", gains_message(cert, status), self.pub)
        self.node.extra.update(solve_time_s=cert.solve_time_s, certified_bound=cert.theta_rate_bound)

    def start(self) -> None:
        cert = self.solve(self.params.load_range)  # a failure here is fatal: there are no gains to keep
        lo, hi = self.params.load_range
        self.publish(cert, f"certified for {lo:g}-{hi:g} kg")
        self.node.event(f"gains for {lo:g}-{hi:g} kg: Kp={cert.gains.kp} Kd={cert.gains.kd}, |θ̇| ≤ "
                        f"{cert.theta_rate_bound:.4f} rad/s ({cert.solve_time_s * 1e3:.0f} ms)", logging.INFO)

    def on_load(self, msg: Load) -> None:
        with self.cond:
            self.pending = msg  # only the newest load matters
            self.cond.notify_all()

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            with self.cond:
                self.cond.wait_for(lambda: self.pending is not None or stop.is_set(), timeout=0.2)
                msg, self.pending = self.pending, None
            if msg is None:
                continue
            self.resolve(msg)

    def resolve(self, msg: Load) -> None:
        try:
            lo, hi = self.params.interval_for(msg)
            cert = self.solve((lo, hi))
        except (ValueError, GainsError) as exc:
            self.node.extra["failed_resolves"] = self.node.extra.get("failed_resolves", 0) + 1
            self.node.event(f"re-solve for load {msg.m:g} kg failed, keeping previous gains: {exc}")
            if self.current is not None:
                import msgspec

                kept = msgspec.structs.replace(self.current, status=f"kept: re-solve for {msg.m:g} kg failed: "
                                               f"{str(exc)[:300]}")
                self.current = self.node.latch("control/gains", kept, self.pub)
            return
        self.publish(cert, f"certified for {lo:g}-{hi:g} kg (load {msg.m:g} kg)")
        self.node.event(f"load {msg.m:g} kg: gains for {lo:g}-{hi:g} kg Kp={cert.gains.kp} Kd={cert.gains.kd}, "
                        f"|θ̇| ≤ {cert.theta_rate_bound:.4f} rad/s ({cert.solve_time_s * 1e3:.0f} ms)", logging.INFO)


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import load_params, service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError

    p = service_parser("cushion gains-node", "LMI gain manager: latched control/gains, re-solved on control/load.")
    p.add_argument("--load-range", help="LO,HI true loads covered at start (kg), default 0,75")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim", help="(the gains do not depend on the clock)")
    args = p.parse_args(argv)
    overrides = {}
    if args.load_range:
        try:
            lo, hi = (float(v) for v in args.load_range.split(","))
        except ValueError:
            raise ConfigError(f"--load-range expects LO,HI in kg, got {args.load_range!r}") from None
        overrides["load_range"] = [lo, hi]
    params = load_params(GainsParams, args.params, overrides)
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        gn = GainsNode(node, params)
        try:
            gn.start()
        except (ValueError, GainsError) as exc:
            node.state = "fault"
            node.event(f"no certified gains for {params.load_range}: {exc}")
            return 1
        node.ready()
        gn.run(stop)
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
