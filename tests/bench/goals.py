"""The headline figures of `make bench`, each beside its goal and the limit it is measured against.

`rows(doc)` reads a results file's object (`python -m tests.bench` writes one) and gives one row per
figure: the figure, the value measured, the goal, whether it is met (None when the benchmark did not
run), and the baseline measured side by side in the same run. `format_table(doc)` is the Markdown table
that `make bench` prints and `python -m tests.bench.report --readme` writes into the README. A figure
missing from the file (its benchmark not run, or failed) reads "not run".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Goal:
    figure: str
    bench: str
    value: Callable[[dict], float]  # the figure from the benchmark's result
    text: Callable[[float, dict], str]  # how the value reads
    goal: str
    met: Callable[[float, dict], bool]
    baseline: Callable[[dict], str]  # what it is measured against, with the figure measured in the same run


def _f(r: dict, *path: str) -> float:
    for k in path:
        r = r[k]
    return float(r)


def _bus_floor(r: dict) -> str:
    """The floor (ticks × the measured round trip) and the batch, as measured in the same invocation."""
    d = r["distributed_wall_s_median"]
    parts = [f"floor {r['ticks']} × {r['round_trip_us_median']:.0f} µs round trip = {r['floor_s_median']:.2f} s: "
             f"×{d / r['floor_s_median']:.1f}",
             f"CPU per tick ×{r['ratio_cpu_per_tick_over_floor']:.1f} the floor's per round trip",
             f"in-process batch {r['batch_wall_s_median']:.2f} s: ×{d / r['batch_wall_s_median']:.0f}"]
    return "; ".join(parts)


GOALS: tuple[Goal, ...] = (
    Goal("eq28 (68 s sim) on the distributed stack, sim clock, recording on", "run",
         lambda r: _f(r, "distributed_wall_s_median"),
         lambda v, r: f"{v:.2f} s wall",
         "≤ 8 s, within 1.5× the floor",
         lambda v, r: v <= 8.0 and v <= 1.5 * r["floor_s_median"],
         _bus_floor),
    Goal("eq28-room through the roof camera, sim clock", "camera_run",
         lambda r: _f(r, "runs", "fast", "real_time_factor"),
         lambda v, r: f"{v:.2f}× real time",
         "≥ 4× real time",
         lambda v, r: v >= 4.0,
         lambda r: ", ".join(
             [f"true-state feedback {r['runs']['state']['real_time_factor']:.1f}×"]
             + ([f"previous camera chain {r['runs']['reference']['real_time_factor']:.2f}×"]
                if "reference" in r["runs"] else [])
             + [f"render + encode + decode + locate in-process {r['in_process']['fast']['total_ms']:.1f} ms a frame "
                f"(previous {r['in_process']['reference']['total_ms']:.1f} ms)"])),
    Goal("LMI synthesis, 3 axes with the numpy check: first solve", "gains",
         lambda r: _f(r, "methods", "fast", "first_ms"),
         lambda v, r: f"{v:.0f} ms wall ({r['methods']['fast']['first_cpu_ms']:.0f} ms CPU, "
                      f"{r['methods']['fast']['first_solves']} SDPs)",
         "≤ 50 ms",
         lambda v, r: v <= 50.0,
         lambda r: (f"previous search (cvxpy, golden section) {r['methods']['golden']['first_ms']:.0f} ms, "
                    f"{r['methods']['golden']['first_solves']} SDPs; one SDP in Clarabel "
                    f"{r['single_sdp']['clarabel_alone_us'] / 1e3:.1f} ms")),
    Goal("LMI synthesis: re-solve, median", "gains",
         lambda r: _f(r, "methods", "fast", "resolve_median_ms"),
         lambda v, r: f"{v:.1f} ms wall ({r['methods']['fast']['resolve_cpu_median_ms']:.1f} ms CPU, "
                      f"{r['methods']['fast']['resolve_solves_median']:g} SDPs)",
         "≤ 15 ms",
         lambda v, r: v <= 15.0,
         lambda r: (f"previous search {r['methods']['golden']['resolve_median_ms']:.0f} ms, "
                    f"{r['methods']['golden']['resolve_solves_median']:g} SDPs: "
                    f"×{r['methods']['ratio']['resolve_wall']:.1f}")),
    Goal("fuzzy inference, exact centroid, median per call", "fuzzy",
         lambda r: _f(r, "engines", "exact", "median_us"),
         lambda v, r: f"{v:.1f} µs",
         "≤ 15 µs",
         lambda v, r: v <= 15.0,
         lambda r: (f"previous engine {r['engines']['exact_reference']['median_us']:.0f} µs "
                    f"(×{r['fast_vs_reference']:.1f}); scikit-fuzzy "
                    f"{r['engines']['skfuzzy_cache_true']['median_us']:.0f} µs")),
    Goal("in-process sweep, 2 jobs", "sweep",
         lambda r: _f(r, "runs", "current_jobs2", "x_real_time"),
         lambda v, r: f"{v:.0f}× real time",
         "≥ 500× real time on 2 cores",
         lambda v, r: v >= 500.0,
         lambda r: (f"1 job {r['runs']['current_jobs1']['x_real_time']:.0f}×"
                    + (f"; baseline revision {r['baseline_rev']}: 2 jobs "
                       f"{r['runs']['baseline_jobs2']['x_real_time']:.0f}×, 1 job "
                       f"{r['runs']['baseline_jobs1']['x_real_time']:.0f}×" if r.get("baseline_rev") else ""))),
)


def rows(doc: dict) -> list[dict]:
    """One dict per goal: figure, value (text), goal, met (True/False/None), baseline."""
    out = []
    results = doc.get("results", {})
    for g in GOALS:
        r = results.get(g.bench)
        row = {"figure": g.figure, "bench": g.bench, "goal": g.goal, "value": "not run", "met": None, "baseline": ""}
        if isinstance(r, dict) and "error" not in r:
            try:
                v = g.value(r)
            except (KeyError, TypeError, ValueError):
                v = math.nan
            if math.isfinite(v):
                row["value"], row["met"] = g.text(v, r), bool(g.met(v, r))
                try:
                    row["baseline"] = g.baseline(r)
                except (KeyError, TypeError, ValueError, ZeroDivisionError):
                    row["baseline"] = ""
        out.append(row)
    return out


def format_table(doc: dict) -> str:
    """The Markdown table of rows(doc), with the machine it was measured on."""
    m = doc.get("machine", {})
    lines = [f"Measured {m.get('date', '?')} at commit {m.get('commit') or '?'} on {m.get('cpus', '?')} cores "
             f"(1-min load {m.get('load_avg_1m', float('nan')):.1f} at the start): `make bench`.", "",
             "| figure | measured | goal | met | measured beside it (same run) |", "|---|---|---|---|---|"]
    for r in rows(doc):
        met = {True: "yes", False: "**no**", None: "–"}[r["met"]]
        lines.append(f"| {r['figure']} | {r['value']} | {r['goal']} | {met} | {r['baseline']} |")
    return "\n".join(lines)
