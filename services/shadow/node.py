"""Shadow node: `state/plant` (the robot's measured state and applied forces) -> `state/shadow`, `shadow/residual`,
`control/load`.

The algorithm is `services.shadow.core.Shadow`; this node moves messages. Each robot state is handed to the core
on the zenoh thread's behalf by one worker (`LatestMailbox` with keep_all: every state counts, in order). At the
end of each window it publishes the shadow's predicted state (`state/shadow`, a PlantState with source "shadow")
and the residual (`shadow/residual`, ShadowResidual), and when the core finds a confident load that differs from
the one the stack works with, latches it on `control/load` (the gain manager re-solves for it, the controller and
the monitor then demand gains certified for that interval). It follows every `control/load` (the user's too): the
load its prediction uses. Its diagnostics carry the estimate (`load_kg`, `load_std_kg`), the counts and the
largest unexplained residual seen (`unexplained_peak_n`).
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np

from schemas import Load, PlantState, ShadowResidual
from services.common.model import wheel_speeds

from .core import Sample, Shadow, ShadowParams, Window

SERVICE = "shadow"


def residual_message(w: Window) -> ShadowResidual:
    return ShadowResidual(stamp_ns=w.stamp_ns, window_s=w.T, accel=tuple(map(float, w.accel)),
                          wheel_force=tuple(map(float, w.wheel_force)), unexplained=tuple(map(float, w.unexplained)),
                          unexplained_max=float(w.unexplained_max), wheel=int(w.wheel), m_model=float(w.m_model),
                          m_fit=float(w.m_fit), m_est=float(w.m_est), m_std=float(min(w.m_std, 1e6)),
                          excited=bool(w.excited), updates=int(w.updates), valid=bool(w.valid))


def shadow_state(w: Window, l: float, estop: bool) -> PlantState:
    return PlantState(stamp_ns=w.stamp_ns, X=tuple(map(float, w.X_pred)), Xdot=tuple(map(float, w.Xdot_pred)),
                      u_applied=tuple(map(float, w.u_last)), estop=estop,
                      wheel_speeds=tuple(map(float, wheel_speeds(float(w.X_pred[2]), w.Xdot_pred, l))),
                      source="shadow")


class ShadowNode:
    def __init__(self, node, params: ShadowParams):
        from services.runtime.bus import LatestMailbox

        self.node, self.core = node, Shadow(params)
        self.lock = threading.Lock()
        self.peak = 0.0
        self.state_pub = node.publisher("state/shadow")
        self.residual_pub = node.publisher("shadow/residual")
        self.load_pub = node.publisher("control/load")
        self.mailbox = LatestMailbox(self.on_state, "shadow-states", keep_all=True)
        node.subscribe("control/load", self.on_load)
        node.subscribe("state/plant", self.mailbox.put)

    def on_load(self, msg: Load) -> None:
        with self.lock:
            self.core.set_load(msg.m)

    def on_state(self, msg: PlantState) -> None:
        try:
            self._on_state(msg)
        except Exception as exc:  # noqa: BLE001 - a bad state must not kill the worker; counted, logged
            self.node.reject("state/plant", f"shadow step failed: {exc!r}")

    def _on_state(self, msg: PlantState) -> None:
        if msg.source == "shadow":
            return
        s = Sample(msg.stamp_ns, np.array(msg.X), np.array(msg.Xdot), np.array(msg.u_applied), msg.estop,
                   None if msg.wheel_speeds is None else np.array(msg.wheel_speeds))
        with self.lock:
            w = self.core.on_state(s)
            report = self.core.load_report(msg.stamp_ns) if w is not None else None
        if w is None:
            return
        self.state_pub.put(shadow_state(w, self.core.params.l, msg.estop))
        self.residual_pub.put(residual_message(w))
        if w.valid:
            self.peak = max(self.peak, w.unexplained_max)
        c = self.core.counters
        self.node.extra.update(load_kg=w.m_est, load_std_kg=min(w.m_std, 1e6), load_model_kg=w.m_model,
                               unexplained_peak_n=self.peak, **{k: float(v) for k, v in c.items()})
        if report is not None:
            self.node.latch("control/load", Load(stamp_ns=report.stamp_ns, m=report.m, m_min=report.m_min,
                                                 m_max=report.m_max, r0=self.core.params.r0), self.load_pub)
            self.node.event(f"load {report.m:.1f} ± {report.std:.1f} kg after {w.updates} excited windows: "
                            f"control/load [{report.m_min:.1f}, {report.m_max:.1f}] kg", logging.INFO)
            self.node.publish_status()
        elif c["windows"] % 20 == 0:
            self.node.publish_status()


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import load_params, service_parser, setup_logging, stop_event, zenoh_config

    p = service_parser("cushion shadow", "The shadow twin: the robot predicted with eq. (1) beside it, the residual, "
                                         "and the load learnt from it (control/load).")
    p.add_argument("--m-nom", type=float, help="the load assumed before any control/load (kg), default 60")
    p.add_argument("--lag-steps", type=int, help="the applied force of state j - LAG acts after state j "
                                                 "(1: the motor bridge, -1: the twin)")
    args = p.parse_args(argv)
    params = load_params(ShadowParams, args.params, {"m_nom": args.m_nom, "lag_steps": args.lag_steps})
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        sn = ShadowNode(node, params)
        for msg in node.get("control/load", timeout=0.5):  # a load reported before we started still holds
            sn.on_load(msg)
        node.ready()
        log.info("shadow: window %d states, lag %d, m_nom %.1f kg", params.window, params.lag_steps, params.m_nom)
        stop.wait()
        sn.mailbox.stop()
        node.state = "done"
        node.extra["unexplained_peak_n"] = sn.peak if math.isfinite(sn.peak) else 0.0
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
