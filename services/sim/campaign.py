"""`cushion campaign`: a seeded, bounded randomized campaign of in-process runs, with totals.

    cushion campaign [--runs 1000] [--seed 0] [--jobs N] [--time-limit 60] [--json] [--out FILE]
    cushion campaign --seed S --case I [--case J ...]     (replay single cases of a campaign)
    cushion campaign ... --save-failures tests/regression/campaign.json   (failing cases become regressions)

Every run is case I of seed S: its parameters are drawn from ``np.random.default_rng([S, I])``
alone (`draw_case`, pure), so a case reproduces from (S, I) whatever --runs or --jobs were.
Cases cycle through six slots by I mod 6 (fuzzy world, apf world, fuzzy, apf, eq28 path,
eq13-step path: two thirds world runs, one third fixed paths) and through the gain sets
lmi, paper-safe, paper-unconstrained by (I div 6) mod 3, so every planner × gain set group
is filled evenly; the rest is random:

- world runs (`services.sim.worldsim.simulate_world`, the stack's cores, the planner called
  every 0.05 s as the planner node does): one random 8 × 6 m room checked solvable with
  0.5 m clearance (`twin.rooms.generate_rooms(1, room_seed)`), true load uniform 0–75 kg,
  speed uniform 0.3–0.6 m/s, sensor noise 0 (one case in four) or uniform 0–0.05 m std, and a
  per-run cap of --time-limit s of sim time (default 60 s: the rooms are reached in 10–40 s);
- path runs (`services.sim.batch.simulate` on eq28 (65 s) or eq13-step (20 s)): true load
  uniform 0–75 kg, controller nominal 60 kg.

The lmi gains are the gain manager's (`GainSynthesizer(m_nom=60).solve(load_range=(0, 75))`),
solved once here. Per group (planner or path / gain set) the report gives runs, reached, runs
and samples with |θ̇| > a, collisions, timeouts, runs with controller stops, min clearance
(m), max |θ̇| and max |θ̇_d| (rad/s), and it lists every failing case (its seed, index and
parameters, and the command that replays it).

A failure is a |θ̇| > a sample under gains that claim |θ̇| ≤ a (lmi: certified; paper-safe:
the paper's claim), any collision, or a crashed run. paper-unconstrained claims nothing (the
paper's hand-tuned gains exceed a on the eq13-step heading step, tests/unit/test_batch.py):
its violations are listed as expected and do not fail the campaign. Exit code 0 when there
is no failure, 1 otherwise; bad arguments: one line, exit 2.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from services.common.limits import A_SAFE
from services.runtime.config import _Parser
from services.runtime.errors import ConfigError

PLANNERS = ("fuzzy", "apf")
PATHS = ("eq28", "eq13-step")
GAIN_SETS = ("lmi", "paper-safe", "paper-unconstrained")
#: Gain sets that claim nothing about |θ̇| ≤ a: their violations are expected, not failures.
UNCLAIMED = frozenset({"paper-unconstrained"})
#: (kind, planner or path) per slot I mod 6: world runs twice as often as path runs.
SLOTS = (("world", "fuzzy"), ("world", "apf"), ("world", "fuzzy"), ("world", "apf"),
         ("path", "eq28"), ("path", "eq13-step"))
LOAD_RANGE_KG = (0.0, 75.0)  # Table I
NOMINAL_LOAD_KG = 60.0  # the load the controller assumes, as in `cushion run`
SPEED_RANGE = (0.3, 0.6)  # m/s; 0.6 m/s is Table I's limit
MAX_NOISE_M = 0.05  # m, sensor noise std upper bound
PATH_TOLERANCE_M = 0.3  # m: a path run "reached" when its final position error is within this
DEFAULT_TIME_LIMIT_S = 60.0
MAX_RUNS = 1_000_000


@dataclass(frozen=True)
class Case:
    """One run of a campaign: everything needed to reproduce it (units m, s, kg).

    kind "world": planner fuzzy|apf in the room `generate_rooms(1, room_seed, speed=speed,
    sensor_noise=sensor_noise, time_limit=time_limit_s)` with load_kg; kind "path": planner is
    the path name (eq28 | eq13-step), room_seed/speed/sensor_noise unused (None / 0).
    """

    seed: int
    index: int
    kind: str
    planner: str
    gains: str
    load_kg: float
    room_seed: int | None = None
    speed: float = 0.0
    sensor_noise: float = 0.0
    time_limit_s: float = DEFAULT_TIME_LIMIT_S

    @property
    def group(self) -> str:
        return f"{self.planner}/{self.gains}"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Case:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown case field(s): {', '.join(unknown)}")
        return cls(**d)

    def command(self) -> str:
        """The command line that replays this case."""
        return (f"cushion campaign --seed {self.seed} --case {self.index} "
                f"--time-limit {self.time_limit_s:g}")


def draw_case(seed: int, index: int, time_limit_s: float = DEFAULT_TIME_LIMIT_S) -> Case:
    """Case `index` of campaign `seed` (pure: a function of its arguments only)."""
    kind, planner = SLOTS[index % len(SLOTS)]
    gains = GAIN_SETS[(index // len(SLOTS)) % len(GAIN_SETS)]
    rng = np.random.default_rng([int(seed), int(index)])
    # Rounded to readable figures: the printed parameters are the exact ones.
    load = round(float(rng.uniform(*LOAD_RANGE_KG)), 1)
    if kind == "path":
        return Case(seed, index, kind, planner, gains, load, time_limit_s=float(time_limit_s))
    room_seed = int(rng.integers(0, 2**31))
    speed = round(float(rng.uniform(*SPEED_RANGE)), 2)
    noise = 0.0 if rng.random() < 0.25 else round(float(rng.uniform(0.0, MAX_NOISE_M)), 3)
    return Case(seed, index, kind, planner, gains, load, room_seed, speed, noise, float(time_limit_s))


def scenario_for(case: Case):
    """The world scenario of a world case (twin.scenario.Scenario)."""
    from dataclasses import replace

    from twin.rooms import generate_rooms

    room = generate_rooms(1, case.room_seed, speed=case.speed, sensor_noise=case.sensor_noise,
                          time_limit=case.time_limit_s)[0]
    return replace(room, name=f"campaign-{case.seed}-{case.index:05d}", load_kg=case.load_kg,
                   source=f"campaign seed {case.seed} case {case.index}")


def lmi_gains():
    """The gain manager's certified gains for 0–75 kg at the nominal 60 kg (services.common.gains.Gains)."""
    from services.gains.synthesizer import GainSynthesizer

    return GainSynthesizer(m_nom=NOMINAL_LOAD_KG).solve(load_range=LOAD_RANGE_KG).gains


def gain_table(names=GAIN_SETS) -> dict[str, Any]:
    """Gain set name -> what the simulators take (a preset name, or the solved lmi Gains)."""
    return {n: (lmi_gains() if n == "lmi" else n) for n in names}


def _summary(case: Case, m: dict, reached: bool, stop_reason: str, stop_ticks: int, thd_d: float) -> dict:
    return {
        "reached": bool(reached),
        "stop_reason": stop_reason,
        "time_s": float(m["t_last_s"] if m.get("time_s") is None else m["time_s"]),
        "theta_dot_violations": int(m["theta_dot_violations"]),
        "max_abs_theta_dot": float(m["max_abs_theta_dot"]),
        "max_abs_theta_d_dot": float(thd_d),
        "collisions": int(m.get("collisions", 0)),
        "collision_ticks": int(m.get("collision_ticks", 0)),
        "min_clearance_m": m.get("min_clearance_m"),
        "controller_stop_ticks": int(stop_ticks),
        "rmse": m["rmse"],
    }


def run_case(case: Case, gains: dict[str, Any], scenario=None) -> dict:
    """Simulate one case; its outcome (see `_summary`), or {"error": ...} when it raised. Adds wall_s.

    scenario: a world case's scenario as stored (a regression file), instead of drawing it again.
    """
    t0 = time.perf_counter()
    try:
        g = gains[case.gains]
        if case.kind == "world":
            from services.sim.worldsim import simulate_world

            world = scenario if scenario is not None else scenario_for(case)
            res = simulate_world(world, case.planner, gains=g, nominal_load_kg=NOMINAL_LOAD_KG,
                                 planner_period_s=0.05, record=False)
            m = res.metrics
            # The planner's own θ̇_d and the reference as the controller evaluated it at each tick.
            thd_d = max(m["max_abs_theta_d_dot"], m["max_abs_theta_d_dot_tracked"])
            out = _summary(case, m, m["reached_goal"], m["stop_reason"], m["controller_stop_ticks"], thd_d)
        elif case.kind == "path":
            from services.common.paths import get_path
            from services.reference.core import ReferenceSource
            from services.sim.batch import simulate

            r = simulate(case.planner, g, true_load_kg=case.load_kg, nominal_load_kg=NOMINAL_LOAD_KG)
            m = r.metrics
            stops = sum(1 for mode in r.modes if mode != "track")
            # θ̇_d of every sample the reference source publishes (20 Hz grid of the run).
            src = ReferenceSource(get_path(case.planner))
            samples = (src.tick(int(round(t * 1e9))) for t in r.t)
            thd_d = max((abs(float(s.Xd_dot[2])) for s in samples if s is not None), default=0.0)
            final = m["final_error_m"]
            reached = final is not None and final <= PATH_TOLERANCE_M
            out = _summary(case, m, reached, "end_of_path", stops, thd_d)
        else:
            raise ValueError(f"unknown case kind {case.kind!r}")
    except Exception as exc:  # reported per case; the campaign goes on
        last = traceback.extract_tb(exc.__traceback__)[-1]
        out = {"error": f"{type(exc).__name__}: {exc} ({Path(last.filename).name}:{last.lineno})"}
    out["wall_s"] = time.perf_counter() - t0
    return out


def failure_kinds(case: Case, out: dict) -> list[str]:
    """Why a case fails ([] = it does not): crashed, theta_dot (under gains that claim |θ̇| ≤ a), collision."""
    if "error" in out:
        return ["crashed"]
    why = []
    if out["theta_dot_violations"] > 0 and case.gains not in UNCLAIMED:
        why.append("theta_dot")
    if out["collisions"] > 0:
        why.append("collision")
    return why


# -- running -----------------------------------------------------------------------------

def _worker(case: Case, gains: dict[str, Any]) -> tuple[int, dict]:
    return case.index, run_case(case, gains)


def run_cases(cases: list[Case], gains: dict[str, Any], jobs: int, progress=None) -> dict[int, dict]:
    """Outcome per case index (independent of completion order); jobs > 1 uses a process pool."""
    results: dict[int, dict] = {}
    if jobs <= 1 or len(cases) <= 1:
        for c in cases:
            results[c.index] = run_case(c, gains)
            if progress:
                progress.update(f"{c.group} #{c.index}")
        return results
    # Import the cores before the workers fork, so every worker runs the same code.
    import services.planner.apf  # noqa: F401
    import services.planner.core  # noqa: F401
    import services.sim.batch  # noqa: F401
    import services.sim.worldsim  # noqa: F401
    import twin.rooms  # noqa: F401

    by_index = {c.index: c for c in cases}
    with cf.ProcessPoolExecutor(max_workers=min(jobs, len(cases))) as pool:
        futures = {pool.submit(_worker, c, gains): c.index for c in cases}
        for fut in cf.as_completed(futures):
            i = futures[fut]
            try:
                out = fut.result()[1]
            except Exception as exc:  # a worker died (killed, out of memory): that case crashed
                out = {"error": f"worker failed: {type(exc).__name__}: {exc}", "wall_s": 0.0}
            results[i] = out
            if progress:
                progress.update(f"{by_index[i].group} #{i}")
    return results


# -- reporting (pure) ----------------------------------------------------------------------

def group_totals(cases: list[Case], results: dict[int, dict]) -> dict[str, dict]:
    """Totals per group "planner/gains" (planner: fuzzy, apf, or the path), in a fixed order."""
    order = [f"{p}/{g}" for p in (*PLANNERS, *PATHS) for g in GAIN_SETS]
    groups: dict[str, list[tuple[Case, dict]]] = {}
    for c in cases:
        groups.setdefault(c.group, []).append((c, results[c.index]))
    out = {}
    for name in sorted(groups, key=lambda n: order.index(n) if n in order else len(order)):
        rows = groups[name]
        ok = [r for _, r in rows if "error" not in r]
        clear = [r["min_clearance_m"] for r in ok if r["min_clearance_m"] is not None]
        out[name] = {
            "runs": len(rows),
            "crashed": len(rows) - len(ok),
            "reached": sum(r["reached"] for r in ok),
            "violated_runs": sum(1 for r in ok if r["theta_dot_violations"] > 0),
            "theta_dot_violations": sum(r["theta_dot_violations"] for r in ok),
            "collided_runs": sum(1 for r in ok if r["collisions"] > 0),
            "collisions": sum(r["collisions"] for r in ok),
            "timeouts": sum(1 for r in ok if r["stop_reason"] == "time_limit"),
            "stopped_runs": sum(1 for r in ok if r["controller_stop_ticks"] > 0),
            "min_clearance_m": min(clear, default=None),
            "max_abs_theta_dot": max((r["max_abs_theta_dot"] for r in ok), default=None),
            "max_abs_theta_d_dot": max((r["max_abs_theta_d_dot"] for r in ok), default=None),
            "claims_safe": name.split("/")[1] not in UNCLAIMED,
            "sim_time_s": sum(r["time_s"] for r in ok),
            "wall_s": sum(r["wall_s"] for _, r in rows),
        }
    return out


def document(cases: list[Case], results: dict[int, dict], meta: dict[str, Any]) -> dict:
    """The JSON document of a campaign: meta, per-group totals, grand totals, failing and expected cases."""
    groups = group_totals(cases, results)
    failures, expected = [], []
    for c in cases:
        r = results[c.index]
        why = failure_kinds(c, r)
        entry = {"case": c.to_dict(), "command": c.command(), "why": why,
                 **{k: r.get(k) for k in ("error", "theta_dot_violations", "max_abs_theta_dot", "collisions",
                                          "min_clearance_m", "reached") if k in r}}
        if why:
            failures.append(entry)
        elif "error" not in r and r["theta_dot_violations"] > 0:
            expected.append({**entry, "why": ["theta_dot (gains claim no bound)"]})
    total = {k: sum(g[k] for g in groups.values())
             for k in ("runs", "crashed", "reached", "violated_runs", "theta_dot_violations", "collided_runs",
                       "collisions", "timeouts", "stopped_runs")}
    claimed = [g for g in groups.values() if g["claims_safe"]]
    total["claimed_violations"] = sum(g["theta_dot_violations"] for g in claimed)
    total["claimed_violated_runs"] = sum(g["violated_runs"] for g in claimed)
    total["failures"] = len(failures)
    total["expected_violated_runs"] = len(expected)
    return {**meta, "a": A_SAFE, "groups": groups, "totals": total, "failures": failures, "expected": expected}


def regression_entries(doc: dict) -> list[dict]:
    """One regression entry per failing case of `doc`: the case, its world scenario spelled out (so a
    change to the room generator cannot change what is replayed) and the figures found."""
    from twin.scenario import to_dict

    out = []
    for f in doc["failures"]:
        case = Case.from_dict(f["case"])
        out.append({
            "case": case.to_dict(),
            "scenario": to_dict(scenario_for(case)) if case.kind == "world" else None,
            "found": {k: f.get(k) for k in ("why", "error", "theta_dot_violations", "max_abs_theta_dot",
                                            "collisions", "min_clearance_m") if k in f},
            "command": f["command"],
            "status": "open",
            "reason": "",
        })
    return out


def save_failures(path: Path, doc: dict) -> int:
    """Add the failing cases of `doc` to the regression file `path` (JSON {"cases": [...]}; created when
    missing; a case already there, by seed and index, is kept as it is). Returns how many were added."""
    try:
        stored = json.loads(path.read_text(encoding="utf-8")) if path.exists() else {"cases": []}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--save-failures {path}: cannot read: {exc}") from None
    seen = {(e["case"]["seed"], e["case"]["index"]) for e in stored.get("cases", [])}
    new = [e for e in regression_entries(doc) if (e["case"]["seed"], e["case"]["index"]) not in seen]
    stored.setdefault("cases", []).extend(new)
    try:
        path.write_text(json.dumps(stored, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--save-failures {path}: cannot write: {exc.strerror or exc}") from None
    return len(new)


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def table(doc: dict) -> str:
    """A readable report: one row per group, the totals, then every failing case."""
    head = (f"{'group':<30} {'runs':>5} {'reach':>5} {'θ̇>a runs':>9} {'samples':>7} {'coll':>4} "
            f"{'t/out':>5} {'stops':>5} {'clear m':>7} {'max θ̇':>6} {'max θ̇d':>6}")
    lines = [f"campaign seed {doc['seed']}: {doc['runs']} runs, time limit {doc['time_limit_s']:g} s, "
             f"a = {doc['a']:.4f} rad/s", head, "-" * len(head)]
    for name, g in doc["groups"].items():
        tag = "" if g["claims_safe"] else " *"
        lines.append(
            f"{name + tag:<30} {g['runs']:>5} {g['reached']:>5} {g['violated_runs']:>9} "
            f"{g['theta_dot_violations']:>7} {g['collisions']:>4} {g['timeouts']:>5} {g['stopped_runs']:>5} "
            f"{_fmt(g['min_clearance_m'], '.2f'):>7} {_fmt(g['max_abs_theta_dot']):>6} "
            f"{_fmt(g['max_abs_theta_d_dot']):>6}" + (f"  CRASHED {g['crashed']}" if g["crashed"] else ""))
    t = doc["totals"]
    lines += ["", "* claims no |θ̇| bound: its violations are expected, not failures",
              f"totals: {t['runs']} runs, reached {t['reached']}, |θ̇| > a in {t['claimed_violated_runs']} runs "
              f"({t['claimed_violations']} samples) under gains that claim the bound "
              f"(+{t['expected_violated_runs']} expected), collisions {t['collisions']}, "
              f"timeouts {t['timeouts']}, crashed {t['crashed']}; "
              f"{doc['wall_time_s']:.1f} s wall (jobs {doc['jobs']})"]
    if doc["failures"]:
        lines.append(f"FAILURES ({len(doc['failures'])}):")
        for f in doc["failures"]:
            c = f["case"]
            params = ", ".join(f"{k}={v}" for k, v in c.items() if k not in ("seed", "index") and v is not None)
            lines.append(f"  #{c['index']} {'+'.join(f['why'])}: {params}  ->  {f['command']}")
    else:
        lines.append("no failures")
    return "\n".join(lines)


# -- entry point -------------------------------------------------------------------------

def parser() -> _Parser:
    p = _Parser(prog="cushion campaign",
                description="A seeded randomized campaign of in-process runs (worlds and fixed paths) with totals.")
    p.add_argument("--runs", type=int, default=1000, metavar="N", help="number of runs (default 1000)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="campaign seed (default 0)")
    p.add_argument("--case", type=int, action="append", default=[], metavar="I",
                   help="run only case I of the seed (repeatable): replays a listed failure")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT_S, metavar="S",
                   help=f"per world run cap in sim seconds (default {DEFAULT_TIME_LIMIT_S:g})")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="worker processes (default: CPU count)")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    p.add_argument("--out", metavar="FILE", help="also write the JSON document to FILE")
    p.add_argument("--save-failures", metavar="FILE",
                   help="add every failing case (with its scenario) to the regression file FILE "
                        "(e.g. tests/regression/campaign.json, replayed by tests/unit/test_campaign_regressions.py)")
    prog = p.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="show a progress bar on stderr (default: only when stderr is a terminal, not with --json)")
    prog.add_argument("--no-progress", dest="progress", action="store_false", help="never show the progress bar")
    return p


def check_args(args) -> int:
    """Validate the arguments (ConfigError, one line); return the job count."""
    jobs = (os.cpu_count() or 1) if args.jobs is None else args.jobs
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if not 1 <= args.runs <= MAX_RUNS:
        raise ConfigError(f"--runs must be in [1, {MAX_RUNS}], got {args.runs}")
    if not 0 <= args.seed < 2**63:
        raise ConfigError(f"--seed must be in [0, 2**63), got {args.seed}")
    if not (math.isfinite(args.time_limit) and 0 < args.time_limit <= 3600):
        raise ConfigError(f"--time-limit must be in (0, 3600] s, got {args.time_limit}")
    bad = [i for i in args.case if not 0 <= i < MAX_RUNS]
    if bad:
        raise ConfigError(f"--case must be in [0, {MAX_RUNS}), got {bad[0]}")
    for flag, v in (("--out", args.out), ("--save-failures", args.save_failures)):
        if v and not Path(v).resolve().parent.is_dir():
            raise ConfigError(f"{flag} {v}: no such directory {Path(v).resolve().parent}")
    return jobs


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    jobs = check_args(args)
    indices = sorted(set(args.case)) if args.case else range(args.runs)
    cases = [draw_case(args.seed, i, args.time_limit) for i in indices]
    from services.sim.sweep import Progress

    gains = gain_table()
    show = args.progress if args.progress is not None else (sys.stderr.isatty() and not args.json)
    bar = Progress(len(cases), sys.stderr, bool(show))
    t0 = time.perf_counter()
    try:
        results = run_cases(cases, gains, jobs, bar)
    finally:
        bar.close()
    meta = {"seed": args.seed, "runs": len(cases), "time_limit_s": args.time_limit, "jobs": jobs,
            "nominal_load_kg": NOMINAL_LOAD_KG, "wall_time_s": time.perf_counter() - t0}
    doc = document(cases, results, meta)
    text = json.dumps(doc, indent=1, allow_nan=False)
    if args.out:
        try:
            Path(args.out).write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--out {args.out}: cannot write: {exc.strerror or exc}") from None
    print(text if args.json else table(doc))
    if args.save_failures and doc["failures"]:
        n = save_failures(Path(args.save_failures), doc)
        print(f"{n} new failing case(s) added to {args.save_failures}", file=sys.stderr)
    return 1 if doc["failures"] else 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
