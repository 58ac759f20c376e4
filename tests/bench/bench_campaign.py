"""Benchmark: the 1000-run randomized campaign (`cushion campaign --runs 1000 --seed 0 --jobs 2`).

Runs the campaign in-process on two workers and reports its totals (runs, reached, |θ̇| > a runs
and samples under gains that claim the bound, expected violations of paper-unconstrained,
collisions, timeouts, failures), the wall time, the CPU time of the workers, runs per second and
the slowest group. Exit code 1 when the campaign has a failure (a |θ̇| violation under claiming
gains, a collision or a crashed run), as `cushion campaign` itself.
"""

from __future__ import annotations

import argparse
import json
import resource
import time


def main(argv: list[str]) -> int:
    from services.sim import campaign as cp

    p = argparse.ArgumentParser(prog="bench_campaign")
    p.add_argument("--json", action="store_true")
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--time-limit", type=float, default=cp.DEFAULT_TIME_LIMIT_S)
    args = p.parse_args(argv)

    cases = [cp.draw_case(args.seed, i, args.time_limit) for i in range(args.runs)]
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    gains = cp.gain_table()
    results = cp.run_cases(cases, gains, args.jobs)
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    doc = cp.document(cases, results, {"seed": args.seed, "runs": args.runs, "time_limit_s": args.time_limit,
                                       "jobs": args.jobs, "wall_time_s": wall})
    t = doc["totals"]
    slowest = max(doc["groups"].items(), key=lambda kv: kv[1]["wall_s"] / kv[1]["runs"])
    out = {
        **{k: t[k] for k in ("runs", "reached", "claimed_violated_runs", "claimed_violations",
                             "expected_violated_runs", "collisions", "timeouts", "crashed", "failures")},
        "jobs": args.jobs,
        "wall_s": wall,
        "worker_cpu_s": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        "runs_per_s": args.runs / wall,
        "sim_time_s": sum(g["sim_time_s"] for g in doc["groups"].values()),
        "slowest_group": slowest[0],
        "slowest_group_mean_run_s": slowest[1]["wall_s"] / slowest[1]["runs"],
        "failing_cases": [f["command"] for f in doc["failures"]],
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(cp.table(doc))
        print(f"{args.runs} runs in {wall:.1f} s wall on {args.jobs} workers ({out['runs_per_s']:.2f} runs/s, "
              f"workers' CPU {out['worker_cpu_s']:.0f} s, {out['sim_time_s']:.0f} s of sim time)")
    return 1 if t["failures"] else 0
