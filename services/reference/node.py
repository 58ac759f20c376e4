"""Reference source node: publishes a fixed path of the paper on `plan/reference`.

Driven by the plant's clock: path time starts at the first `state/plant`
stamp it sees, and a sample is published at every tick on the source's
grid (20 Hz by default), each promising the next one (`next_ns`), so the
controller knows when to wait for it in sim lockstep. The fuzzy planner
replaces this node behind the same key.

Since its clock follows `state/plant`, one state stamped in the far future would move
that clock there for good (every genuine state after it is "older", and nothing more is
published). So a state is judged before it moves the clock (`services.common.stamps.state_rejection`,
shared with the controller, the monitor and the run's supervisor): on the sim
clock it may lie at most `horizon_s` ahead of the last accepted state, on the wall clock at
most `horizon_s` ahead of this machine's clock (the skew bound). A rejected state is counted
in `diag/reference` (rejected["state/plant"]) and logged, and the source keeps following the
genuine states.
"""

from __future__ import annotations

import threading
import time

from schemas import PlantState, Reference
from services.common.stamps import STATE_HORIZON_S, state_rejection

from .core import REF_PERIOD_S, ReferenceSource

SERVICE = "reference"


class ReferenceNode:
    """Publishes the path on `plan/reference`, clocked by the accepted `state/plant` stamps.

    clock: "sim" | "wall" (the run's clock); horizon_s: see `state_rejection` (s).
    """

    def __init__(self, node, path, period_s: float, clock: str = "sim", horizon_s: float = STATE_HORIZON_S):
        self.node, self.path, self.period_s = node, path, period_s
        self.clock, self.horizon_s = clock, horizon_s
        self.src: ReferenceSource | None = None
        self.last_ns: int | None = None
        self.rejected_future = 0
        self.lock = threading.Lock()
        self.pub = node.publisher("plan/reference")
        node.subscribe("state/plant", self.on_state)

    def on_state(self, st: PlantState) -> None:
        with self.lock:  # samples must leave in stamp order
            why = state_rejection(st.stamp_ns, self.last_ns, self.clock, time.time_ns(), self.horizon_s)
            if why is not None:
                self.rejected_future += 1
                self.node.reject("state/plant", why)
                self.node.extra["states_rejected_future"] = self.rejected_future
                return
            self.last_ns = st.stamp_ns if self.last_ns is None else max(self.last_ns, st.stamp_ns)
            if self.src is None:
                self.src = ReferenceSource(self.path, self.period_s, t0_ns=st.stamp_ns)
            r = self.src.tick(st.stamp_ns)
            if r is None:
                return
            self.pub.put(Reference(stamp_ns=r.stamp_ns, Xd=tuple(map(float, r.Xd)),
                                   Xd_dot=tuple(map(float, r.Xd_dot)), Xd_ddot=tuple(map(float, r.Xd_ddot)),
                                   mode=r.mode, next_ns=r.next_ns, source=f"path:{self.path.name or 'fixed'}"))


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from twin.catalog import UnknownScenario, resolve

    p = service_parser("cushion reference", "Fixed reference paths of the paper (eq. 28, eq. 13 first corner).")
    p.add_argument("--scenario", default="eq28", help="eq28 | eq13-step")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim",
                   help="the run's clock: a state's stamp is bounded by the last one (sim) or by now (wall)")
    p.add_argument("--period", type=float, default=REF_PERIOD_S, help="publish period (s), default 0.05")
    p.add_argument("--state-horizon", type=float, default=STATE_HORIZON_S,
                   help="reject a state stamped more than this (s) ahead of the last one (sim) or of now (wall)")
    args = p.parse_args(argv)
    try:
        spec = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    if spec.kind != "path":
        raise ConfigError(f"scenario {args.scenario!r} is a world; the reference source only plays fixed paths")
    if not (0 < args.period <= 1.0):
        raise ConfigError(f"--period must be in (0, 1] s, got {args.period}")
    if not (0 < args.state_horizon <= 60.0):
        raise ConfigError(f"--state-horizon must be in (0, 60] s, got {args.state_horizon}")
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        ReferenceNode(node, spec.source, args.period, args.clock, args.state_horizon)
        node.ready()
        stop.wait()
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
