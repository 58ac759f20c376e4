"""Benchmark: the twin (wall clock) and the motor bridge with the simulated ODrive, side by side, full length.

eq28 with `--gains paper-safe` (68 s) and paper-sim with the fuzzy planner and the ultrasonic rangers (until
arrival, ~36 s), each on `--plant twin --clock wall` and on `--plant robot`, enforcing monitor. The table
(`tests/bridge_world.py`): max |θ̇|, RMSE (eq28), arrival and min clearance from `sim/truth` (paper-sim),
collisions, the rates of state/plant, cmd/wheels, sim/truth and sense/ranges, and the CAN frame rates of the
simulated ODrive (frames in / out) and the bridge (frames in), over 20 s of wall time from 1 s after the first
state. The robot's CAN timeouts are the loaded-machine
ones (`LOADED_TIMEOUTS`). About 4 minutes of wall time.
"""

from __future__ import annotations

import argparse
import json
import tempfile

CASES = (("eq28", ["--scenario", "eq28", "--gains", "paper-safe"]),
         ("paper-sim", ["--scenario", "paper-sim", "--planner", "fuzzy"]))


def main(argv: list[str]) -> int:
    from services.run.cli import parser
    from tests.bridge_world import loaded_stack, side_run, table

    p = argparse.ArgumentParser(prog="bench_bridge_world")
    p.add_argument("--json", action="store_true")
    p.add_argument("--only", choices=[c[0] for c in CASES], help="one scenario only")
    p.add_argument("--monitor", choices=["enforce", "observe"], default="enforce")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        stack = loaded_stack(d)

        def make(*a, name="run"):
            return parser().parse_args([*a, "--out", f"{d}/{name}"])

        for name, case in CASES:
            if args.only and name != args.only:
                continue
            for plant in ("twin", "robot"):
                extra = ["--clock", "wall"] if plant == "twin" else ["--plant", "robot", "--stack", stack]
                res = side_run(make, [*case, *extra, "--no-record", "--monitor", args.monitor], f"{name}-{plant}",
                               window_s=20.0)
                res["row"]["failures"] = res["summary"]["failures"]
                res["row"]["stopped_by"] = res["summary"]["stopped_by"]
                rows.append(res["row"])
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        print(table(rows))
        for r in rows:
            if r["code"] != 0:
                print(f"{r['scenario']} {r['plant']}: exit {r['code']}: {r['failures'] or r['stopped_by']}")
    return 0 if all(r["code"] == 0 for r in rows) else 1
