"""Benchmark: LMI gain synthesis (3 axes, λ search, numpy check), the method before issue 15 and now, side by side.

Two GainSynthesizers run in lockstep in one process so they share the machine's load: the
baseline `method="golden"` (the SDP through cvxpy, golden-section λ search, checked item by
item) and the default `method="fast"` (the SDP assembled in numpy for Clarabel, the λ search
with derivatives, the vectorised check). For each: the first solve of a fresh synthesizer
(including building its problem), then re-solves as the load interval cycles through
(0, 75), (55, 65), (10, 20), (15, 15) kg (what the gains node sees on `control/load`):
medians and p90 of wall and CPU time, SDP solves per synthesis, and the ratio baseline/new.
The limits it is measured against: one SDP of this size in Clarabel alone (the cvxpy-compiled
data handed to clarabel.DefaultSolver directly, and the same through the numpy assembly), and
the numpy check of a certificate item by item vs vectorised. Each synthesis's certified
|θ̇| bound and wheel-force bound is compared (new − baseline, must be ≤ 0: only tighter).
Goals (issue 15): first ≤ 50 ms, re-solve median ≤ 15 ms. Optional: `--scs` adds the SCS
cross-check (seconds per solve).

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_gains [--repeat 12] [--scs] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import sys
import time

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from services.gains import certificate
from services.gains.certificate import GainsError, check_certificate
from services.gains.synthesizer import GainSynthesizer

LOAD_CYCLE = ((0.0, 75.0), (55.0, 65.0), (10.0, 20.0), (15.0, 15.0))
GOAL_FIRST_MS, GOAL_RESOLVE_MS = 50.0, 15.0
METHODS = ("golden", "fast")


def _p90(xs: list[float]) -> float:
    return float(np.percentile(xs, 90)) if xs else float("nan")


def _timed(f):
    t, c = time.perf_counter(), time.process_time()
    out = f()
    return out, (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3


def bench_methods(repeat: int) -> dict:
    """First solve and `repeat` re-solves over LOAD_CYCLE, the two methods interleaved."""
    r: dict = {m: {"wall": [], "cpu": [], "solves": [], "failures": 0} for m in METHODS}
    synth, first = {}, {}
    def fresh(m: str):
        s = GainSynthesizer(method=m)
        return s, s.solve(LOAD_CYCLE[0])

    for m in METHODS:
        (s, c), wall, cpu = _timed(lambda m=m: fresh(m))
        synth[m], first[m] = s, c
        r[m].update(first_ms=wall, first_cpu_ms=cpu, first_solves=c.solves)
    bounds = {m: [first[m].theta_rate_bound] for m in METHODS}
    wheel = {m: [first[m].wheel_force_bound] for m in METHODS}
    for k in range(repeat):
        lr = LOAD_CYCLE[(k + 1) % len(LOAD_CYCLE)]
        for m in (METHODS if k % 2 == 0 else METHODS[::-1]):  # alternate who goes first
            try:
                c, wall, cpu = _timed(lambda m=m, lr=lr: synth[m].solve(lr))
            except GainsError:  # a failed check is a result here, not a crash
                r[m]["failures"] += 1
                bounds[m].append(float("nan"))
                wheel[m].append(float("nan"))
                continue
            r[m]["wall"].append(wall)
            r[m]["cpu"].append(cpu)
            r[m]["solves"].append(c.solves)
            bounds[m].append(c.theta_rate_bound)
            wheel[m].append(c.wheel_force_bound)
    out: dict = {}
    for m in METHODS:
        x = r[m]
        out[m] = {
            "first_ms": x["first_ms"], "first_cpu_ms": x["first_cpu_ms"], "first_solves": x["first_solves"],
            "resolve_median_ms": statistics.median(x["wall"]) if x["wall"] else float("nan"),
            "resolve_p90_ms": _p90(x["wall"]),
            "resolve_cpu_median_ms": statistics.median(x["cpu"]) if x["cpu"] else float("nan"),
            "resolve_cpu_p90_ms": _p90(x["cpu"]),
            "resolve_solves_median": statistics.median(x["solves"]) if x["solves"] else 0,
            "resolve_solves": x["solves"], "resolves_timed": len(x["wall"]), "check_failures": x["failures"],
            "ms_per_sdp_cpu": (statistics.median(c / n for c, n in zip(x["cpu"], x["solves"], strict=True))
                               if x["cpu"] else float("nan")),
        }
    g, f = out["golden"], out["fast"]
    out["ratio"] = {"first_wall": g["first_ms"] / f["first_ms"], "first_cpu": g["first_cpu_ms"] / f["first_cpu_ms"],
                    "resolve_wall": g["resolve_median_ms"] / f["resolve_median_ms"],
                    "resolve_cpu": g["resolve_cpu_median_ms"] / f["resolve_cpu_median_ms"],
                    "sdps_first": g["first_solves"] / f["first_solves"],
                    "sdps_resolve": g["resolve_solves_median"] / f["resolve_solves_median"]}
    db = [b - a for a, b in zip(bounds["golden"], bounds["fast"], strict=True) if np.isfinite(a) and np.isfinite(b)]
    dw = [b - a for a, b in zip(wheel["golden"], wheel["fast"], strict=True) if np.isfinite(a) and np.isfinite(b)]
    # |θ̇|: never looser, strictly; wheel force: never looser beyond the solver's tolerance (1e-7 relative:
    # where μ is flat in λ the two methods' μ agree only to that)
    out["bound_change"] = {"theta_rate_max": max(db), "theta_rate_min": min(db), "wheel_force_max": max(dw),
                           "wheel_force_min": min(dw),
                           "only_tighter": bool(max(db) <= 0 and max(dw) <= 1e-7 * max(wheel["golden"]))}
    cf, cg = first["fast"], first["golden"]
    out["default_request"] = {m: {"kp": list(c.gains.kp), "kd": list(c.gains.kd),
                                  "theta_rate_bound": c.theta_rate_bound, "wheel_force_bound": c.wheel_force_bound,
                                  "lam": {k: v.lam for k, v in c.axes.items()}}
                              for m, c in (("golden", cg), ("fast", cf))}
    out["_certificate"] = cf
    return out


def _median_us(f, n: int) -> tuple[float, float]:
    wall, cpu = [], []
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        f()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall) * 1e6, statistics.median(cpu) * 1e6


def bench_single_sdp(n: int = 60) -> dict:
    """One synthesis SDP (θ axis, default request, at its optimal λ): Clarabel alone on cvxpy's data, through
    cvxpy, and through the numpy assembly."""
    s = GainSynthesizer(method="golden")
    s.solve()
    (sdp,) = s._synth.values()  # the last parameters set: the θ axis at its best λ
    data, _, _ = sdp.prob.get_problem_data(solver="CLARABEL")
    from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
    A, b, q = data["A"].tocsc(), data["b"], data["c"]
    cones = dims_to_solver_cones(data["dims"])
    P = sp.csc_matrix((q.size, q.size))
    st = clarabel.DefaultSettings()
    st.verbose = False
    alone = _median_us(lambda: clarabel.DefaultSolver(P, q, A, b, cones, st).solve(), n)
    via_cvxpy = _median_us(lambda: sdp.solve("CLARABEL"), max(n // 3, 5))
    f = GainSynthesizer()
    f.solve()
    (conic,) = f._conic.values()
    via_numpy = _median_us(lambda: conic.solve(), n)
    assemble = _median_us(conic._assemble, n)
    return {"rows": int(A.shape[0]), "vars": int(A.shape[1]),
            "clarabel_alone_us": alone[0], "clarabel_alone_cpu_us": alone[1],
            "via_cvxpy_us": via_cvxpy[0], "via_cvxpy_cpu_us": via_cvxpy[1],
            "via_numpy_assembly_us": via_numpy[0], "via_numpy_assembly_cpu_us": via_numpy[1],
            "assembly_us": assemble[0]}


@contextlib.contextmanager
def _item_by_item():
    """check_certificate as before issue 15: every axis's items one by one."""
    saved = certificate._axes_pass
    certificate._axes_pass = lambda *a, **k: False
    try:
        yield
    finally:
        certificate._axes_pass = saved


def bench_check(cert, n: int = 300) -> dict:
    new = _median_us(lambda: check_certificate(cert), n)
    with _item_by_item():
        old = _median_us(lambda: check_certificate(cert), n)
    return {"item_by_item_us": old[0], "item_by_item_cpu_us": old[1], "vectorised_us": new[0],
            "vectorised_cpu_us": new[1], "ratio_cpu": old[1] / new[1]}


def bench_scs() -> dict:
    out = {}
    for m in METHODS:
        c, wall, cpu = _timed(lambda m=m: GainSynthesizer(solver="scs", method=m).solve())
        out[m] = {"first_ms": wall, "first_cpu_ms": cpu, "solves": c.solves, "kp": list(c.gains.kp),
                  "kd": list(c.gains.kd), "theta_rate_bound": c.theta_rate_bound, "status": c.status}
    return out


def run_bench(repeat: int = 12, scs: bool = False) -> dict:
    r: dict = {"bench": "gains", "load_cycle": [list(x) for x in LOAD_CYCLE], "python": platform.python_version(),
               "cvxpy": cp.__version__, "clarabel": clarabel.__version__, "repeat": repeat}
    m = bench_methods(repeat)
    cert = m.pop("_certificate")
    r["methods"] = m
    r["single_sdp"] = bench_single_sdp()
    r["check"] = bench_check(cert)
    if scs:
        r["scs"] = bench_scs()
    f = m["fast"]
    r["goals"] = {"first_ms": GOAL_FIRST_MS, "resolve_median_ms": GOAL_RESOLVE_MS,
                  "first_met": bool(f["first_ms"] <= GOAL_FIRST_MS),
                  "resolve_met": bool(f["resolve_median_ms"] <= GOAL_RESOLVE_MS),
                  "resolve_cpu_met": bool(f["resolve_cpu_median_ms"] <= GOAL_RESOLVE_MS)}
    return r


def _print_table(r: dict) -> None:
    m = r["methods"]
    print(f"LMI gain synthesis (3 axes, λ search, numpy check); load cycle {r['load_cycle']} kg, "
          f"{r['repeat']} re-solves each, the two methods interleaved")
    print(f"  {'method':<8} {'first ms':>9} {'cpu':>7} {'SDPs':>5} {'re-solve med':>13} {'p90':>7} {'cpu med':>8} "
          f"{'cpu p90':>8} {'SDPs':>5} {'cpu ms/SDP':>11}")
    for name in ("golden", "fast"):
        s = m[name]
        print(f"  {name:<8} {s['first_ms']:>9.1f} {s['first_cpu_ms']:>7.1f} {s['first_solves']:>5} "
              f"{s['resolve_median_ms']:>13.1f} {s['resolve_p90_ms']:>7.1f} {s['resolve_cpu_median_ms']:>8.1f} "
              f"{s['resolve_cpu_p90_ms']:>8.1f} {s['resolve_solves_median']:>5} {s['ms_per_sdp_cpu']:>11.2f}")
    q = m["ratio"]
    print(f"  ratio golden/fast: first {q['first_wall']:.1f}× (cpu {q['first_cpu']:.1f}×), re-solve median "
          f"{q['resolve_wall']:.1f}× (cpu {q['resolve_cpu']:.1f}×); SDPs first {q['sdps_first']:.1f}×, "
          f"re-solve {q['sdps_resolve']:.1f}×")
    b = m["bound_change"]
    print(f"  certified bounds, fast − golden over every synthesis: |θ̇| {b['theta_rate_min']:+.2e} … "
          f"{b['theta_rate_max']:+.2e} rad/s, wheel force {b['wheel_force_min']:+.2e} … {b['wheel_force_max']:+.2e} N "
          f"({'only tighter' if b['only_tighter'] else 'LOOSER somewhere'})")
    for name, d in m["default_request"].items():
        print(f"  default request, {name:<6}: Kp {tuple(round(x, 3) for x in d['kp'])}, "
              f"Kd {tuple(round(x, 3) for x in d['kd'])}, |θ̇| ≤ {d['theta_rate_bound']:.10f}, "
              f"wheel ≤ {d['wheel_force_bound']:.3f} N")
    s = r["single_sdp"]
    print(f"  one SDP ({s['rows']} rows × {s['vars']} vars): Clarabel alone {s['clarabel_alone_us']:.0f} µs "
          f"(cpu {s['clarabel_alone_cpu_us']:.0f}), numpy assembly + Clarabel {s['via_numpy_assembly_us']:.0f} µs "
          f"(cpu {s['via_numpy_assembly_cpu_us']:.0f}; assembly {s['assembly_us']:.0f}), through cvxpy "
          f"{s['via_cvxpy_us']:.0f} µs (cpu {s['via_cvxpy_cpu_us']:.0f})")
    c = r["check"]
    print(f"  numpy check of a certificate: item by item {c['item_by_item_us']:.0f} µs (cpu "
          f"{c['item_by_item_cpu_us']:.0f}), vectorised {c['vectorised_us']:.0f} µs "
          f"(cpu {c['vectorised_cpu_us']:.0f}): {c['ratio_cpu']:.1f}×")
    if "scs" in r:
        for name, d in r["scs"].items():
            print(f"  SCS {name:<6}: first {d['first_ms']:.0f} ms, {d['solves']} SDPs, "
                  f"Kp {tuple(round(x, 3) for x in d['kp'])}, |θ̇| ≤ {d['theta_rate_bound']:.5f}, {d['status']}")
    g = r["goals"]
    f = m["fast"]
    print(f"  goals: first {f['first_ms']:.1f} ms ≤ {g['first_ms']:.0f} ms: {'met' if g['first_met'] else 'NOT met'}; "
          f"re-solve median {f['resolve_median_ms']:.1f} ms (cpu {f['resolve_cpu_median_ms']:.1f}) ≤ "
          f"{g['resolve_median_ms']:.0f} ms: {'met' if g['resolve_met'] else 'NOT met'}"
          f"{'' if g['resolve_met'] or not g['resolve_cpu_met'] else ' on the wall clock (met in CPU time)'}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.bench.bench_gains", description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=12, help="re-solves timed per method")
    p.add_argument("--scs", action="store_true", help="add the SCS cross-check (seconds per solve)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.repeat < 1:
        print("error: --repeat must be >= 1", file=sys.stderr)
        return 2
    r = run_bench(args.repeat, args.scs)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        _print_table(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
