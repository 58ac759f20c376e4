"""`cushion estop [--reset]`: engage or reset the latched e-stop by hand, and say what happened.

Engaging publishes `EStop(engaged=True)` on `safety/estop` (latched: this
process serves it to late joiners while it runs, and an enforcing monitor
adopts it and serves it from then on); `--reset` publishes
`EStop(engaged=False)`, which the monitor, the plant and the controller
honour only from an allowed source and only with a valid tag: the HMAC with
the deployment key (`--auth-key FILE`, the run directory's `auth.key` for
`cushion run`; `services.common.auth`), over a stamp on the run's clock (a
reset is refused when replayed, or made for another moment). Engaging needs
no key (it is signed when one is given). The command then waits, bounded by `--timeout`, for proof:

1. delivery: a second session, subscribed through the router, receives the
   very message sent (so it left this process and the router forwarded it);
2. the monitor's verdict: a `safety/status` whose `estop` matches the
   request, or the monitor's refusal (it re-publishes the engaged e-stop
   when a reset from a source it does not allow arrives).

Against a router with access control (every `cushion run` unless `--insecure`) the session needs the
operator's credentials: `--run-dir runs/<name>` takes them from the run directory (`zenoh/operator.json`),
with its router's endpoint and, for `--reset`, its deployment key; or give `--zenoh-auth FILE` (and
`--connect`, `--auth-key`) yourself. The operator may put `safety/estop` and nothing that moves the robot.

It prints one line. Exit codes: 0 delivered (and, if a monitor answered, it
agrees); 1 not delivered, refused or contradicted by the monitor, or the
router cannot be reached; 2 bad arguments.

The message is stamped on the run's clock when a status is heard first (the
newest status stamp), else with wall time.
"""

from __future__ import annotations

import re
import threading
import time

from schemas import EStop, SafetyStatus

from . import core
from .node import SERVICE as MONITOR

_SOURCE_RE = re.compile(r"^[A-Za-z0-9_.:/-]{1,64}$")
CLOCK_WAIT_S = 0.3  # wall: how long to listen for a status to learn the run's clock


class _Watch:
    """What the probe session hears: statuses, the monitor's e-stops, and our own message coming back."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.status: SafetyStatus | None = None       # the newest status heard
        self.after: list[SafetyStatus] = []           # statuses heard after sending
        self.answers: list[EStop] = []                # the monitor's e-stops heard after sending
        self.delivered = False
        self.sent: EStop | None = None

    def on_status(self, msg: SafetyStatus) -> None:
        with self.cond:
            self.status = msg
            if self.sent is not None:
                self.after.append(msg)
            self.cond.notify_all()

    def on_estop(self, msg: EStop) -> None:
        with self.cond:
            if self.sent is not None:
                if _same(msg, self.sent):
                    self.delivered = True
                elif msg.source == MONITOR:
                    self.answers.append(msg)
            self.cond.notify_all()

    def verdict(self, engage: bool, source: str) -> tuple[str, str] | None:
        """(kind, detail) once the monitor has answered the request, else None.

        kinds: "agreed" (its status or its own e-stop shows the request), "refused" (a reset
        from a source it does not allow), "relatched" (reset, but the cause persists and it
        latched again at once). Re-assertions of an e-stop the plant had not shown yet
        answer nothing and are skipped.
        """
        answers = [m for m in self.answers if not m.reason.startswith(core.REASSERT_PREFIX)]
        if engage:
            shown = [st.reason for st in self.after if st.estop] + [m.reason for m in answers if m.engaged]
            return ("agreed", shown[0]) if shown else None
        refusals = [m for m in answers if m.engaged and m.reason.startswith(core.refusal_prefix(source))]
        if refusals:
            return "refused", refusals[0].reason
        latches = [m.reason for m in answers if m.engaged]
        if any(not st.estop for st in self.after) or any(not m.engaged for m in answers):
            return "agreed", f"since latched again: {latches[-1]}" if latches else ""
        return ("relatched", latches[-1]) if latches else None


def _same(a: EStop, b: EStop) -> bool:
    """The same request (seq aside: the publisher numbers it as it leaves)."""
    return (a.engaged, a.source, a.reason, a.stamp_ns) == (b.engaged, b.source, b.reason, b.stamp_ns)


def from_run_dir(args) -> None:
    """Fill --zenoh-auth, --connect and --auth-key from a run directory, as the operator (ConfigError, naming what
    is missing)."""
    from services.runtime.config import from_run_dir as fill
    from services.runtime.security import OPERATOR

    fill(args, OPERATOR)


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import auth_key, service_parser, zenoh_config
    from services.runtime.errors import ConfigError

    p = service_parser("cushion estop", "Engage (default) or --reset the latched e-stop on safety/estop.")
    p.add_argument("--reset", action="store_true", help="reset the e-stop instead of engaging it")
    p.add_argument("--reason", default="", help="why (kept with the e-stop, up to 512 characters)")
    p.add_argument("--source", default="user", help="who asks (the monitor allows resets only from its "
                   "reset sources, default user)")
    p.add_argument("--timeout", type=float, default=3.0, help="bound on waiting for delivery and the monitor (s)")
    p.add_argument("--run-dir", metavar="DIR", help="a cushion run's directory: the operator's zenoh credentials "
                   "(DIR/zenoh/operator.json), the router's endpoint (DIR/endpoint) and the deployment key "
                   "(DIR/auth.key), unless given by --zenoh-auth, --connect or --auth-key")
    args = p.parse_args(argv)
    if args.run_dir is not None:
        from_run_dir(args)
    if not _SOURCE_RE.match(args.source):
        raise ConfigError(f"--source must be 1-64 of [A-Za-z0-9_.:/-], got {args.source!r}")
    if len(args.reason) > 512:
        raise ConfigError(f"--reason is limited to 512 characters, got {len(args.reason)}")
    if not (0 < args.timeout <= 600):
        raise ConfigError(f"--timeout must be in (0, 600] s, got {args.timeout:g}")
    conf = zenoh_config(args)
    key = auth_key(args)
    engage = not args.reset
    what = "engaged" if engage else "reset"
    reason = args.reason or ("manual e-stop" if engage else "manual reset")
    w = _Watch()
    try:
        with Node("estop_probe", args.robot, conf) as probe, Node("estop", args.robot, conf, auth_key=key) as node:
            probe.subscribe("safety/status", w.on_status)
            probe.subscribe("safety/estop", w.on_estop)
            # Round trips through the router after the probe's declarations, so the publisher knows of
            # the probe's subscription before the message goes out (~0.5 ms each on loopback).
            probe.alive_services(timeout=1.0)
            node.alive_services(timeout=1.0)
            deadline = time.monotonic() + args.timeout
            with w.cond:
                w.cond.wait_for(lambda: w.status is not None, timeout=min(CLOCK_WAIT_S, args.timeout / 4))
                stamp = w.status.stamp_ns if w.status is not None else time.time_ns()
                w.sent = EStop(stamp_ns=stamp, engaged=engage, reason=reason, source=args.source)
            node.latch("safety/estop", w.sent, sign=node.sign_estop)
            with w.cond:
                w.cond.wait_for(lambda: w.delivered and w.verdict(engage, args.source) is not None,
                                timeout=max(0.0, deadline - time.monotonic()))
                delivered, verdict, last = w.delivered, w.verdict(engage, args.source), w.status
    except ConnectionError as exc:
        where = ", ".join(args.connect) or "the configured router"
        print(f"error: cannot reach the zenoh router at {where}: {str(exc).split('  at ')[0]}"
              + ("" if args.zenoh_auth else "; for a cushion run: --run-dir runs/<name>"))
        return 1
    head = f"e-stop {what} by {args.source} ({reason!r})"
    if verdict is not None:
        kind, detail = verdict
        if kind == "refused":
            hint = "" if key is not None or engage else " (no --auth-key: a reset needs the deployment key)"
            print(f"{head}: REFUSED by the monitor: {detail}{hint}")
            return 1
        if kind == "relatched":
            print(f"{head}: accepted, but the monitor latched again at once: {detail}")
            return 1
        state = "on" if engage else "off"
        print(f"{head}: delivered; monitor reports estop={state}" + (f": {detail}" if detail else ""))
        return 0
    if last is not None:
        print(f"{head}: {'delivered, but ' if delivered else ''}the monitor ({last.mode}) still reports "
              f"estop={'on' if last.estop else 'off'} after {args.timeout:g} s"
              + (f": {last.reason}" if last.reason else ""))
        return 1
    if delivered:
        print(f"{head}: delivered through the router; no monitor status heard within {args.timeout:g} s")
        return 0
    print(f"{head}: NOT confirmed within {args.timeout:g} s: no subscriber received it")
    return 1


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
