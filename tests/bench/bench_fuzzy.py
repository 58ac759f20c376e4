"""Benchmark: fuzzy steering inference per call, our numpy engine against scikit-fuzzy.

Both engines are built from the same data file (the packaged default unless --rules) and
timed side by side, in one run, on the same random inputs: each call is timed on its own
with perf_counter_ns and the medians are reported, with their ratio (goal: >= 50x). Our
"exact" method is timed twice: `infer` (the closed-form scalar centroid, `_FastPath`) and
`infer_reference` (the vectorised kink-locating engine it replaced for single calls), so the
before/after figures come from the same run (goal: <= 15 µs median; `fast_vs_reference` is
their ratio, `max_abs_diff_fast_vs_reference_deg` their largest disagreement). The
scikit-fuzzy system uses the same universes (its input universes contain every triangle
vertex, so its interpolated memberships are exact; its output universe is our output grid).
Outputs are compared too, so a fast wrong answer shows.

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_fuzzy [--calls 50] [--repeat 200] [--seed 0] [--rules FILE] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np

from services.planner.fuzzy import INPUTS, OUTPUT, FuzzySystem, Variable


def skfuzzy_universe(var: Variable, n: int) -> np.ndarray:
    """n evenly spaced points on var's universe plus every triangle vertex inside it."""
    lo, hi = var.universe
    verts = [v for t in var.terms.values() for v in (t.left, t.peak, t.right) if lo <= v <= hi]
    return np.union1d(np.linspace(lo, hi, n), verts)


def build_skfuzzy(system: FuzzySystem, *, cache: bool = True):
    """A skfuzzy ControlSystemSimulation of the same Mamdani system (min AND, clip, max, centroid)."""
    import skfuzzy as fuzz
    from skfuzzy import control as ctrl

    ants = {}
    for var in system.inputs:
        ant = ctrl.Antecedent(skfuzzy_universe(var, 101), var.name)
        for name, tri in var.terms.items():
            ant[name] = fuzz.trimf(ant.universe, [tri.left, tri.peak, tri.right])
        ants[var.name] = ant
    out = ctrl.Consequent(np.array(system.grid), OUTPUT, defuzzify_method="centroid")
    for name, tri in system.output.terms.items():
        out[name] = fuzz.trimf(out.universe, [tri.left, tri.peak, tri.right])
    rules = []
    for rule in system.rules:
        ante = ants[INPUTS[0]][rule.conditions[0]]
        for var_name, term in zip(INPUTS[1:], rule.conditions[1:], strict=True):
            ante = ante & ants[var_name][term]
        rules.append(ctrl.Rule(ante, out[rule.consequent]))
    return ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules), cache=cache)


def random_inputs(n: int, seed: int) -> np.ndarray:
    """(n, 4) inputs [D_L m, D_F m, D_R m, A_F deg] inside the default universes."""
    rng = np.random.default_rng(seed)
    return rng.uniform([0.0, 0.0, 0.0, -180.0], [5.0, 5.0, 5.0, 180.0], size=(n, 4))


def _time_calls(fn, rows: np.ndarray, repeat: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-call times [s] of fn(*row) over `repeat` passes of rows, and the last pass's outputs."""
    times = np.empty(repeat * len(rows))
    outs = np.empty(len(rows))
    k = 0
    for _ in range(repeat):
        for i, row in enumerate(rows):
            t0 = time.perf_counter_ns()
            outs[i] = fn(*row)
            times[k] = (time.perf_counter_ns() - t0) * 1e-9
            k += 1
    return times, outs


def run_bench(calls: int = 50, repeat: int = 200, seed: int = 0, rules: str | None = None) -> dict:
    system = FuzzySystem.from_file(rules) if rules else FuzzySystem.default()
    rows = random_inputs(calls, seed)
    result: dict = {"bench": "fuzzy", "calls": calls, "seed": seed, "rules": system.source,
                    "python": platform.python_version(), "numpy": np.__version__}
    import skfuzzy

    result["skfuzzy"] = skfuzzy.__version__

    engines = {}
    for method in ("exact", "sampled"):
        sysm = system.with_method(method)
        sysm.infer(*rows[0])  # warm-up
        t, y = _time_calls(sysm.infer, rows, repeat)
        engines[method] = (t, y)
        if method == "exact":  # the engine `infer` used before the closed-form path: the baseline
            sysm.infer_reference(*rows[0])
            engines["exact_reference"] = _time_calls(sysm.infer_reference, rows, repeat)
    # A batch figure as well (the sweep's use).
    big = random_inputs(10_000, seed + 1)
    t0 = time.perf_counter()
    system.infer_many(big)
    batch_us = (time.perf_counter() - t0) / len(big) * 1e6

    for cache in (True, False):
        sim = build_skfuzzy(system, cache=cache)

        def sk(d_l, d_f, d_r, a_f, sim=sim):
            for name, v in zip(INPUTS, (d_l, d_f, d_r, a_f), strict=True):
                sim.input[name] = v
            sim.compute()
            return sim.output[OUTPUT]

        sk(*rows[0])  # warm-up (builds the rule graph once)
        t, y = _time_calls(sk, rows, 1)
        engines[f"skfuzzy_cache_{str(cache).lower()}"] = (t, y)

    ref_y = engines["skfuzzy_cache_false"][1]
    result["engines"] = {
        name: {"median_us": float(np.median(t) * 1e6), "p90_us": float(np.percentile(t, 90) * 1e6),
               "calls_timed": int(t.size), "max_abs_diff_vs_skfuzzy_deg": float(np.max(np.abs(y - ref_y)))}
        for name, (t, y) in engines.items()
    }
    result["batch_exact_us_per_row"] = batch_us
    fast, ref = result["engines"]["exact"]["median_us"], result["engines"]["exact_reference"]["median_us"]
    result["exact_fast_path"] = system.with_method("exact")._fast is not None
    result["fast_vs_reference"] = ref / fast
    result["max_abs_diff_fast_vs_reference_deg"] = float(
        np.max(np.abs(engines["exact"][1] - engines["exact_reference"][1])))
    result["goal_exact_median_us"] = 15.0
    result["goal_exact_median_met"] = bool(fast <= 15.0)
    ours = result["engines"][system.method]["median_us"]
    sk_fast = min(result["engines"]["skfuzzy_cache_true"]["median_us"],
                  result["engines"]["skfuzzy_cache_false"]["median_us"])
    result["default_method"] = system.method
    result["speedup_vs_fastest_skfuzzy"] = sk_fast / ours
    result["goal_speedup"] = 50.0
    result["goal_met"] = bool(sk_fast / ours >= 50.0)
    return result


def _print_table(r: dict) -> None:
    print(f"fuzzy inference per call: {r['calls']} random inputs, seed {r['seed']}, rules {r['rules']}")
    print(f"  {'engine':<22} {'median µs':>11} {'p90 µs':>11} {'calls':>7} {'max |Δ| vs skfuzzy':>20}")
    for name, e in r["engines"].items():
        print(f"  {name:<22} {e['median_us']:>11.1f} {e['p90_us']:>11.1f} {e['calls_timed']:>7d} "
              f"{e['max_abs_diff_vs_skfuzzy_deg']:>18.2e} °")
    print(f"  batch infer_many (exact): {r['batch_exact_us_per_row']:.1f} µs per row")
    verdict = "met" if r["goal_exact_median_met"] else "NOT met"
    print(f"  exact, closed form (infer) against the vectorised engine (infer_reference): "
          f"{r['engines']['exact']['median_us']:.1f} µs against {r['engines']['exact_reference']['median_us']:.1f} µs"
          f" median, x{r['fast_vs_reference']:.1f}; max |Δ| {r['max_abs_diff_fast_vs_reference_deg']:.1e}° "
          f"(goal <= {r['goal_exact_median_us']:.0f} µs: {verdict})")
    verdict = "met" if r["goal_met"] else "NOT met"
    print(f"  speed-up of the default method ({r['default_method']}) over the fastest skfuzzy: "
          f"{r['speedup_vs_fastest_skfuzzy']:.0f}x (goal >= {r['goal_speedup']:.0f}x: {verdict})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.bench.bench_fuzzy", description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=50, help="random inputs; skfuzzy is timed once on each")
    p.add_argument("--repeat", type=int, default=200, help="passes over the inputs for our engine")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rules", help="fuzzy data file (default: the packaged one)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.calls < 1 or args.repeat < 1:
        print("error: --calls and --repeat must be >= 1", file=sys.stderr)
        return 2
    r = run_bench(args.calls, args.repeat, args.seed, args.rules)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        _print_table(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
