"""Benchmark: the distributed eq. (28) run against the in-process batch simulator of the same cores.

Both run the same 68 s (65 s path + 3 s settle) with the same cores side by
side in one invocation; the report gives each wall time, the ratio
distributed / in-process (the cost of the bus and the processes), and the
real-time factor sim s / wall s of the distributed run (issue goal: the
65 s path under 30 s of wall time on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time


def main(argv: list[str]) -> int:
    from services.run.cli import parser, run
    from services.sim.batch import simulate
    from twin.catalog import SETTLE_S

    p = argparse.ArgumentParser(prog="bench_run")
    p.add_argument("--json", action="store_true")
    p.add_argument("--repeat", type=int, default=2)
    args = p.parse_args(argv)

    batch, dist, agree = [], [], []
    for i in range(args.repeat):
        t0 = time.perf_counter()
        res = simulate("eq28", t_end=65.0 + SETTLE_S)
        batch.append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as d:
            code, s = run(parser().parse_args(["--scenario", "eq28", "--out", f"{d}/run{i}"]))
        if code != 0:
            raise RuntimeError(f"distributed run failed: {s['failures']}")
        dist.append(s["wall_time_s"])
        agree.append(abs(s["max_abs_theta_dot"] - res.metrics["max_abs_theta_dot"]))
    out = {
        "sim_time_s": 65.0 + SETTLE_S,
        "batch_wall_s_median": statistics.median(batch),
        "distributed_wall_s_median": statistics.median(dist),
        "ratio_distributed_over_batch": statistics.median(dist) / statistics.median(batch),
        "real_time_factor_distributed": (65.0 + SETTLE_S) / statistics.median(dist),
        "max_abs_theta_dot_disagreement": max(agree),
        "runs": args.repeat,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"eq28, {out['sim_time_s']:.0f} s of sim time, median of {args.repeat}:")
        print(f"  in-process batch (same cores, no bus)  {out['batch_wall_s_median']:.2f} s wall")
        print(f"  distributed (4 processes + router)     {out['distributed_wall_s_median']:.2f} s wall  "
              f"(x{out['ratio_distributed_over_batch']:.1f} the batch; "
              f"{out['real_time_factor_distributed']:.1f}x real time)")
        print(f"  |max θ̇ distributed - batch|            {out['max_abs_theta_dot_disagreement']:.2e} rad/s")
    return 0
