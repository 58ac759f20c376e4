"""`cushion switch twin|robot`: hand the run's plant over to the twin or to the robot (the thin part).

Needs a run with both plants up (`cushion run --plant twin --standby robot`, or the other way round), the run's
deployment key and, against the run's router with access control, the operator's zenoh credentials (the ACL lets
only the operator put `plant/switch`): `--run-dir runs/<name>` takes the credentials (`zenoh/operator.json`), the
router's endpoint and the key (`auth.key`) from the run directory; or give `--zenoh-auth`, `--connect` and
`--auth-key` yourself. A request from any other principal is dropped at the router: the plants never see it,
and the first step times out. It reads the active plant (`plant/active`) and
listens to its states for `--window` s; then, only at standstill and with the e-stop latched, stands the active
plant down and lets the other take over from its last state (`services.switch.core`,
`services.common.handover`). Each step waits for the plant's signed answer, bounded by `--timeout`.

When it hears no plant state at all (a failed handover left both plants stopped), it tells the target to
`resume`, which only a plant that stood down obeys (from its own last state, under the latched e-stop).

Prints one line on success (stdout: the new plant, the step durations, the gap between the old plant's last
state and the new plant's first one as heard here); a refusal or a failed step: one line on stderr naming the
reason or the step. Exit codes: 0 switched; 1 refused or failed (on a failure the line says which plant is
active); 2 bad arguments.
"""

from __future__ import annotations

import threading
import time

import msgspec

from schemas import PlantActive, PlantHandover, PlantState, PlantSwitch
from services.common import auth
from services.common.handover import OTHER, active_fields, handover_fields, switch_fields

from .core import Answer, Done, Handover, Send, precheck, recovery

STATE_WAIT_S = 2.0  # wall: bound on hearing the active plant's states at all


class _Ear:
    """What this tool hears: the plants' answers and every plant state (arrival time, message)."""

    def __init__(self, key: bytes, robot: str):
        self.key, self.robot = key, robot
        self.cond = threading.Condition()
        self.answers: list[Answer] = []
        self.states: list[tuple[float, PlantState]] = []

    def on_answer(self, msg: PlantHandover) -> None:
        ok = auth.verify(self.key, handover_fields(self.robot, msg), msg.auth)
        with self.cond:
            self.answers.append(Answer(msg.plant, msg.step, msg.epoch, msg.ok, msg.reason, tuple(msg.X),
                                       tuple(msg.Xdot), msg.state_ns, ok))
            self.cond.notify_all()

    def on_state(self, msg: PlantState) -> None:
        with self.cond:
            self.states.append((time.monotonic(), msg))
            del self.states[:-2000]
            self.cond.notify_all()


def main(argv: list[str]) -> int:
    import sys

    from services.runtime.bus import Node
    from services.runtime.config import auth_key, from_run_dir, service_parser, zenoh_config
    from services.runtime.errors import ConfigError
    from services.runtime.security import OPERATOR

    p = service_parser("cushion switch", "Hand the plant over to the twin or to the robot, at standstill under "
                                         "the latched e-stop (a run with a standby plant).")
    p.add_argument("target", choices=sorted(OTHER), help="the plant to make active")
    p.add_argument("--timeout", type=float, default=2.0, help="bound on each step's answer (s, wall)")
    p.add_argument("--window", type=float, default=0.2,
                   help="standstill is judged on the active plant's states of this last stretch (s)")
    p.add_argument("--run-dir", metavar="DIR", help="a cushion run's directory: the operator's zenoh credentials "
                   "(DIR/zenoh/operator.json), the router's endpoint (DIR/endpoint) and the deployment key "
                   "(DIR/auth.key), unless given by --zenoh-auth, --connect or --auth-key")
    args = p.parse_args(argv)
    if args.run_dir is not None:
        from_run_dir(args, OPERATOR)
    if not (0 < args.timeout <= 60):
        raise ConfigError(f"--timeout must be in (0, 60] s, got {args.timeout:g}")
    if not (0 < args.window <= 5):
        raise ConfigError(f"--window must be in (0, 5] s, got {args.window:g}")
    key = auth_key(args)
    if key is None:
        if args.run_dir is not None:
            raise ConfigError(f"--run-dir: no deployment key in {args.run_dir} (auth.key); give --auth-key")
        raise ConfigError("cushion switch needs the run's deployment key: --run-dir runs/<name> (or --auth-key "
                          "runs/<name>/auth.key)")
    head = f"cushion switch {args.target}"

    def fail(text: str) -> int:
        print(f"{head}: {text}", file=sys.stderr)
        return 1

    ear = _Ear(key, args.robot)
    try:
        with Node("switch", args.robot, zenoh_config(args), auth_key=key) as node:
            node.subscribe("plant/handover", ear.on_answer)
            node.subscribe("state/plant", ear.on_state)
            pub = node.publisher("plant/switch")
            node.alive_services(timeout=1.0)  # a round trip: the router knows our subscriptions now
            known = node.get("plant/active", PlantActive, timeout=1.0)
            proven = [m for m in known if auth.verify(key, active_fields(args.robot, m), m.auth)]
            active = max(proven or known, key=lambda m: m.epoch, default=None)  # a forged one never outranks
            if active is not None and not proven:  # go on: the plants judge the key themselves, and say so
                print(f"{head}: warning: plant/active does not verify with this key (not the run's deployment "
                      "key?)", file=sys.stderr)
            t_start = time.monotonic()
            with ear.cond:  # the active plant's states (bounded: none at all means no plant publishes)
                ear.cond.wait_for(lambda: active is None or sum(
                    1 for _, s in ear.states if s.source == active.plant) >= 5, timeout=STATE_WAIT_S)
            rest = args.window - (time.monotonic() - t_start)
            if rest > 0:
                time.sleep(rest)  # wall: let the window fill
            with ear.cond:
                states = [s for _, s in ear.states]
            if recovery(None if active is None else active.plant, states):
                return _resume(pub, ear, key, args, _newest_epoch(node, active) + 1, head)
            why = precheck(args.target, None if active is None else active.plant, states, round(args.window * 1e9))
            if why:
                return fail("refused: " + "; ".join(why) + "; nothing changed")
            h = Handover(active.plant, args.target, _newest_epoch(node, active) + 1)
            return _handover(node, pub, ear, key, args, h, head)
    except ConnectionError as exc:
        where = ", ".join(args.connect) or "the configured router"
        return fail(f"cannot reach the zenoh router at {where}: {str(exc).split('  at ')[0]}"
                    + ("" if args.zenoh_auth else "; for a cushion run: --run-dir runs/<name>"))


def _newest_epoch(node, active: PlantActive) -> int:
    """The newest epoch anyone used: plant/active's, the monitor's, and what the plants stood down or aborted for
    (an epoch a failed handover used is never used again: a plant/active with it may have been published)."""
    from schemas import ServiceStatus

    newest = active.epoch
    for svc, keys in (("monitor", ("active_epoch",)), ("twin", ("plant_epoch", "plant_stood_down", "plant_voided")),
                      ("bridge", ("plant_epoch", "plant_stood_down", "plant_voided"))):
        for st in node.get(f"diag/{svc}", ServiceStatus, timeout=0.5):
            if st.service == svc and node.verified(st):  # the services sign their diagnostics
                newest = max([newest, *(int(st.extra[k]) for k in keys if k in st.extra)])
    return newest


def _signer(key: bytes, robot: str):
    def sign(m):
        return msgspec.structs.replace(m, auth=auth.sign(key, switch_fields(robot, m)))
    return sign


def _resume(pub, ear: _Ear, key: bytes, args, epoch: int, head: str) -> int:
    """No plant publishes: tell the target to resume (it obeys only if it stood down), bounded by --timeout."""
    import sys

    with ear.cond:
        seen = len(ear.answers)
    stamp = time.time_ns()
    pub.put(PlantSwitch(stamp_ns=stamp, step="resume", plant=args.target, epoch=epoch), sign=_signer(key, args.robot))
    with ear.cond:
        ear.cond.wait_for(lambda: any(a.plant == args.target and a.step == "resume" and a.epoch == epoch
                                      for a in ear.answers[seen:]), timeout=args.timeout)
        got = [a for a in ear.answers[seen:] if a.plant == args.target and a.step == "resume" and a.epoch == epoch]
    if got and got[0].ok and got[0].verified:
        print(f"{head}: no plant was publishing; the {args.target} resumed (epoch {epoch}) under the latched e-stop")
        return 0
    why = f"refused: {got[0].reason}" if got else f"no answer within {args.timeout:g} s"
    print(f"{head}: no plant is publishing, and the {args.target} did not resume ({why})", file=sys.stderr)
    return 1


def _handover(node, pub, ear: _Ear, key: bytes, args, h: Handover, head: str) -> int:
    import sys

    sign = _signer(key, args.robot)

    t0 = time.monotonic()
    took: dict[str, float] = {}
    action: Send | Done = h.start()
    while isinstance(action, Send):
        with ear.cond:
            seen = len(ear.answers)
        pub.put(PlantSwitch(stamp_ns=time.time_ns(), step=action.step, plant=action.plant, epoch=action.epoch,
                            X=action.X, Xdot=action.Xdot), sign=sign)
        t_step = time.monotonic()
        deadline = t_step + args.timeout
        nxt = None
        while nxt is None:
            with ear.cond:
                n = seen
                ear.cond.wait_for(lambda n=n: len(ear.answers) > n, timeout=max(0.0, deadline - time.monotonic()))
                fresh, seen = ear.answers[seen:], len(ear.answers)
            for a in fresh:
                nxt = nxt or h.on_answer(a)
            if nxt is None and time.monotonic() >= deadline:
                nxt = h.on_timeout(args.timeout)
        took[action.step] = time.monotonic() - t_step
        action = nxt
    if not action.ok:
        hint = ""
        if action.failed_step == "stand_down" and h.seed is None and not any(a.plant == h.old for a in ear.answers):
            with ear.cond:  # the old plant's states after the last request: it never stood down
                still = " and still publishes its states" if any(
                    s.source == h.old for t, s in ear.states if t > t_step) else ""
            hint = (f" (the {h.old} answered nothing{still}: a request from a principal other than the operator is "
                    "dropped at the router; --run-dir runs/<name> uses the operator's credentials)")
        print(f"{head}: {action.message}{hint}", file=sys.stderr)
        return 1
    total = time.monotonic() - t0
    gap = _gap(ear, h.old, h.new)
    print(f"{head}: switched {h.old} -> {h.new} (epoch {h.n}) in {1e3 * total:.0f} ms (stand-down "
          f"{1e3 * took['stand_down']:.0f} ms, take-over {1e3 * took['take_over']:.0f} ms)"
          + ("" if gap is None else f"; {h.old}'s last state -> {h.new}'s first state here: {1e3 * gap:.0f} ms")
          + f"; the {h.new} starts at X = ({', '.join(f'{v:.3f}' for v in h.seed.X)}) under the latched e-stop: "
            "reset it (cushion estop --reset --run-dir ...) to move")
    return 0


def _gap(ear: _Ear, old: str, new: str, wait_s: float = 1.0) -> float | None:
    """Arrival gap (s, wall, here) between the old plant's last state and the new plant's first, waiting
    (bounded) for the first."""
    with ear.cond:
        ear.cond.wait_for(lambda: any(s.source == new for _, s in ear.states), timeout=wait_s)
        olds = [t for t, s in ear.states if s.source == old]
        news = [t for t, s in ear.states if s.source == new]
    return (news[0] - olds[-1]) if olds and news else None


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
