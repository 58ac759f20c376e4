"""Benchmark: `cushion sweep` throughput in-process, this tree against a pinned baseline, --jobs 1 and 2.

The same generated rooms (default 20, seed 1, fuzzy planner, paper-safe gains, full closed loop
with the dynamic twin) are swept four times, each in a fresh subprocess, interleaved so a change
in the machine's load hits both sides alike: the baseline revision with --jobs 1, this tree with
--jobs 1, then both with --jobs 2. The baseline is the tree at `--baseline-rev` (default: main
before the issue-15 sweep work), extracted with `git archive` into a temporary directory;
`--baseline-rev none` skips it.

With --repeat N (default 2) the four sweeps run N times, interleaved, and each figure is the
least over the rounds (the metrics must be the same every round). Reported per sweep: wall
time, CPU time (the process and its workers), sim time per wall
second ("× real time"; goal >= 500 on 2 cores with --jobs 2) and sim time per CPU second (the
per-tick cost, robust to other load on the machine); the ratios this tree / baseline and
jobs 2 / jobs 1; and whether the metrics agree: this tree's --jobs 1 and --jobs 2 must be
identical (exit code 1 otherwise), and against the baseline every count and flag must be equal
and the largest relative difference of a float field is shown (the fuzzy planner's closed-form
centroid changes last digits; apf is bit-identical).

    python -m tests.bench.bench_sweep [--rooms 20] [--seed 1] [--planner fuzzy|apf]
        [--time-limit 60] [--baseline-rev REV|none] [--repeat 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BASELINE_REV = "796e857"  # main before the issue-15 sweep work (the 86x-real-time figure)

# Runs in the subprocess, against whatever tree is first on PYTHONPATH.
_WORKER = r"""
import json, resource, sys, time
from twin.rooms import generate_rooms
from services.sim.sweep import run_sweep
rooms, seed, planner = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
limit, jobs = float(sys.argv[4]), int(sys.argv[5])
scenarios = generate_rooms(rooms, seed)
opts = {"gains": "paper-safe", "planner_period_s": 0.05, "time_limit": limit}
c0, w0 = time.process_time(), time.perf_counter()
rows = run_sweep(scenarios, [planner], opts, jobs)
wall = time.perf_counter() - w0
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
cpu = time.process_time() - c0 + ch.ru_utime + ch.ru_stime
for r in rows:
    for m in r.values():
        m.pop("wall_s", None)
sim = sum(r[planner]["time_s"] for r in rows if "error" not in r[planner])
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "sim_s": sim, "rows": rows}))
"""


def _baseline_tree(rev: str, dest: Path) -> str | None:
    """Extract `rev` of this repository into dest; None (and why on stderr) if git cannot."""
    try:
        data = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", rev],
                              check=True, capture_output=True, timeout=120).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        print(f"bench_sweep: no baseline ({rev}): {exc}", file=sys.stderr)
        return None
    tar = dest / "base.tar"
    tar.write_bytes(data)
    with tarfile.open(tar) as tf:
        tf.extractall(dest / "tree", filter="data")
    return str(dest / "tree")


def _sweep(tree: str, args, jobs: int) -> dict:
    env = {**os.environ, "PYTHONPATH": tree}
    out = subprocess.run([sys.executable, "-c", _WORKER, str(args.rooms), str(args.seed), args.planner,
                          str(args.time_limit), str(jobs)], env=env, cwd=tree, check=True,
                         capture_output=True, text=True, timeout=3600).stdout
    r = json.loads(out)
    r["x_real_time"] = r["sim_s"] / r["wall_s"]
    r["sim_per_cpu_s"] = r["sim_s"] / r["cpu_s"]
    return r


def _compare(a: list, b: list) -> dict:
    """Counts/flags/strings equal? The largest relative difference of a float field, and where."""
    worst = {"max_rel_diff": 0.0, "field": None, "max_abs_diff": 0.0, "abs_field": None, "discrete_equal": True}

    def walk(x, y, path):
        if isinstance(x, dict) and isinstance(y, dict) and x.keys() == y.keys():
            for k in x:
                walk(x[k], y[k], f"{path}/{k}")
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                walk(u, v, f"{path}[{i}]")
        elif isinstance(x, float) and isinstance(y, float):
            # Relative to values above 1e-9 only: an rmse of 1e-16 is rounding noise either way.
            rel = abs(x - y) / max(abs(x), abs(y), 1e-9)
            if rel > worst["max_rel_diff"]:
                worst["max_rel_diff"], worst["field"] = rel, path
            if abs(x - y) > worst["max_abs_diff"]:
                worst["max_abs_diff"], worst["abs_field"] = abs(x - y), path
        elif x != y:
            worst["discrete_equal"] = False
            worst.setdefault("first_discrete_diff", f"{path}: {x!r} vs {y!r}")

    walk(a, b, "")
    return worst


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--rooms", type=int, default=20)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--planner", choices=["fuzzy", "apf"], default="fuzzy")
    p.add_argument("--time-limit", type=float, default=60.0, help="per-room time limit (s of sim time)")
    p.add_argument("--baseline-rev", default=BASELINE_REV, help="git revision to compare with, or 'none'")
    p.add_argument("--repeat", type=int, default=2, help="rounds; the least wall and CPU time of each sweep count")
    args = p.parse_args(argv)
    if args.rooms < 1 or args.repeat < 1:
        print("error: --rooms and --repeat must be >= 1", file=sys.stderr)
        return 2

    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        base = None if args.baseline_rev == "none" else _baseline_tree(args.baseline_rev, Path(tmp))
        runs: dict[str, dict] = {}
        for _ in range(args.repeat):  # interleaved rounds; each figure is the best round's
            for jobs in (1, 2):
                for name, tree in (("baseline", base), ("current", str(REPO))):
                    if tree:
                        r = _sweep(tree, args, jobs)
                        key = f"{name}_jobs{jobs}"
                        if key in runs and runs[key]["rows"] != r["rows"]:
                            raise SystemExit(f"bench_sweep: {key} gave different metrics in two rounds")
                        best = runs.setdefault(key, r)
                        for f in ("wall_s", "cpu_s"):
                            best[f] = min(best[f], r[f])
                        best["x_real_time"] = best["sim_s"] / best["wall_s"]
                        best["sim_per_cpu_s"] = best["sim_s"] / best["cpu_s"]

    cur1, cur2 = runs["current_jobs1"], runs["current_jobs2"]
    out: dict = {
        "rooms": args.rooms, "seed": args.seed, "planner": args.planner, "time_limit_s": args.time_limit,
        "baseline_rev": args.baseline_rev if base else None, "sim_time_s": cur1["sim_s"],
        "runs": {k: {f: v[f] for f in ("wall_s", "cpu_s", "x_real_time", "sim_per_cpu_s")} for k, v in runs.items()},
        "current_jobs2_over_jobs1": cur1["wall_s"] / cur2["wall_s"],
        "identical_jobs1_jobs2": cur1["rows"] == cur2["rows"],
        "goal_x_real_time_jobs2": 500.0,
        "goal_met": cur2["x_real_time"] >= 500.0,
    }
    if base:
        b1, b2 = runs["baseline_jobs1"], runs["baseline_jobs2"]
        out["baseline_jobs2_over_jobs1"] = b1["wall_s"] / b2["wall_s"]
        out["current_over_baseline"] = {
            "sim_per_cpu_s": cur1["sim_per_cpu_s"] / b1["sim_per_cpu_s"],
            "x_real_time_jobs1": cur1["x_real_time"] / b1["x_real_time"],
            "x_real_time_jobs2": cur2["x_real_time"] / b2["x_real_time"],
        }
        out["vs_baseline"] = _compare(b1["rows"], cur1["rows"])
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.rooms} generated rooms (seed {args.seed}), {args.planner}, {out['sim_time_s']:.0f} s of sim time "
              f"per sweep:")
        print(f"  {'sweep':<16} {'wall s':>8} {'CPU s':>8} {'x real time':>12} {'sim s / CPU s':>14}")
        for k, v in out["runs"].items():
            print(f"  {k:<16} {v['wall_s']:>8.2f} {v['cpu_s']:>8.2f} {v['x_real_time']:>12.0f} "
                  f"{v['sim_per_cpu_s']:>14.0f}")
        if base:
            r = out["current_over_baseline"]
            print(f"  current / baseline: x{r['sim_per_cpu_s']:.2f} sim per CPU second, x{r['x_real_time_jobs1']:.2f} "
                  f"real-time factor with --jobs 1, x{r['x_real_time_jobs2']:.2f} with --jobs 2")
            print(f"  --jobs 2 / --jobs 1 (wall): baseline x{out['baseline_jobs2_over_jobs1']:.2f}, "
                  f"current x{out['current_jobs2_over_jobs1']:.2f}")
            c = out["vs_baseline"]
            print(f"  metrics against the baseline: counts and flags {'equal' if c['discrete_equal'] else 'DIFFER'}"
                  f", largest relative float difference {c['max_rel_diff']:.1e}"
                  + (f" ({c['field']})" if c["field"] else "")
                  + f", largest absolute {c['max_abs_diff']:.1e}" + (f" ({c['abs_field']})" if c["abs_field"] else ""))
        else:
            print(f"  --jobs 2 / --jobs 1 (wall): x{out['current_jobs2_over_jobs1']:.2f}")
        verdict = "met" if out["goal_met"] else "NOT met"
        print(f"  --jobs 2: {cur2['x_real_time']:.0f}x real time (goal >= 500x: {verdict}); "
              f"identical metrics --jobs 1 / --jobs 2: {out['identical_jobs1_jobs2']}")
    return 0 if out["identical_jobs1_jobs2"] else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
