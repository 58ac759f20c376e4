"""Benchmark: the lockstep floor, the state -> command -> state round trip on the bus a run uses.

Two processes ping-pong the messages of one sim-clock tick: the "twin" side publishes a `PlantState` on
`state/plant` and waits for the `WheelForces` stamped for it on `cmd/wheels`; the "controller" side answers
each state at once (no controller core). Both use the services' own bus layer (`services.runtime.bus.Node`:
the reliable BLOCK publishers, strict decoding and validation), so the round trip is what one tick of a
distributed run costs before any service does its work. Two setups, side by side:

- router: client -> router -> client, the embedded router of `cushion run` (deploy/zenoh/router.json5) with
  the run's security as a run uses it: a fresh password per principal, the ACL from the registry (the twin
  may only put `state/plant`..., the controller `cmd/wheels`...), each side with its `--zenoh-auth` file;
- peer: the two sessions peer to peer, the twin listening on an explicit loopback endpoint and the
  controller connecting to it (no router, multicast scouting off), the twin's session authenticating the
  controller's by user/password and applying the same ACL on its side.

The report gives the round-trip median and p99 (µs, wall, after a warm-up), the CPU time all the processes
of the setup (the router too) spend per round trip, and the floor of an eq28 run: 13 601 ticks x the median.
`bench_run` measures that floor in the same invocation as the run it compares.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

EQ28_TICKS = 13601  # 68 s of sim time at 200 Hz, t = 0 included
MODULE = "tests.bench.bench_pingpong"


def _state(t_ns: int):
    from schemas import PlantState

    return PlantState(stamp_ns=t_ns, X=(1.0, 2.0, 0.3), Xdot=(0.1, -0.2, 0.05), u_applied=(10.0, -20.0, 5.0),
                      saturated=False, cmd_stale=False, estop=False, wheel_speeds=(0.1, 0.2, -0.3), source="twin")


def _direct(args) -> dict:
    """Node.subscribe's keyword for --direct (none without it, so the bench also runs on an older bus layer)."""
    return {"direct": True} if args.direct else {}


def _echo(args, node) -> int:
    """The controller side: answer every state with a command stamped for it, until told to stop."""
    import queue
    import threading

    from schemas import WheelForces

    pub = node.publisher("cmd/wheels")
    done = threading.Event()

    def answer(st) -> None:
        pub.put(WheelForces(stamp_ns=st.stamp_ns, f1=1.0, f2=2.0, f3=3.0, mode="track"))

    states: queue.Queue = queue.Queue()
    node.subscribe("state/plant", states.put if args.handover else answer, **_direct(args))
    node.watch_alive(lambda service, alive: done.set() if service == "twin" and not alive else None)
    node.ready()
    while not done.is_set():  # until the twin side has gone
        if not args.handover:
            done.wait(args.timeout)
            break
        try:
            answer(states.get(timeout=0.2))
        except queue.Empty:
            pass
    return 0


def _ping(args, node) -> int:
    """The twin side: n round trips, one state out, wait for its command; print the round trips (ns) as JSON."""
    import threading

    from services.runtime.bus import wait_alive

    cond = threading.Condition()
    got: set[int] = set()

    def on_cmd(msg) -> None:
        with cond:
            got.add(msg.stamp_ns)
            cond.notify()

    pub = node.publisher("state/plant")
    node.subscribe("cmd/wheels", on_cmd, **_direct(args))
    node.ready()
    if wait_alive(node, ["controller"], args.timeout):
        print(json.dumps({"error": "controller side not alive"}), flush=True)
        return 1
    time.sleep(0.2)  # the controller's subscriber reaches us through the router
    rtts = []
    watch = args.watch_pids  # "@FILE": read them from FILE (written once the controller side started)
    watch = Path(watch[1:]).read_text() if watch.startswith("@") else watch
    pids = ["self", *(p for p in watch.split(",") if p)]
    for i in range(args.warmup + args.n):
        if i == args.warmup:
            cpu0 = _cpu_s(pids)
        t = (i + 1) * 5_000_000
        t0 = time.perf_counter_ns()
        pub.put(_state(t))
        with cond:
            if not cond.wait_for(lambda t=t: t in got, timeout=args.timeout):
                print(json.dumps({"error": f"no command for tick {i}"}), flush=True)
                return 1
            got.discard(t)
        if i >= args.warmup:
            rtts.append(time.perf_counter_ns() - t0)
    cpu = _cpu_s(pids) - cpu0
    print(json.dumps({"rtt_ns": rtts, "cpu_s": cpu}), flush=True)
    return 0


def _cpu_s(pids: list[str]) -> float:
    """CPU seconds (user + system) so far of these processes ("self": this one), from /proc."""
    import os

    total = 0.0
    for pid in pids:
        try:
            stat = open(f"/proc/{pid}/stat").read()  # noqa: SIM115 - one read
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def child(argv: list[str]) -> int:
    """One side of the ping-pong (a separate process, started by `measure`)."""
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, zenoh_config

    p = service_parser("bench_pingpong", "one side of the ping-pong")
    p.add_argument("--role", choices=["twin", "controller"], required=True)
    p.add_argument("-n", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--timeout", type=float, default=30.0)
    p.add_argument("--watch-pids", default="", help="twin side: also count these processes' CPU (the router, "
                   "the controller side), comma-separated, or @FILE holding them")
    p.add_argument("--direct", action="store_true", help="both sides' callbacks on zenoh's network thread "
                   "(Node.subscribe(direct=True)), not on a Python thread of their own")
    p.add_argument("--handover", action="store_true", help="controller side: answer from the main thread, the "
                   "state handed over by a queue (as the services do), not in the zenoh callback")
    args = p.parse_args(argv)
    with Node(args.role, args.robot, zenoh_config(args)) as node:
        return (_ping if args.role == "twin" else _echo)(args, node)


def _summary(rtt_ns: list[int], cpu_s: float) -> dict:
    us = sorted(r / 1e3 for r in rtt_ns)
    return {"n": len(us), "median_us": statistics.median(us), "p99_us": us[min(len(us) - 1, int(0.99 * len(us)))],
            "mean_us": statistics.fmean(us), "eq28_floor_s": EQ28_TICKS * statistics.median(us) / 1e6,
            "cpu_us_per_round_trip": 1e6 * cpu_s / max(len(us), 1)}


def measure(setup: str, n: int = 2000, warmup: int = 200, timeout: float = 60.0, handover: bool = False,
            direct: bool = False) -> dict:
    """Round trips in `setup` ("router" or "peer"), secured as a run is; the summary (µs) and the eq28 floor (s)."""
    import subprocess

    from services.runtime.launch import Stack, free_port
    from services.runtime.security import prepare

    with tempfile.TemporaryDirectory() as d:
        sec = prepare(Path(d) / "zenoh", ["twin", "controller"], "usrpwd")
        with Stack(Path(d) / "logs", security=sec) as stack:
            common = ["-n", str(n), "--warmup", str(warmup), "--timeout", str(timeout),
                      *(["--handover"] if handover else []), *(["--direct"] if direct else [])]
            if setup == "router":
                stack.start_router()
                ctl = stack.start("controller", ["--role", "controller", *common], module=MODULE)
                pids = f"{stack.procs['router'].pid},{ctl.pid}"
                twin = stack.start("twin", ["--role", "twin", "--watch-pids", pids, *common], module=MODULE)
            elif setup == "peer":
                port = free_port()
                ep = f"tcp/127.0.0.1:{port}"
                # The twin's session is the listening side: it checks the controller's password against the run's
                # users.txt and applies the run's ACL to what the controller's session sends (router.json holds
                # both; only the mode and the endpoint differ from the router's).
                # (the process is named router#twin, so the stack hands it router.json as its --zenoh-auth)
                pid_file = Path(d) / "pids"  # the controller side's pid, for the twin side's CPU count
                twin = stack.start("router#twin", ["--role", "twin", "--mode", "peer", "--listen", ep,
                                                   "--watch-pids", f"@{pid_file}", *common], module=MODULE,
                                   connect=False)
                ctl = stack.start("controller", ["--role", "controller", "--mode", "peer", "--connect", ep, *common],
                                  module=MODULE, connect=False)
                pid_file.write_text(str(ctl.pid))
            else:
                raise ValueError(f"unknown setup {setup!r}")
            try:
                code = twin.popen.wait(timeout + 30)
            except subprocess.TimeoutExpired:
                code = None
            out = twin.log_path.read_text(errors="replace").strip().splitlines()
            result = next((json.loads(line) for line in reversed(out) if line.startswith("{")), None)
            if code != 0 or result is None or "rtt_ns" not in result:
                raise RuntimeError(f"ping-pong ({setup}) failed (exit {code}): {out[-5:]}")
    return _summary(result["rtt_ns"], result["cpu_s"])


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench_pingpong")
    p.add_argument("--json", action="store_true")
    p.add_argument("-n", type=int, default=2000, help="round trips per setup (after 200 of warm-up)")
    p.add_argument("--setups", default="router,peer")
    args = p.parse_args(argv)
    out = {s: measure(s, args.n) for s in args.setups.split(",")}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"state/plant -> cmd/wheels -> state round trip, two processes, {args.n} round trips each:")
    for s, r in out.items():
        what = "client -> router -> client, usrpwd + ACL" if s == "router" else "peer to peer, usrpwd + ACL"
        print(f"  {s:6s} ({what:42s}) median {r['median_us']:7.0f} µs  p99 {r['p99_us']:7.0f} µs  "
              f"CPU {r['cpu_us_per_round_trip']:5.0f} µs a round trip (all processes)  "
              f"eq28 floor ({EQ28_TICKS} ticks x median) {r['eq28_floor_s']:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(child(sys.argv[1:]))
