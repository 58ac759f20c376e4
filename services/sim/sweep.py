"""`cushion sweep`: many world scenarios in-process on the stack's cores (no zenoh), with totals.

    cushion sweep --scenarios FILE|DIR|NAME [...] [--planner fuzzy|apf|both] [--json] [--jobs N] [--out FILE]
    cushion sweep --generate N [--seed S] ...

Scenarios come from scenario files or directories (twin.scenario.load_scenarios), built-in
names (`paper-sim`, …, or `builtin` for all of them), and/or `--generate N --seed S`
(twin.rooms.generate_rooms: N random solvable 8 × 6 m rooms). Each (scenario, planner) pair
is one `services.sim.worldsim.simulate_world` run; with --jobs > 1 they run in a
ProcessPoolExecutor (default: one worker per CPU). The report gives, per scenario and in
total for each planner: reached, time, path length, collisions, minimum clearance,
max |θ̇_d|, max |θ̇|, and the violations of |θ̇| ≤ a — a table, or JSON with --json:

    {"planners": [...], "scenarios": [{"name", "source", "<planner>": {metrics}}, ...],
     "totals": {"<planner>": {...}}, "jobs", "wall_time_s", ...}

A run that raises is reported as {"error": "..."} for its planner. Exit code 0 when the sweep
ran (missed goals included), 1 when a simulation crashed; bad arguments or scenario files
raise ConfigError (one line, exit 2).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any, TextIO

from services.common.limits import A_SAFE
from services.runtime.config import _Parser
from services.runtime.errors import ConfigError

PLANNER_CHOICES = ("fuzzy", "apf", "both")
BAR_WIDTH = 30


def parser() -> _Parser:
    p = _Parser(prog="cushion sweep", description="Run world scenarios in-process (no zenoh) and report totals.")
    src = p.add_argument_group("scenarios")
    src.add_argument("--scenarios", action="extend", nargs="+", default=[], metavar="FILE|DIR|NAME",
                     help="scenario file(s) or directories (.json/.toml), built-in names, or 'builtin' for all")
    src.add_argument("--generate", type=int, metavar="N", help="also run N generated rooms (twin.rooms.generate_rooms)")
    src.add_argument("--seed", type=int, default=0, help="seed for --generate (default 0)")
    p.add_argument("--planner", choices=PLANNER_CHOICES, default="fuzzy", help="planner(s) to run (default fuzzy)")
    p.add_argument("--gains", default="lmi",
                   help="lmi (default: the gain manager's certified gains for 0-75 kg, as `cushion run` uses), "
                        "paper-safe or paper-unconstrained")
    p.add_argument("--nominal-load", type=float, default=60.0, metavar="KG",
                   help="load the controller assumes (kg, default 60); the plant carries the scenario's load_kg")
    p.add_argument("--planner-period", type=float, default=0.05, metavar="S",
                   help="planner call / reference period (s, a multiple of 0.05; default 0.05, as the planner node)")
    p.add_argument("--decision-period", type=float, default=0.2, metavar="S",
                   help="fuzzy decision period T of eq. 10 (s, default 0.2)")
    p.add_argument("--time-limit", type=float, metavar="S", help="override every scenario's time_limit (s)")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="worker processes (default: CPU count)")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    p.add_argument("--out", metavar="FILE", help="also write the JSON document to FILE")
    prog = p.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="show a progress bar on stderr (default: only when stderr is a terminal, not with --json)")
    prog.add_argument("--no-progress", dest="progress", action="store_false", help="never show the progress bar")
    return p


# -- loading -----------------------------------------------------------------------------

def load(specs: list[str], generate: int | None, seed: int) -> list:
    """The scenarios named by `specs` (+ `generate` rooms); ConfigError on any fault or duplicate name."""
    from twin import scenario as sc

    out = []
    for spec in specs:
        try:
            out += list(sc.BUILTIN.values()) if spec == "builtin" else sc.get_scenario(spec)
        except sc.ScenarioError as exc:
            raise ConfigError(str(exc)) from None
    if generate is not None:
        if generate < 1:
            raise ConfigError(f"--generate needs N >= 1, got {generate}")
        if seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {seed}")
        from twin.rooms import generate_rooms

        try:
            out += generate_rooms(generate, seed)
        except ValueError as exc:
            raise ConfigError(f"--generate {generate} --seed {seed}: {exc}") from None
    if not out:
        raise ConfigError("no scenarios: give --scenarios FILE|DIR|NAME and/or --generate N")
    seen: set[str] = set()
    for s in out:
        if s.name in seen:
            raise ConfigError(f"scenario name {s.name!r} appears twice in the sweep")
        seen.add(s.name)
    return out


# -- running -----------------------------------------------------------------------------

def run_one(index: int, scenario, planner: str, options: dict[str, Any]) -> tuple[int, str, dict]:
    """One simulation (in a worker or in-process): (index, planner, metrics | {"error"}), metrics['wall_s']."""
    from services.sim.worldsim import simulate_world

    t0 = time.perf_counter()
    try:
        res = simulate_world(scenario, planner, record=False, **options)
        m = dict(res.metrics)
    except Exception as exc:  # reported per run; the sweep goes on
        last = traceback.extract_tb(exc.__traceback__)[-1]
        m = {"error": f"{type(exc).__name__}: {exc} ({Path(last.filename).name}:{last.lineno})"}
    m["wall_s"] = time.perf_counter() - t0
    return index, planner, m


class Progress:
    """A self-written progress bar on a stream: `\\r[#####.....] 37/200  fuzzy room-1-0003`."""

    def __init__(self, total: int, stream: TextIO, enabled: bool) -> None:
        self.total, self.stream, self.enabled, self.done = total, stream, enabled, 0

    def update(self, label: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        filled = int(BAR_WIDTH * self.done / max(1, self.total))
        bar = "#" * filled + "." * (BAR_WIDTH - filled)
        self.stream.write(f"\r[{bar}] {self.done}/{self.total}  {label[:40]:<40}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def run_sweep(scenarios: list, planners: list[str], options: dict[str, Any], jobs: int,
              progress: Progress | None = None) -> list[dict[str, dict]]:
    """Metrics per scenario index and planner: result[i][planner] (order independent of completion order)."""
    results: list[dict[str, dict]] = [{} for _ in scenarios]
    tasks = [(i, s, p) for i, s in enumerate(scenarios) for p in planners]
    if jobs <= 1 or len(tasks) <= 1:
        for i, s, p in tasks:
            _, _, m = run_one(i, s, p, options)
            results[i][p] = m
            if progress:
                progress.update(f"{p} {s.name}")
        return results
    # Import the cores before the workers start, so forked workers all run the same code, and
    # build what every run builds once (the fuzzy system, the planner adapter): a forked worker
    # inherits it instead of paying it on its first run. One pool for the whole sweep; tasks go
    # one at a time (runs last 0.1-3 s, far above the ~1 ms a task costs to send), so a worker
    # that finishes early takes the next run and only the last run can leave a core idle.
    import services.planner.apf  # noqa: F401
    import services.planner.core  # noqa: F401
    import services.planner.select  # noqa: F401
    import services.sim.worldsim  # noqa: F401
    from services.planner.fuzzy import FuzzySystem

    FuzzySystem.default()

    with cf.ProcessPoolExecutor(max_workers=min(jobs, len(tasks))) as pool:
        futures = {pool.submit(run_one, i, s, p, options): (i, p) for i, s, p in tasks}
        for fut in cf.as_completed(futures):
            i, p = futures[fut]
            try:
                m = fut.result()[2]
            except Exception as exc:  # a worker died (killed, out of memory): that run crashed
                m = {"error": f"worker failed: {type(exc).__name__}: {exc}", "wall_s": 0.0}
            results[i][p] = m
            if progress:
                progress.update(f"{p} {scenarios[i].name}")
    return results


# -- reporting ---------------------------------------------------------------------------

def totals(rows: list[dict[str, dict]], planner: str) -> dict[str, Any]:
    """Totals of one planner's metrics over the sweep (crashed runs counted apart)."""
    ok = [r[planner] for r in rows if "error" not in r[planner]]
    reached = [m for m in ok if m["reached_goal"]]

    def mean(vals):
        vals = list(vals)
        return sum(vals) / len(vals) if vals else None

    return {
        "scenarios": len(rows),
        "crashed": len(rows) - len(ok),
        "reached": len(reached),
        "success_rate": len(reached) / len(ok) if ok else None,
        "collided": sum(1 for m in ok if m["collisions"] > 0),
        "collisions": sum(m["collisions"] for m in ok),
        "collision_ticks": sum(m["collision_ticks"] for m in ok),
        "violated": sum(1 for m in ok if m["theta_dot_violations"] > 0),
        "theta_dot_violations": sum(m["theta_dot_violations"] for m in ok),
        "min_clearance_m": min((m["min_clearance_m"] for m in ok), default=None),
        "max_abs_theta_d_dot": max((m["max_abs_theta_d_dot"] for m in ok), default=None),
        "max_abs_theta_dot": max((m["max_abs_theta_dot"] for m in ok), default=None),
        "mean_time_reached_s": mean(m["time_s"] for m in reached),
        "mean_path_length_reached_m": mean(m["path_length_m"] for m in reached),
        "sim_time_s": sum(m["time_s"] for m in ok),
        "wall_s": sum(r[planner]["wall_s"] for r in rows),
    }


def document(scenarios: list, planners: list[str], rows: list[dict[str, dict]], meta: dict[str, Any]) -> dict:
    """The JSON document of a sweep."""
    return {
        "planners": planners,
        **meta,
        "scenarios": [{"name": s.name, "source": s.source, **rows[i]} for i, s in enumerate(scenarios)],
        "totals": {p: totals(rows, p) for p in planners},
    }


_COLS = (("ok", 3), ("time", 6), ("path", 6), ("coll", 4), ("clear", 6), ("θ̇d", 5), ("θ̇", 5), ("viol", 5))


def _cells(m: dict) -> list[str]:
    if "error" in m:
        return ["ERR", "-", "-", "-", "-", "-", "-", "-"]
    return [
        "yes" if m["reached_goal"] else "no",
        f"{m['time_s']:.1f}",
        f"{m['path_length_m']:.1f}",
        str(m["collisions"]),
        f"{m['min_clearance_m']:.2f}",
        f"{m['max_abs_theta_d_dot']:.3f}",
        f"{m['max_abs_theta_dot']:.3f}",
        str(m["theta_dot_violations"]),
    ]


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def table(doc: dict) -> str:
    """A readable table: one row per scenario, the planners side by side, then the totals."""
    planners = doc["planners"]
    names = [s["name"] for s in doc["scenarios"]]
    nw = max([8, *map(len, names)])
    group = "  ".join(f"{w_cell:>{w}}" for w_cell, w in _COLS)
    gw = len(group)
    lines = [f"{'':<{nw}}" + "".join(f" | {p:<{gw}}" for p in planners),
             f"{'scenario':<{nw}}" + "".join(f" | {group}" for _ in planners)]
    lines.append("-" * len(lines[-1]))
    for s in doc["scenarios"]:
        row = f"{s['name']:<{nw}}"
        for p in planners:
            row += " | " + "  ".join(f"{c:>{w}}" for c, (_, w) in zip(_cells(s[p]), _COLS, strict=True))
        lines.append(row)
    lines.append("")
    a = doc.get("a", A_SAFE)
    lines.append(f"totals (a = {a:.4f} rad/s; coll = collision events; viol = ticks with |θ̇| > a):")
    for p in planners:
        t = doc["totals"][p]
        n_ok = t["scenarios"] - t["crashed"]
        rate = "-" if t["success_rate"] is None else f"{100 * t['success_rate']:.1f} %"
        lines.append(
            f"  {p:<5}  reached {t['reached']}/{n_ok} ({rate}); collided {t['collided']} "
            f"({t['collisions']} events, {t['collision_ticks']} ticks); |θ̇| > a in {t['violated']} "
            f"({t['theta_dot_violations']} ticks); min clearance {_fmt(t['min_clearance_m'])} m; "
            f"max |θ̇_d| {_fmt(t['max_abs_theta_d_dot'])}, max |θ̇| {_fmt(t['max_abs_theta_dot'])} rad/s; "
            f"mean time (reached) {_fmt(t['mean_time_reached_s'], '.1f')} s"
            + (f"; CRASHED {t['crashed']}" if t["crashed"] else "")
        )
    lines.append(f"{len(names)} scenarios × {len(planners)} planner(s) in {doc['wall_time_s']:.1f} s wall "
                 f"(jobs {doc['jobs']})")
    return "\n".join(lines)


# -- entry point -------------------------------------------------------------------------

def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    jobs = (os.cpu_count() or 1) if args.jobs is None else args.jobs
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if not (math.isfinite(args.nominal_load) and 0 <= args.nominal_load <= 500):
        raise ConfigError(f"--nominal-load must be in [0, 500] kg, got {args.nominal_load}")
    if not (math.isfinite(args.decision_period) and args.decision_period > 0):
        raise ConfigError(f"--decision-period must be a positive number of seconds, got {args.decision_period}")
    if args.time_limit is not None and not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise ConfigError(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
    from services.common.gains import GAIN_PRESETS

    if args.gains not in GAIN_PRESETS and args.gains != "lmi":
        raise ConfigError(f"unknown gain preset {args.gains!r} (known: lmi, {', '.join(sorted(GAIN_PRESETS))})")
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise ConfigError(f"--out {args.out}: no such directory {Path(args.out).resolve().parent}")
    planners = ["fuzzy", "apf"] if args.planner == "both" else [args.planner]
    scenarios = load(args.scenarios, args.generate, args.seed)
    gains: Any = args.gains
    if args.gains == "lmi":  # solved once here, the same problem the gain manager solves at start
        from services.gains.synthesizer import GainSynthesizer

        gains = GainSynthesizer(m_nom=args.nominal_load).solve(load_range=(0.0, 75.0)).gains
    options: dict[str, Any] = {"gains": gains, "nominal_load_kg": args.nominal_load,
                               "planner_period_s": args.planner_period, "decision_period_s": args.decision_period}
    if args.time_limit is not None:
        options["time_limit"] = args.time_limit
    # Check the settings once here, so a bad rate is a ConfigError and not N crashed runs.
    from services.sim.worldsim import WorldSimError, check_settings

    try:
        check_settings(planner_period_s=args.planner_period)
    except WorldSimError as exc:
        raise ConfigError(str(exc)) from None

    show = args.progress if args.progress is not None else (sys.stderr.isatty() and not args.json)
    bar = Progress(len(scenarios) * len(planners), sys.stderr, bool(show))
    t0 = time.perf_counter()
    try:
        rows = run_sweep(scenarios, planners, options, jobs, bar)
    finally:
        bar.close()
    meta = {"jobs": jobs, "gains": args.gains, "nominal_load_kg": args.nominal_load,
            "planner_period_s": args.planner_period, "decision_period_s": args.decision_period, "a": A_SAFE,
            "wall_time_s": time.perf_counter() - t0}
    doc = document(scenarios, planners, rows, meta)
    text = json.dumps(doc, indent=1, allow_nan=False)
    if args.out:
        try:
            Path(args.out).write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--out {args.out}: cannot write: {exc.strerror or exc}") from None
    print(text if args.json else table(doc))
    crashed = sum(doc["totals"][p]["crashed"] for p in planners)
    for s in doc["scenarios"]:
        for p in planners:
            if "error" in s[p]:
                print(f"error: {s['name']} ({p}): {s[p]['error']}", file=sys.stderr)
    return 1 if crashed else 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
