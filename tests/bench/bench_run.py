"""Benchmark: the distributed eq. (28) run against its lockstep floor and the in-process batch of the same cores.

Side by side in one invocation, each repeat:

- the floor: `bench_pingpong`'s state -> command -> state round trip on the bus a run uses (client -> router
  -> client, the run's credentials and ACL), median x the run's ticks (13 601): what the lockstep costs with
  services that do no work;
- the distributed run, `cushion run --scenario eq28 --gains G` (sim clock, recording on; G: paper-safe by
  default), its wall time;
- the in-process batch simulator (`services.sim.batch.simulate`) with the gains the distributed run used
  (read from its summary), so the two compute the same thing: their max |θ̇| must agree to < 1e-9.

The report gives the ratios distributed / floor (issue 15 goal: <= 1.5) and distributed / batch, the real-time
factor, the disagreement, and the CPU time of all the run's processes (services, router, supervisor; start and
stop included) per tick against the floor's per round trip: on a machine whose cores every process shares, the
wall time follows the CPU time. `CUSHION_PROFILE=DIR` in the environment makes every service of the run write
its cProfile to DIR (services.runtime.bus).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time


def main(argv: list[str]) -> int:
    from services.common.gains import Gains
    from services.run.cli import parser, run
    from services.sim.batch import simulate
    from twin.catalog import SETTLE_S

    from .bench_pingpong import EQ28_TICKS, measure

    p = argparse.ArgumentParser(prog="bench_run")
    p.add_argument("--json", action="store_true")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--gains", default="paper-safe", help="the run's --gains (lmi: the batch takes the run's gains)")
    p.add_argument("--pings", type=int, default=1000, help="round trips of each floor measurement")
    args = p.parse_args(argv)

    import os

    batch, dist, floor, rtt, p99, agree, cpu, floor_cpu = [], [], [], [], [], [], [], []
    for i in range(args.repeat):
        f = measure("router", args.pings)
        floor.append(f["eq28_floor_s"])
        rtt.append(f["median_us"])
        p99.append(f["p99_us"])
        floor_cpu.append(f["cpu_us_per_round_trip"])
        t0, c0 = os.times(), time.process_time()
        with tempfile.TemporaryDirectory() as d:
            code, s = run(parser().parse_args(["--scenario", "eq28", "--gains", args.gains, "--out", f"{d}/run{i}"]))
        t1 = os.times()  # every service and the router are children of this process, waited for by now
        cpu.append(t1.children_user + t1.children_system - t0.children_user - t0.children_system
                   + time.process_time() - c0)
        if code != 0:
            raise RuntimeError(f"distributed run failed: {s['failures']}")
        dist.append(s["wall_time_s"])
        g = s["gains"]
        t0 = time.perf_counter()
        res = simulate("eq28", gains=Gains(kp=tuple(g["kp"]), kd=tuple(g["kd"]), source=g["source"]),
                       t_end=65.0 + SETTLE_S)
        batch.append(time.perf_counter() - t0)
        agree.append(abs(s["max_abs_theta_dot"] - res.metrics["max_abs_theta_dot"]))
    med = statistics.median
    out = {
        "sim_time_s": 65.0 + SETTLE_S,
        "ticks": EQ28_TICKS,
        "gains": args.gains,
        "round_trip_us_median": med(rtt),
        "round_trip_us_p99": med(p99),
        "floor_s_median": med(floor),
        "batch_wall_s_median": med(batch),
        "distributed_wall_s_median": med(dist),
        "distributed_wall_s": dist,
        "floor_s": floor,
        "ratio_distributed_over_floor": med(dist) / med(floor),
        "floor_cpu_us_per_round_trip": med(floor_cpu),
        "distributed_cpu_s": med(cpu),
        "distributed_cpu_us_per_tick": 1e6 * med(cpu) / EQ28_TICKS,
        "ratio_cpu_per_tick_over_floor": 1e6 * med(cpu) / EQ28_TICKS / med(floor_cpu),
        "ratio_distributed_over_batch": med(dist) / med(batch),
        "real_time_factor_distributed": (65.0 + SETTLE_S) / med(dist),
        "max_abs_theta_dot_disagreement": max(agree),
        "runs": args.repeat,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"eq28, {out['sim_time_s']:.0f} s of sim time ({EQ28_TICKS} ticks), --gains {args.gains}, "
              f"median of {args.repeat}:")
        print(f"  lockstep floor (round trip {out['round_trip_us_median']:.0f} µs median, p99 "
              f"{out['round_trip_us_p99']:.0f} µs, x ticks)  {out['floor_s_median']:.2f} s")
        print(f"  in-process batch (same cores, same gains, no bus)     {out['batch_wall_s_median']:.2f} s wall")
        print(f"  distributed (services + router, recording on)         {out['distributed_wall_s_median']:.2f} s wall  "
              f"(x{out['ratio_distributed_over_floor']:.2f} the floor, x{out['ratio_distributed_over_batch']:.1f} "
              f"the batch; {out['real_time_factor_distributed']:.1f}x real time)")
        print(f"  CPU, all processes: the run {out['distributed_cpu_us_per_tick']:.0f} µs a tick (start and stop "
              f"included), the floor {out['floor_cpu_us_per_round_trip']:.0f} µs a round trip "
              f"(x{out['ratio_cpu_per_tick_over_floor']:.1f})")
        print(f"  |max θ̇ distributed - batch|                          {out['max_abs_theta_dot_disagreement']:.2e} "
              "rad/s")
    return 0
