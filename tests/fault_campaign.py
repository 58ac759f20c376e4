"""The fault campaign: SIGKILL or SIGSTOP one service of a run at a seeded random moment, and judge the outcome.

A case is (service, signal, scenario). The run is a short `cushion run` (a few seconds of the run's clock after
the fault) started through `services.run.cli.run(args, on_started=hook)`; the hook waits for the run's clock to
reach the case's moment (drawn from the scenario's window with the case's seed), sends the signal, and, for
SIGSTOP, holds the process frozen until the freeze is noticed (its liveliness token vanishes, and for a service
whose loss stops the robot the e-stop is on the bus; bounded) before SIGCONT (always, in `finally`).

`EXPECT` is the table of what must happen, per (service, signal), derived from the code and confirmed by running
the whole matrix (`python -m tests.bench faults`): whether the robot must stop (an e-stop or the plant's own
brake), within which deadline, what the reason must name, and which exit codes are the truth. `judge` turns an
`Outcome` into the list of what went wrong (empty: the case holds). `tests/integration/test_fault_campaign.py`
runs a seeded selection of the cases; the benchmark runs them all.

Units: s (run clock unless "wall"), m, rad/s.
"""

from __future__ import annotations

import contextlib
import io
import math
import random
import re
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.common.limits import A_SAFE

SEED = 11  # the campaign's seed: every moment and the suite's selection follow from it
REST = 0.01  # m/s and rad/s: at rest
S = 1_000_000_000


@dataclass(frozen=True)
class Scenario:
    """One kind of run: its `cushion run` arguments, the window (s, run clock) the fault lands in, and how long the
    run goes on after the window's end (s). `services`: which of the campaign's targets the run has."""

    argv: tuple[str, ...]
    window: tuple[float, float]
    after_s: float
    services: tuple[str, ...]


# eq28 moves at 0.5 m/s from t = 0; paper-sim drives off within its first second (its planner's first decision);
# the camera run (eq. 28 at 0.1 m/s in the camera's room) runs at about real time, so it is kept short.
SCENARIOS: dict[str, Scenario] = {
    "eq28": Scenario(("--scenario", "eq28", "--gains", "paper-safe"), (1.0, 3.0), 3.0,
                     ("twin", "controller", "reference", "gains", "monitor", "recorder", "router")),
    "paper-sim": Scenario(("--scenario", "paper-sim", "--gains", "paper-safe"), (2.0, 4.0), 3.0,
                          ("twin", "controller", "planner", "ultrasonics", "gains", "monitor", "recorder", "router")),
    "camera": Scenario(("--scenario", "eq28-room", "--feedback", "camera", "--gains", "paper-safe"), (1.0, 2.0), 2.5,
                       ("twin", "controller", "reference", "gains", "monitor", "recorder", "router")),
}

SERVICES = ("twin", "controller", "reference", "planner", "ultrasonics", "gains", "monitor", "recorder", "router")
SIGNALS = {"KILL": signal.SIGKILL, "STOP": signal.SIGSTOP}

#: The keys a service is known by in reasons (its own name, or what it publishes: `services/common/registry.py`).
KEYS = {"twin": ("state/plant", "plant"), "controller": ("cmd/wheels",), "reference": ("plan/reference",),
        "planner": ("plan/reference",), "ultrasonics": ("sense/ranges",), "gains": ("control/gains",),
        "monitor": ("safety/status",), "recorder": (), "router": ()}


@dataclass(frozen=True)
class Expect:
    """What must happen when `service` gets `signal`.

    stop: "estop" (an e-stop is engaged and the robot comes to rest), "rest" (the robot comes to rest; an e-stop
    may or may not be engaged), "none" (nothing stops the robot: the run goes on as a clean one), "gone" (the
    plant itself was killed: nobody is left to move the robot; on the robot the axes' own watchdogs disarm the
    motors, tests/integration/test_bridge.py), "blind" (the bus is lost, the supervisor's session too: the
    twin's own log must show its e-stop within own_estop_s of the fault, and if states after the fault are
    seen again they must be at rest (when is hidden by the outage); a blind twin without commander or monitor
    waits for neither, so it may finish the run before the bus is back). deadline_s: wall s from the signal to
    the first engaged e-stop on the bus (stop "estop"). rest_s: run-clock s from the signal to rest (stop
    "estop" or "rest"). exit: the exit codes that tell the truth. failure: the summary's failures must name the
    service (or its key) whenever the exit code is 1; estop: the
    first engaged e-stop must name it. why: the reading of the code this row rests on."""

    stop: str
    exit: frozenset[int]
    deadline_s: float | None = None
    rest_s: float | None = None
    failure: bool = False
    estop: bool = False
    own_estop_s: float | None = None
    why: str = ""


def _e(*codes: int) -> frozenset[int]:
    return frozenset(codes)


# Deadlines: a lost token is noticed at once (a kill: the session closes) or after the services' 1 s zenoh lease (a
# freeze); + 1 s for a loaded 2-core machine. Rest: 2.5 s of run clock covers the 0.30 m budget from 0.5 m/s (about
# 1.6-2.0 s measured, README "Stopping-distance budget") for every target but the twin.
LEASE_S, SLACK_S, REST_S = 1.0, 1.0, 2.5
EXPECT: dict[tuple[str, str], Expect] = {
    ("twin", "KILL"): Expect("gone", _e(1), deadline_s=SLACK_S, failure=True, estop=True,
                             why="the plant's death fails the run (it exited -9); the monitor latches naming it"),
    ("twin", "STOP"): Expect("estop", _e(1, 3), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, estop=True,
                             why="the monitor's 1 s wall deadline on plant states (or its token) latches; the twin "
                                 "obeys the latch when it runs again"),
    ("controller", "KILL"): Expect("estop", _e(1), deadline_s=SLACK_S, rest_s=REST_S, failure=True, estop=True,
                                   why="the twin brakes at once (its commander's token), the monitor latches "
                                       "naming the controller, the supervisor reports it died"),
    ("controller", "STOP"): Expect("estop", _e(1, 3), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, estop=True,
                                   why="its token vanishes after the lease: the twin stops waiting and brakes, the "
                                       "monitor latches naming it"),
    ("reference", "KILL"): Expect("estop", _e(1), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, failure=True,
                                  estop=True,
                                  why="not critical in path stacks: the controller waits for the promised sample, "
                                      "the monitor's 1 s wall deadline on plant states latches naming "
                                      "plan/reference; the controller stops on the stale reference"),
    ("reference", "STOP"): Expect("estop", _e(1, 3), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, estop=True,
                                  why="the promised reference never comes: the controller's wait, then its stop; "
                                      "the monitor names plan/reference"),
    ("planner", "KILL"): Expect("estop", _e(1), deadline_s=SLACK_S, rest_s=REST_S, failure=True, estop=True,
                                why="critical in world stacks: as the reference source"),
    ("planner", "STOP"): Expect("estop", _e(1, 3), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, estop=True,
                                why="critical in world stacks: as the reference source"),
    ("ultrasonics", "KILL"): Expect("estop", _e(1), deadline_s=SLACK_S, rest_s=REST_S, failure=True, estop=True,
                                    why="critical in world stacks; the planner stops without ranges"),
    ("ultrasonics", "STOP"): Expect("estop", _e(1, 3), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, estop=True,
                                    why="critical in world stacks; the planner's wait for ranges runs out"),
    ("gains", "KILL"): Expect("none", _e(1), failure=True,
                              why="killed after its first gains: the controller keeps them and the run completes; "
                                  "a service that died fails the run (services/run/supervise.py)"),
    ("gains", "STOP"): Expect("none", _e(0, 1), failure=True,
                              why="not critical: nothing stops; resumed, it answers at the end (exit 0, the "
                                  "summary's observed counts its lost token; the project's rule, cf. "
                                  "test_camera_loop's stalled localiser) or not yet (exit 1 naming it)"),
    ("monitor", "KILL"): Expect("estop", _e(1), deadline_s=0.3 + SLACK_S, rest_s=REST_S, failure=True, estop=True,
                                why="the twin's and the controller's watch (--monitor-timeout 0.3): a lost monitor "
                                    "is an e-stop naming it"),
    ("monitor", "STOP"): Expect("estop", _e(1, 3), deadline_s=LEASE_S + SLACK_S, rest_s=REST_S, estop=True,
                                why="its verdicts stop (the twin's 1 s wait) and its status ages past 0.3 s: the "
                                    "twin/controller e-stop naming the monitor"),
    ("recorder", "KILL"): Expect("none", _e(1), failure=True,
                                 why="a recorder's loss is a run failure (the recording is incomplete); the robot "
                                     "is not stopped; the MCAP reads back through cushion recover"),
    ("recorder", "STOP"): Expect("none", _e(0, 1), failure=True,
                                 why="not critical: nothing stops; a recording that lacks messages the bus carried "
                                     "(the router's queue to the frozen recorder overflowed: eq28 at 5x real time) "
                                     "fails the run naming the recorder; one that lost none is a clean run"),
    ("router", "KILL"): Expect("blind", _e(1), own_estop_s=0.5, failure=True,
                               why="every service is cut off, the supervisor too (nothing on the bus to measure): "
                                   "the twin's log shows its own e-stop for the lost monitor; the supervisor "
                                   "reports the router lost"),
    ("router", "STOP"): Expect("blind", _e(1), own_estop_s=0.5, failure=True,
                               why="as a killed router for the lease (the twin's own e-stop); then the clients "
                                   "reconnect (the robot seen at rest, or the twin finished meanwhile); every "
                                   "token vanished at once, which names the router"),
}


@dataclass(frozen=True)
class Case:
    service: str
    sig: str  # "KILL" | "STOP"
    scenario: str

    @property
    def name(self) -> str:
        return f"{self.service}-{self.sig.lower()}-{self.scenario}"

    def moment_s(self, seed: int = SEED) -> float:
        """The fault's moment (s, run clock), drawn from the scenario's window with this case's own seed."""
        lo, hi = SCENARIOS[self.scenario].window
        return round(random.Random(f"{seed}:{self.name}").uniform(lo, hi), 3)


def matrix() -> list[Case]:
    """Every case: each service of each scenario, both signals."""
    return [Case(svc, sig, sc) for sc, spec in SCENARIOS.items() for svc in SERVICES if svc in spec.services
            for sig in SIGNALS]


ALWAYS = ("controller", "monitor", "twin", "router")


def selection(n: int = 8, seed: int = SEED) -> list[Case]:
    """The suite's cases: one of each of ALWAYS, then others drawn with `seed`, `n` in all (no camera runs: a
    camera run costs about real time)."""
    rng = random.Random(seed)
    pool = [c for c in matrix() if c.scenario != "camera"]
    out = []
    for svc in ALWAYS:
        out.append(rng.choice([c for c in pool if c.service == svc]))
    rest = [c for c in pool if c not in out and c.service not in ALWAYS]
    out += rng.sample(rest, n - len(out))
    return out


@dataclass
class Outcome:
    """What a case did: figures from the states seen on the bus, the e-stops and their wall arrival.

    The fault's moment is the stamp of the state on whose arrival the signal went; the twin may be a few ticks
    ahead of it, so the times and distances to rest measured from it are upper bounds (the 0.30 m budget from
    the loss itself: tests/integration/test_faults.py).
    """

    case: Case
    code: int
    summary: dict
    t_fault_s: float | None = None  # run clock at the signal
    estop_wall_s: float | None = None  # wall s from the signal to the first engaged e-stop on the bus
    estop: dict | None = None  # that e-stop: source, reason, stamp_s
    rest_s: float | None = None  # run clock s from the signal to rest
    stop_m: float | None = None  # path length from the signal to rest (m)
    speed_at_fault: float | None = None  # m/s
    max_theta_dot_stop: float | None = None  # max |θ̇| from the signal to rest (or the end)
    max_theta_dot: float | None = None  # over the whole run
    recovered: int | None = None  # recorder SIGKILL: state/plant messages the stock reader reads after recovery
    twin_estop_s: float | None = None  # run clock s from the signal to the twin's own e-stop (its log)
    last_seen_s: float | None = None  # run clock s from the signal to the newest state seen
    others_died: list[str] = field(default_factory=list)  # services (not the target) that died
    notes: list[str] = field(default_factory=list)
    run_dir: Path | None = None

    def reason(self) -> str:
        """The e-stop that stopped the run and the failures, one line."""
        parts = []
        if self.estop:
            parts.append(f"e-stop by {self.estop['source']}: {self.estop['reason']}")
        parts += self.summary.get("failures", [])
        return " | ".join(parts) or "-"


def names(service: str, text: str) -> bool:
    """Whether `text` names `service` (its name or one of its keys)."""
    return any(w in text for w in (service, *KEYS[service]))


def run_case(case: Case, out: Path, seed: int = SEED, timeout: float = 180.0) -> Outcome:
    """Run one case; return its outcome (the run directory is `out`)."""
    from services.run.cli import parser, run
    from services.runtime.bus import Node

    spec = SCENARIOS[case.scenario]
    argv = list(spec.argv)
    if case.service == "gains":
        argv[argv.index("--gains") + 1] = "lmi"  # the gain manager runs only for lmi gains
    args = parser().parse_args([*argv, "--out", str(out), "--timeout", str(timeout)])
    t_fault = case.moment_s(seed)
    args.duration = t_fault + spec.after_s
    args.record = case.service == "recorder"  # the recorder costs CPU; it runs when it is the target
    sig = SIGNALS[case.sig]
    seen: dict = {"estops": [], "states": {}}
    cond = threading.Condition()

    def on_estop(msg) -> None:
        with cond:
            seen["estops"].append((time.monotonic(), msg))
            cond.notify_all()

    target_ns = round(t_fault * S)
    armed, fired = threading.Event(), threading.Event()

    def on_state(msg) -> None:  # every state, those the services' stamp horizons refuse after an outage too
        with cond:
            seen["states"][msg.stamp_ns] = msg
            # The signal goes from here, on the state's arrival: a waiting thread woken by it lags the twin by up
            # to ~0.1 s of wall time on a loaded machine (0.5 s of run clock at 5x real time).
            if armed.is_set() and not fired.is_set() and msg.stamp_ns >= target_ns:
                seen["t_fault_ns"], seen["t_wall"] = msg.stamp_ns, time.monotonic()
                stack_ref["s"].kill(case.service, sig)
                fired.set()

    def engaged() -> bool:
        return any(m.engaged for _, m in seen["estops"])

    def vanished(since: float) -> bool:
        with watch_ref["w"].lock:
            return any(t >= since and not alive and (case.service == "router" or svc == case.service)
                       for t, svc, alive in watch_ref["w"].tokens)

    watch_ref: dict = {}
    stack_ref: dict = {}
    probe: list = []

    def hook(stack, watch) -> None:
        watch_ref["w"] = watch
        node = Node("faults", args.robot, stack.client_config("operator"))  # a read-only probe
        node.open()
        probe.append(node)
        node.subscribe("safety/estop", on_estop)
        node.subscribe("state/plant", on_state)
        if case.service == "gains":  # killed after its first gains: the controller has adopted a set
            with watch.cond:
                assert watch.cond.wait_for(lambda: bool(watch.gains), 120), "no gains published"
        stack_ref["s"] = stack
        armed.set()
        assert fired.wait(120), f"the run did not reach t = {t_fault} s"
        t0 = seen["t_wall"]
        if sig != signal.SIGSTOP:
            return
        try:  # frozen until the freeze is noticed (bounded): its token gone, and an e-stop where one is due
            critical = EXPECT[(case.service, case.sig)].stop == "estop"
            deadline = t0 + 8.0
            while time.monotonic() < deadline and not (vanished(t0) and (engaged() or not critical)):
                with cond:
                    cond.wait(0.05)
            seen["held_s"] = time.monotonic() - t0
        finally:
            stack.kill(case.service, signal.SIGCONT)

    try:
        code, summary = run(args, on_started=hook)
    finally:
        for node in probe:
            node.close()
    o = Outcome(case, code, summary, run_dir=out)
    watch = watch_ref.get("w")
    if "t_fault_ns" not in seen or watch is None:
        o.notes.append("the fault was never injected")
        return o
    t_ns, t_wall = seen["t_fault_ns"], seen["t_wall"]
    o.t_fault_s = t_ns / S
    if "held_s" in seen:
        o.notes.append(f"frozen {seen['held_s']:.2f} s wall")
    first = next(((t, m) for t, m in seen["estops"] if m.engaged), None)
    if first is not None:
        o.estop_wall_s = first[0] - t_wall
        o.estop = {"source": first[1].source, "reason": first[1].reason, "stamp_s": first[1].stamp_ns / S}
    with cond:
        raw = dict(seen["states"])
    if len(raw) > len(watch.states):
        o.notes.append(f"{len(raw) - len(watch.states)} states the supervisor refused")
    states = [raw[t] for t in sorted(raw)]
    if states:
        o.max_theta_dot = max(abs(st.Xdot[2]) for st in states)
    after = [st for st in states if st.stamp_ns >= t_ns]
    if after:
        o.last_seen_s = (after[-1].stamp_ns - t_ns) / S
        o.speed_at_fault = math.hypot(after[0].Xdot[0], after[0].Xdot[1])
        rest = next((st for st in after if math.hypot(st.Xdot[0], st.Xdot[1]) < REST and abs(st.Xdot[2]) < REST),
                    None)
        moving = [st for st in after if rest is None or st.stamp_ns <= rest.stamp_ns]
        o.max_theta_dot_stop = max(abs(st.Xdot[2]) for st in moving)
        if rest is not None:
            o.rest_s = (rest.stamp_ns - t_ns) / S
            o.stop_m = sum(math.hypot(b.X[0] - a.X[0], b.X[1] - a.X[1]) for a, b in zip(moving, moving[1:],
                                                                                          strict=False))
    o.others_died = [f for f in summary.get("failures", []) if " died " in f and not f.startswith(case.service)]
    if case.service == "recorder" and case.sig == "KILL":
        o.recovered = recovered_states(out / "run.mcap")
    twin_log = out / "logs" / "twin.log"
    if twin_log.exists():
        hits = re.findall(r"e-stop engaged at t=([0-9.]+) s", twin_log.read_text(errors="replace"))
        if hits:
            o.twin_estop_s = float(hits[0]) - o.t_fault_s
    return o


def recovered_states(mcap: Path) -> int | None:
    """`cushion recover` the killed recording, then count its state/plant messages with the stock MCAP reader (None:
    no recording, or recovery failed)."""
    from mcap.reader import make_reader

    from services.recorder.recover import main as recover

    if not mcap.exists():
        return None
    dst = mcap.with_name("run.recovered.mcap")
    with contextlib.redirect_stdout(io.StringIO()):  # its one line is not the campaign's
        if recover([str(mcap), "-o", str(dst)]) != 0:
            return None
    with open(dst, "rb") as f:
        return sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic.endswith("/state/plant"))


def judge(o: Outcome, expect: Expect | None = None) -> list[str]:
    """What went wrong in a case (empty: it held), against its row of EXPECT."""
    e = expect or EXPECT[(o.case.service, o.case.sig)]
    bad = []
    if o.t_fault_s is None:
        return ["the fault was never injected"]
    if o.others_died:
        bad.append(f"another service died: {o.others_died}")
    crashed = {n: c for n, c in o.summary.get("exit_codes", {}).items() if n != o.case.service and c not in (0, None)}
    if crashed:
        bad.append(f"another service exited non-zero: {crashed}")
    if o.code not in e.exit:
        bad.append(f"exit {o.code}, expected {sorted(e.exit)}")
    if o.summary.get("exit_code") != o.code:
        bad.append(f"summary exit_code {o.summary.get('exit_code')} != {o.code}")
    failures = " | ".join(o.summary.get("failures", []))
    if (o.code == 1) != bool(failures):
        bad.append(f"exit {o.code} with failures {failures!r}")
    stopped_by = o.summary.get("stopped_by")
    if (o.code == 3) and not stopped_by:
        bad.append("exit 3 without stopped_by")
    if e.failure and o.code == 1 and not names(o.case.service, failures):
        bad.append(f"no failure names {o.case.service}: {failures!r}")
    if e.estop:
        if o.estop is None:
            bad.append("no e-stop")
        elif not names(o.case.service, f"{o.estop['source']}: {o.estop['reason']}"):
            bad.append(f"the e-stop does not name {o.case.service}: {o.estop}")
        elif e.deadline_s is not None and o.estop_wall_s > e.deadline_s:
            bad.append(f"e-stop {o.estop_wall_s:.2f} s (wall) after the signal, deadline {e.deadline_s:g} s")
    seen_after = o.last_seen_s is not None and o.last_seen_s > (o.twin_estop_s or 0.0) + 0.5
    if e.stop in ("estop", "rest") or (e.stop == "blind" and seen_after):
        if o.rest_s is None:
            bad.append("the robot never came to rest")
        elif e.rest_s is not None and o.rest_s > e.rest_s:
            bad.append(f"at rest {o.rest_s:.2f} s (run clock) after the signal, bound {e.rest_s:g} s")
    if e.own_estop_s is not None and (o.twin_estop_s is None or not 0 <= o.twin_estop_s <= e.own_estop_s):
        bad.append(f"the twin's log shows no e-stop of its own within {e.own_estop_s:g} s: {o.twin_estop_s}")
    if e.stop == "none":
        if o.case.sig == "STOP" and not o.summary["observed"]["services"].get(o.case.service, {}).get("tokens_lost"):
            bad.append(f"the summary's observed does not show {o.case.service}'s lost token")
        if o.summary.get("stopped_by"):
            bad.append(f"stopped by {o.summary['stopped_by']}, expected no stop")
        if o.summary.get("sim_time_s") is not None and o.summary["observed"]["covered"] < 1.0:
            bad.append(f"the run covered {o.summary['observed']['covered']:.1%}")
    if o.case.service == "recorder" and o.case.sig == "KILL" and not o.recovered:
        bad.append(f"the killed recording does not read back through cushion recover ({o.recovered} states)")
    if o.max_theta_dot_stop is not None and o.max_theta_dot_stop > A_SAFE:
        bad.append(f"|θ̇| {o.max_theta_dot_stop:.3f} rad/s > a during the stop")
    if o.max_theta_dot is not None and o.max_theta_dot > A_SAFE:
        bad.append(f"|θ̇| {o.max_theta_dot:.3f} rad/s > a in the run")
    return bad


def row(o: Outcome, bad: list[str]) -> str:
    """One line of the campaign's table."""
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    return (f"{o.case.name:<28} t={f(o.t_fault_s, '6.3f')}  e-stop {f(o.estop_wall_s, '5.2f')} s wall  "
            f"rest {f(o.rest_s, '5.2f')} s  {f(o.stop_m, '5.3f')} m  |θ̇| {f(o.max_theta_dot_stop, '.3f')}  "
            f"exit {o.code}  {'ok' if not bad else 'BAD: ' + '; '.join(bad)}  [{o.reason()[:160]}]"
            + (f"  (recovered MCAP: {o.recovered} states)" if o.recovered is not None else "")
            + (f"  (twin's own e-stop +{o.twin_estop_s:.3f} s)" if o.twin_estop_s is not None else "")
            + (f"  ({'; '.join(o.notes)})" if o.notes else ""))
