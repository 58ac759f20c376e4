"""Benchmark: stopping distance and time at 0.5 m/s after a lost controller, a lost reference or an e-stop.

Each case runs eq. (28) with the paper's safe gains (the robot moves at 0.5 m/s from the start) on
the sim clock and, at t = 5 s, SIGKILLs the controller, SIGKILLs the reference source, or engages
the e-stop with `cushion estop` (the monitor enforces). From the states the twin published it
reports, per case: the loss instant (sim s: the first tick without the controller's command; the
reference sample promised and never sent; the first state that reports the e-stop), the distance
travelled from it to rest (m, speed < 0.01 m/s and |θ̇| < 0.01 rad/s), the time to rest (s) and the
largest |θ̇| during the stop (rad/s). The README's stopping-distance budget is checked against these.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading

REST = 0.01  # m/s and rad/s: at rest
KILL_AT_NS = 5_000_000_000


def _session(stack):
    import zenoh

    return zenoh.open(stack.client_config("operator"))  # a read-only probe (every principal may read)


def stop_figures(states: list, t_loss_ns: int) -> dict:
    """Distance (m, path length), time (s) and max |θ̇| (rad/s) from t_loss_ns to the first state at rest."""
    after = [st for st in states if st.stamp_ns >= t_loss_ns]
    dist, rest = 0.0, None
    for a, b in zip(after, after[1:], strict=False):
        if math.hypot(a.Xdot[0], a.Xdot[1]) < REST and abs(a.Xdot[2]) < REST:
            rest = a
            break
        dist += math.hypot(b.X[0] - a.X[0], b.X[1] - a.X[1])
    during = [st for st in after if rest is None or st.stamp_ns <= rest.stamp_ns]
    return {"t_loss_s": t_loss_ns / 1e9, "distance_m": dist if rest else None,
            "time_s": (rest.stamp_ns - t_loss_ns) / 1e9 if rest else None,
            "max_abs_theta_dot": max(abs(st.Xdot[2]) for st in during)}


def run_case(case: str, out: str) -> dict:
    from schemas import Keys, WheelForces, codec
    from services.run.cli import parser, run

    seen: dict = {"cmds": []}
    lock = threading.Lock()

    def hook(stack, watch):
        seen["watch"] = watch
        s = seen["session"] = _session(stack)

        def on_cmd(sample):
            msg = codec.decode(WheelForces, sample.payload.to_bytes())
            with lock:
                seen["cmds"].append(msg.stamp_ns)
        seen["sub"] = s.declare_subscriber(Keys("r1")["cmd/wheels"], on_cmd)
        assert watch.wait_state(KILL_AT_NS, timeout=120), "the run did not reach t = 5 s"
        if case == "controller-kill":
            stack.kill("controller", signal.SIGKILL)
        elif case == "reference-kill":
            stack.kill("reference", signal.SIGKILL)
        else:
            subprocess.run([sys.executable, "-m", "services.monitor.estop_cli", "--connect", stack.endpoint,
                            *stack.auth_args("operator"), "--reason", "bench"],
                           check=False, capture_output=True, timeout=30)

    args = parser().parse_args(["--scenario", "eq28", "--gains", "paper-safe", "--out", out, "--no-record"])
    args.duration = 12.0
    code, summary = run(args, on_started=hook)
    seen["sub"].undeclare()
    seen["session"].close()
    watch = seen["watch"]
    states = [watch.states[t] for t in sorted(watch.states)]
    if case == "controller-kill":
        with lock:
            t_loss = max(seen["cmds"]) + 5_000_000
    elif case == "reference-kill":
        last = watch.refs[max(watch.refs)]
        t_loss = last.next_ns or last.stamp_ns
    else:
        t_loss = next(st.stamp_ns for st in states if st.estop)
    return {"case": case, "exit_code": code, **stop_figures(states, t_loss)}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench_stop")
    p.add_argument("--json", action="store_true")
    p.add_argument("cases", nargs="*", default=["controller-kill", "reference-kill", "estop"])
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for i, case in enumerate(args.cases):
            rows.append(run_case(case, f"{d}/{i}"))
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(f"{r['case']:16s} loss at {r['t_loss_s']:.3f} s: stops in {r['distance_m']} m, {r['time_s']} s; "
                  f"max |θ̇| {r['max_abs_theta_dot']:.4f} rad/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
