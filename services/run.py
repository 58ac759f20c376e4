"""`cushion run`: the distributed stack end to end, every service in its own process.

An embedded router (or `--connect` to an existing one), then the
controller, the reference source and the plant twin, each a separate OS
process; a supervisor session watches the bus (it counts every message on
every key and keeps the states and references), waits for the twin to
finish the scenario, collects every service's diagnostics, stops everything
with SIGTERM and writes `runs/<name>/summary.json`.

Exit codes: 0 the run completed; 1 the run failed (a service died, a wait
ran out, a fault was reported); 2 bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from schemas import PlantState, Reference, SchemaError, ServiceStatus, codec, relative, type_for

from .bus import Node, build_config
from .config import _Parser
from .errors import ConfigError
from .launch import Stack

A_DEFAULT = math.pi / 6


@dataclass
class BusWatch:
    """Everything the supervisor saw on the bus: counts per key, states, references, diagnostics."""

    robot: str
    counts: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)
    states: dict[int, PlantState] = field(default_factory=dict)
    refs: dict[int, Reference] = field(default_factory=dict)
    diags: dict[str, ServiceStatus] = field(default_factory=dict)
    last_state_ns: int = -1
    lock: threading.Lock = field(default_factory=threading.Lock)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        rel = relative(self.robot, str(sample.key_expr))
        with self.lock:
            self.counts[rel] = self.counts.get(rel, 0) + 1
        try:
            tp = type_for(rel)
            msg = codec.decode(tp, sample.payload.to_bytes())
        except (SchemaError, ValueError):
            with self.lock:
                self.bad[rel] = self.bad.get(rel, 0) + 1
            return
        if isinstance(msg, PlantState):
            self.states[msg.stamp_ns] = msg  # a re-sent state has the same stamp: keep one
            with self.cond:
                self.last_state_ns = max(self.last_state_ns, msg.stamp_ns)
                self.cond.notify_all()
        elif isinstance(msg, Reference):
            self.refs[msg.stamp_ns] = msg
        elif isinstance(msg, ServiceStatus):
            self.diags[msg.service] = msg

    def wait_state(self, stamp_ns: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.last_state_ns >= stamp_ns, timeout)


def metrics_from(watch: BusWatch, a: float) -> dict:
    """Tracking metrics of a run from the recorded states and references (order-independent)."""
    from services.controller.core import RefSample, reference_at
    from twin.metrics import RunMetrics

    m = RunMetrics(a)
    ref_stamps = np.array(sorted(watch.refs), dtype=np.int64)
    t0 = min(watch.states) if watch.states else 0  # wall-clock stamps are epoch ns
    for t in sorted(watch.states):
        s = watch.states[t]
        Xd = None
        if len(ref_stamps):
            i = int(np.searchsorted(ref_stamps, t, side="right")) - 1
            if i >= 0:
                r = watch.refs[int(ref_stamps[i])]
                Xd, _, _ = reference_at(RefSample(r.stamp_ns, np.array(r.Xd), np.array(r.Xd_dot),
                                                  np.array(r.Xd_ddot), r.next_ns, r.mode), t)
        m.add((t - t0) / 1e9, np.array(s.X), np.array(s.Xdot), Xd, saturated=s.saturated, cmd_stale=s.cmd_stale,
              u=np.array(s.u_applied))
    return m.result()


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cushion run", description="Run a scenario on the distributed stack (every service a process).")
    p.add_argument("--scenario", default="eq28", help="eq28 | eq13-step (fixed paths of the paper)")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim", help="sim: lockstep, repeatable (default)")
    p.add_argument("--load-kg", type=float, default=60.0, help="true user load m in kg (the controller assumes 60)")
    p.add_argument("--gains", default="paper-safe", help="paper-safe | paper-unconstrained")
    p.add_argument("--out", help="run directory (default runs/<scenario>-<gains>-<load>kg-<clock>)")
    p.add_argument("--connect", help="use this router endpoint instead of starting an embedded one")
    p.add_argument("--robot", default="r1")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--duration", type=float, help="run length on the run's clock (s); default: the scenario's")
    p.add_argument("--timeout", type=float, default=600.0, help="wall-time bound on the whole run (s)")
    return p


def check_args(args: argparse.Namespace):
    """Validate arguments before anything starts (ConfigError = one line, exit 2)."""
    from services.controller.core import GAIN_PRESETS
    from twin.catalog import UnknownScenario, resolve

    if not (math.isfinite(args.load_kg) and 0 <= args.load_kg <= 200):
        raise ConfigError(f"--load-kg must be between 0 and 200 kg, got {args.load_kg:g}")
    if args.gains not in GAIN_PRESETS:
        raise ConfigError(f"unknown --gains {args.gains!r} (known: {', '.join(sorted(GAIN_PRESETS))})")
    if not (args.timeout > 0):
        raise ConfigError("--timeout must be positive")
    if args.duration is not None and not (0 < args.duration <= 3600):
        raise ConfigError(f"--duration must be in (0, 3600] s, got {args.duration:g}")
    try:
        spec = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    if spec.kind != "path":
        raise ConfigError(f"scenario {args.scenario!r} needs the planner, which this build does not run yet")
    return spec, GAIN_PRESETS[args.gains]


def run(args: argparse.Namespace, on_started=None) -> tuple[int, dict]:
    """Run the stack; return (exit code, summary). `on_started(stack, watch)` is a test hook."""
    spec, gains = check_args(args)
    name = args.out or f"runs/{args.scenario}-{args.gains}-{args.load_kg:g}kg-{args.clock}"
    out = Path(name)
    out.mkdir(parents=True, exist_ok=True)
    t_wall0 = time.monotonic()
    failures: list[str] = []
    watch = BusWatch(args.robot)
    with Stack(out / "logs", robot=args.robot, endpoint=args.connect) as stack:
        if args.connect is None:
            stack.start_router()
        with Node("run", args.robot, build_config(connect=[stack.endpoint])) as sup:
            sup.session.declare_subscriber(sup.keys.all, watch.on_sample)
            common = ["--scenario", args.scenario, "--clock", args.clock]
            stack.start("controller", ["--gains", args.gains, "--clock", args.clock])
            stack.start("reference", common)
            twin_args = [*common, "--load-kg", str(args.load_kg), "--wait-for", "controller,reference"]
            if args.duration is not None:
                twin_args += ["--duration", str(args.duration)]
            stack.start("twin", twin_args)
            if on_started is not None:
                on_started(stack, watch)
            code = stack.wait("twin", args.timeout)
            if code is None:
                failures.append(f"twin did not finish within {args.timeout} s")
            elif code != 0:
                failures.append(f"twin exited with code {code}: {stack.procs['twin'].tail(3)}")
            for svc, proc in stack.procs.items():
                if svc not in ("twin",) and not proc.alive():
                    failures.append(f"{svc} died (exit {proc.popen.returncode}): {proc.tail(3)}")
            for svc in ("controller", "reference"):
                if stack.procs[svc].alive():
                    for st in sup.get(f"diag/{svc}", ServiceStatus, timeout=2.0):
                        watch.diags[svc] = st
            time.sleep(0.05)  # let the twin's final diag sample arrive
        codes = stack.stop_all()
    wall = time.monotonic() - t_wall0
    summary = summarize(args, spec, gains, watch, wall, codes, failures, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return (1 if failures else 0), summary


def summarize(args, spec, gains, watch: BusWatch, wall_s: float, codes, failures, out_dir: Path) -> dict:
    met = metrics_from(watch, A_DEFAULT)
    twin_diag = watch.diags.get("twin")
    rejected = {svc: sum(d.rejected.values()) for svc, d in sorted(watch.diags.items())}
    last = max(watch.states) if watch.states else 0
    path_end = spec.source.sample(spec.source.duration)[0]
    final_err = None
    if watch.states:
        final = watch.states[last].X
        final_err = float(math.hypot(final[0] - path_end[0], final[1] - path_end[1]))
    return {
        "scenario": args.scenario,
        "run_dir": str(out_dir),
        "clock": args.clock,
        "load_kg": args.load_kg,
        "a": A_DEFAULT,
        "gains": {"kp": list(gains.kp), "kd": list(gains.kd), "source": args.gains, "note": gains.source},
        "reached_goal": bool(final_err is not None and final_err <= 0.3 and not failures),
        "sim_time_s": last / 1e9 if args.clock == "sim" else (last - min(watch.states)) / 1e9 if watch.states else 0.0,
        "wall_time_s": round(wall_s, 3),
        "max_abs_theta_dot": met["max_abs_theta_dot"],
        "theta_dot_violations": met["theta_dot_violations"],
        "rmse": met["rmse"],
        "final_error_m": final_err,
        "saturated_steps": met["saturated_steps"],
        "max_abs_wheel_force": met["max_abs_wheel_force"],
        "cmd_stale": {
            "stale_steps": met.get("stale_steps", 0),
            "first_stale_t_s": met.get("first_stale_t_s"),
            "lockstep_timeouts": int(twin_diag.extra.get("lockstep_timeouts", 0)) if twin_diag else None,
            "events": list(twin_diag.events) if twin_diag else [],
        },
        "messages": dict(sorted(watch.counts.items())),
        "rejected_messages": sum(rejected.values()) + sum(watch.bad.values()),
        "rejected_by_service": rejected,
        "events": {svc: list(d.events) for svc, d in sorted(watch.diags.items()) if d.events},
        "exit_codes": codes,
        "failures": failures,
    }


def _f(v, fmt: str = ".4f") -> str:
    return "n/a" if v is None else format(v, fmt)


def format_summary(s: dict) -> str:
    g = s["gains"]
    lines = [
        f"scenario {s['scenario']}  clock {s['clock']}  true load {s['load_kg']:g} kg  gains {g['source']}",
        f"  Kp = diag{tuple(g['kp'])}  Kd = diag{tuple(g['kd'])}",
        f"  reached goal      {'yes' if s['reached_goal'] else 'NO'}  (final error {_f(s['final_error_m'], '.3f')} m)",
        f"  sim time          {s['sim_time_s']:.2f} s in {s['wall_time_s']:.2f} s wall",
        f"  max |θ̇|           {s['max_abs_theta_dot']:.4f} rad/s  (a = {s['a']:.4f}; "
        f"{s['theta_dot_violations']} samples over a)",
        f"  RMSE              x {_f(s['rmse']['x'])} m  y {_f(s['rmse']['y'])} m  θ {_f(s['rmse']['theta'])} rad",
        f"  saturated steps   {s['saturated_steps']}",
        f"  command stale     {s['cmd_stale']['stale_steps']} steps"
        + (f" (first at t = {s['cmd_stale']['first_stale_t_s']:.3f} s)" if s["cmd_stale"]["stale_steps"] else ""),
        f"  rejected messages {s['rejected_messages']}",
        "  messages          " + ", ".join(f"{k} {v}" for k, v in s["messages"].items()),
    ]
    for f in s["failures"]:
        lines.append(f"  FAILURE: {f}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    code, summary = run(args)
    print(json.dumps(summary, indent=2, sort_keys=True) if args.json else format_summary(summary))
    if not args.json:
        print(f"  summary written to {summary['run_dir']}/summary.json")
    return code


if __name__ == "__main__":
    from .config import service_main

    service_main(main)
    sys.exit(0)
