"""Benchmark: the whole fault campaign, every service x SIGKILL and SIGSTOP x eq28, paper-sim and a camera run.

Each case (tests/fault_campaign.py) sends the signal at a seeded random moment of a short run and prints one row:
the run clock at the fault, the wall time to the first e-stop on the bus, the run-clock time and path length to
rest, the largest |θ̇| during the stop, the exit code, whether the case held against its row of the expected
outcomes (`EXPECT`), and the reason (the e-stop that stopped the run, and the failures). A summary line follows.
The suite runs a seeded selection of these (tests/integration/test_fault_campaign.py). With --json: one object
{"cases": [...], "held": n, "total": n, "wall_s": s}. `--only NAME ...` runs the named cases
(e.g. controller-kill-eq28); `--seed N` draws other moments.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    from tests.fault_campaign import SEED, judge, matrix, row, run_case

    p = argparse.ArgumentParser(prog="python -m tests.bench faults")
    p.add_argument("--json", action="store_true")
    p.add_argument("--only", nargs="*", default=[], metavar="NAME", help="run only these cases")
    p.add_argument("--seed", type=int, default=SEED)
    p.add_argument("--keep", help="keep the run directories under this folder")
    a = p.parse_args(argv)
    cases = [c for c in matrix() if not a.only or c.name in a.only]
    t0 = time.monotonic()
    rows, held = [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for c in cases:
            t = time.monotonic()
            o = run_case(c, Path(a.keep or tmp) / c.name, seed=a.seed)
            bad = judge(o)
            held += not bad
            rows.append({"case": c.name, "t_fault_s": o.t_fault_s, "estop_wall_s": o.estop_wall_s,
                         "rest_s": o.rest_s, "stop_m": o.stop_m, "speed_at_fault": o.speed_at_fault,
                         "max_abs_theta_dot_stop": o.max_theta_dot_stop, "exit": o.code, "reason": o.reason(),
                         "twin_estop_s": o.twin_estop_s, "recovered_states": o.recovered, "notes": o.notes,
                         "bad": bad, "wall_s": round(time.monotonic() - t, 2)})
            if not a.json:
                print(row(o, bad), flush=True)
    wall = time.monotonic() - t0
    if a.json:
        print(json.dumps({"cases": rows, "held": held, "total": len(rows), "wall_s": round(wall, 1)}, indent=2))
    else:
        worst = max((r["max_abs_theta_dot_stop"] for r in rows if r["rest_s"] is not None), default=0.0)
        far = max((r["stop_m"] or 0.0 for r in rows), default=0.0)
        print(f"{held}/{len(rows)} cases held in {wall:.0f} s wall (seed {a.seed}); farthest stop {far:.3f} m, "
              f"largest |θ̇| during a stop {worst:.3f} rad/s")
    return 0 if held == len(rows) else 1
