"""Benchmark: `cushion sweep` throughput in-process, --jobs 1 against --jobs 2.

Runs the same generated rooms (default 20, seed 1, fuzzy planner, full closed loop with
the dynamic twin) serially and with a two-worker process pool, and reports scenarios per
second for each, the ratio jobs-2 / jobs-1 (ideal 2 on two free cores; pool start-up and
the longest room's tail keep it below that), sim-time per wall-time, and whether the two
sweeps gave identical metrics (they must).
"""

from __future__ import annotations

import argparse
import json
import time


def _sweep(scenarios, planners, options, jobs):
    from services.sim.sweep import run_sweep

    t0 = time.perf_counter()
    rows = run_sweep(scenarios, planners, options, jobs)
    return rows, time.perf_counter() - t0


def _strip(rows):
    return [{p: {k: v for k, v in m.items() if k != "wall_s"} for p, m in r.items()} for r in rows]


def main(argv: list[str]) -> int:
    from twin.rooms import generate_rooms

    p = argparse.ArgumentParser(prog="bench_sweep")
    p.add_argument("--json", action="store_true")
    p.add_argument("--rooms", type=int, default=20)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--planner", choices=["fuzzy", "apf"], default="fuzzy")
    p.add_argument("--time-limit", type=float, default=60.0, help="per-room time limit (s of sim time)")
    args = p.parse_args(argv)

    scenarios = generate_rooms(args.rooms, args.seed)
    options = {"time_limit": args.time_limit}
    rows1, wall1 = _sweep(scenarios, [args.planner], options, 1)
    rows2, wall2 = _sweep(scenarios, [args.planner], options, 2)
    sim_s = sum(r[args.planner]["time_s"] for r in rows1 if "error" not in r[args.planner])
    out = {
        "rooms": args.rooms,
        "planner": args.planner,
        "sim_time_s": sim_s,
        "jobs1_wall_s": wall1,
        "jobs2_wall_s": wall2,
        "jobs1_scenarios_per_s": args.rooms / wall1,
        "jobs2_scenarios_per_s": args.rooms / wall2,
        "speedup_jobs2_over_jobs1": wall1 / wall2,
        "real_time_factor_jobs1": sim_s / wall1,
        "identical": _strip(rows1) == _strip(rows2),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.rooms} generated rooms (seed {args.seed}), {args.planner}, {sim_s:.0f} s of sim time:")
        print(f"  --jobs 1  {wall1:6.2f} s wall  {out['jobs1_scenarios_per_s']:5.2f} scenarios/s  "
              f"({out['real_time_factor_jobs1']:.0f}x real time)")
        print(f"  --jobs 2  {wall2:6.2f} s wall  {out['jobs2_scenarios_per_s']:5.2f} scenarios/s  "
              f"(x{out['speedup_jobs2_over_jobs1']:.2f} the serial sweep)")
        print(f"  identical metrics: {out['identical']}")
    return 0 if out["identical"] else 1
