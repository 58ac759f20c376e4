"""Benchmark: wall time per LMI gain synthesis (all three axes, λ line search, numpy check), CLARABEL vs SCS.

For each solver, side by side in one run: the first solve of a fresh GainSynthesizer
(compiles the DPP problem) and re-solves after a parameter change (the load interval cycles
through (0, 75), (55, 65), (10, 20), (15, 15) kg, as the gains node sees on `control/load`),
reported as medians, with SDP solves per synthesis and the median time per SDP. One
synthesis is `GainSynthesizer.solve(load_range)`: it certifies |θ̇| ≤ a for the rate-limited
class (docs/mathematics.md defaults). Goal: re-solve median under 100 ms with CLARABEL. The gains
found are compared across solvers so a fast wrong answer shows.

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_gains [--repeat 12] [--scs-repeat 4] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import clarabel
import cvxpy as cp
import numpy as np
import scs

from services.gains.certificate import GainsError
from services.gains.synthesizer import GainSynthesizer

LOAD_CYCLE = ((0.0, 75.0), (55.0, 65.0), (10.0, 20.0), (15.0, 15.0))
GOAL_MS = 100.0


def bench_solver(solver: str, repeat: int) -> dict:
    """First solve and `repeat` re-solves over LOAD_CYCLE for one solver."""
    t0 = time.perf_counter()
    synth = GainSynthesizer(solver=solver)
    first = synth.solve(LOAD_CYCLE[0])
    first_ms = (time.perf_counter() - t0) * 1e3
    times, solves, statuses, gains, failures = [], [], [], {}, 0
    for k in range(repeat):
        lr = LOAD_CYCLE[(k + 1) % len(LOAD_CYCLE)]
        t = time.perf_counter()
        try:
            c = synth.solve(lr)
        except GainsError as exc:  # a failed check is a result here, not a crash
            failures += 1
            statuses.append(type(exc).__name__)
            continue
        times.append((time.perf_counter() - t) * 1e3)
        solves.append(c.solves)
        statuses.append(c.status)
        gains.setdefault(str(lr), (list(c.gains.kp), list(c.gains.kd)))
    med = statistics.median(times) if times else float("nan")
    per_sdp = statistics.median(t / n for t, n in zip(times, solves, strict=True)) if times else float("nan")
    return {
        "solver": first.solver, "first_solve_ms": first_ms, "first_solves": first.solves,
        "resolve_median_ms": med, "resolve_min_ms": min(times, default=float("nan")),
        "resolve_max_ms": max(times, default=float("nan")), "resolves_timed": len(times),
        "sdp_solves_median": statistics.median(solves) if solves else 0, "per_sdp_median_ms": per_sdp,
        "statuses": sorted(set(statuses)), "check_failures": failures, "gains": gains,
        "theta_rate_bound_first": first.theta_rate_bound,
    }


def run_bench(repeat: int = 12, scs_repeat: int = 4) -> dict:
    r: dict = {"bench": "gains", "load_cycle": [list(x) for x in LOAD_CYCLE], "python": platform.python_version(),
               "cvxpy": cp.__version__, "clarabel": clarabel.__version__, "scs": scs.__version__}
    r["solvers"] = {"clarabel": bench_solver("clarabel", repeat), "scs": bench_solver("scs", scs_repeat)}
    # Where the output bound binds the two agree to a few %; where the decay rate binds (a narrow
    # interval around the nominal load) μ(λ) is flat and the gains can differ by tens of % with
    # both certificates valid.
    ga, gb = r["solvers"]["clarabel"]["gains"], r["solvers"]["scs"]["gains"]
    diffs = {key: float(np.max(np.abs(np.array(ga[key]) - np.array(gb[key])) / np.abs(np.array(ga[key]))))
             for key in sorted(set(ga) & set(gb))}
    r["rel_gain_diff_scs_vs_clarabel"] = diffs
    r["max_rel_gain_diff_scs_vs_clarabel"] = max(diffs.values()) if diffs else None
    med = r["solvers"]["clarabel"]["resolve_median_ms"]
    r["goal_ms"] = GOAL_MS
    r["goal_met"] = bool(med < GOAL_MS)
    return r


def _print_table(r: dict) -> None:
    print(f"LMI gain synthesis (3 axes, λ search, numpy check); load cycle {r['load_cycle']} kg")
    print(f"  {'solver':<9} {'first ms':>9} {'re-solve median ms':>19} {'min–max ms':>16} {'SDPs':>5} "
          f"{'ms/SDP':>7} {'statuses':>26}")
    for s in r["solvers"].values():
        rng = f"{s['resolve_min_ms']:.0f}–{s['resolve_max_ms']:.0f}"
        print(f"  {s['solver']:<9} {s['first_solve_ms']:>9.1f} {s['resolve_median_ms']:>19.1f} {rng:>16} "
              f"{s['sdp_solves_median']:>5} {s['per_sdp_median_ms']:>7.2f} {','.join(s['statuses']):>26}")
    diffs = ", ".join(f"{k} kg: {v:.3f}" for k, v in r["rel_gain_diff_scs_vs_clarabel"].items())
    print(f"  max relative gain difference SCS vs CLARABEL per load interval: {diffs or 'no common solves'}")
    verdict = "met" if r["goal_met"] else "NOT met"
    print(f"  CLARABEL re-solve median {r['solvers']['clarabel']['resolve_median_ms']:.1f} ms "
          f"(goal < {r['goal_ms']:.0f} ms: {verdict})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.bench.bench_gains", description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=12, help="CLARABEL re-solves timed")
    p.add_argument("--scs-repeat", type=int, default=4, help="SCS re-solves timed (each takes seconds)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.repeat < 1 or args.scs_repeat < 1:
        print("error: --repeat and --scs-repeat must be >= 1", file=sys.stderr)
        return 2
    r = run_bench(args.repeat, args.scs_repeat)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        _print_table(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
