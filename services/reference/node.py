"""Reference source node: publishes a fixed path of the paper on `plan/reference`.

Driven by the plant's clock: path time starts at the first `state/plant`
stamp it sees, and a sample is published at every tick on the source's
grid (20 Hz by default), each promising the next one (`next_ns`), so the
controller knows when to wait for it in sim lockstep. The fuzzy planner
replaces this node behind the same key.
"""

from __future__ import annotations

import threading

from schemas import PlantState, Reference

from .core import REF_PERIOD_S, ReferenceSource

SERVICE = "reference"


class ReferenceNode:
    def __init__(self, node, path, period_s: float):
        self.node, self.path, self.period_s = node, path, period_s
        self.src: ReferenceSource | None = None
        self.lock = threading.Lock()
        self.pub = node.publisher("plan/reference")
        node.subscribe("state/plant", self.on_state)

    def on_state(self, st: PlantState) -> None:
        with self.lock:  # samples must leave in stamp order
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
    p.add_argument("--clock", choices=["sim", "wall"], default="sim", help="(the source follows the plant's stamps)")
    p.add_argument("--period", type=float, default=REF_PERIOD_S, help="publish period (s), default 0.05")
    args = p.parse_args(argv)
    try:
        spec = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    if spec.kind != "path":
        raise ConfigError(f"scenario {args.scenario!r} is a world; the reference source only plays fixed paths")
    if not (0 < args.period <= 1.0):
        raise ConfigError(f"--period must be in (0, 1] s, got {args.period}")
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        ReferenceNode(node, spec.source, args.period)
        node.ready()
        stop.wait()
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
