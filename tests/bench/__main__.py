"""Run every benchmark in tests/bench: `python -m tests.bench [NAME ...] [--json] [--out FILE] [--text]` (`make bench`).

A benchmark is a module `bench_<name>.py` in this folder with `main(argv: list[str]) -> int`
that accepts `--json` (print one JSON object). They are found by file name, so a new one
needs no registration here. With NAME only the named ones run (`fuzzy` or `bench_fuzzy`).

Each benchmark runs once, in its --json mode; the driver writes every result, with the commit and the
machine, to one file (`runs/bench/<UTC date-time>.json`, or --out) and prints the goals table
(`tests/bench/goals.py`: each headline figure beside its goal). `python -m tests.bench.report FILE --readme
README.md` writes that table into the README's performance section. --json also prints the whole file's
object; --text runs each benchmark in its own human-readable mode instead (no file, no table).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib
import io
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
DEFAULT_DIR = ROOT / "runs" / "bench"


def discover() -> list[str]:
    """Module stems of the benchmarks in this folder, sorted."""
    return sorted(p.stem for p in HERE.glob("bench_*.py"))


def machine() -> dict:
    """What the figures were measured on: the commit, the cores, the load when the run started."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"commit": commit, "cpus": os.cpu_count(), "load_avg_1m": os.getloadavg()[0],
            "python": sys.version.split()[0],
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}


def run_one(stem: str) -> tuple[int, object, float]:
    """(exit code, JSON result or {"error": ...}, wall s) of one benchmark in its --json mode."""
    t0 = time.monotonic()
    try:
        mod = importlib.import_module(f"{__package__}.{stem}")
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = int(mod.main(["--json"]) or 0)
        text = buf.getvalue().strip()
        result = json.loads(text.splitlines()[-1] if text and not text.startswith(("{", "[")) else text) \
            if text else None
    except Exception as exc:  # one broken benchmark must not hide the others
        traceback.print_exc(file=sys.stderr)
        print(f"error: benchmark {stem.removeprefix('bench_')} failed: {exc}", file=sys.stderr)
        return 1, {"error": str(exc)}, time.monotonic() - t0
    return rc, result, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.bench", description="Run the benchmarks in tests/bench")
    p.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    p.add_argument("--json", action="store_true", help="also print the results file's object on stdout")
    p.add_argument("--out", type=Path, help="the results file (default: runs/bench/<UTC date-time>.json)")
    p.add_argument("--text", action="store_true", help="each benchmark's own text output (no file, no table)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)

    stems = discover()
    if args.names:
        wanted = {n if n.startswith("bench_") else f"bench_{n}" for n in args.names}
        unknown = sorted(wanted - set(stems))
        if unknown:
            print(f"error: no benchmark {unknown[0]} in {HERE} (have: {', '.join(stems) or 'none'})",
                  file=sys.stderr)
            return 2
        stems = [s for s in stems if s in wanted]

    if args.text:
        code = 0
        for stem in stems:
            print(f"== {stem.removeprefix('bench_')} ==", flush=True)
            try:
                rc = importlib.import_module(f"{__package__}.{stem}").main([])
            except Exception as exc:
                traceback.print_exc(file=sys.stderr)
                print(f"error: benchmark {stem.removeprefix('bench_')} failed: {exc}", file=sys.stderr)
                rc = 1
            code = max(code, int(rc or 0))
            print(flush=True)
        return code

    from .goals import format_table

    doc = {"machine": machine(), "results": {}, "wall_s": {}}
    code = 0
    for stem in stems:
        name = stem.removeprefix("bench_")
        print(f"== {name} ...", end="", flush=True, file=sys.stderr)
        rc, result, wall = run_one(stem)
        print(f" {wall:.1f} s{'' if rc == 0 else f' (exit {rc})'}", file=sys.stderr, flush=True)
        doc["results"][name] = result
        doc["wall_s"][name] = round(wall, 2)
        code = max(code, rc)
    out = args.out or DEFAULT_DIR / f"{doc['machine']['date'].replace(':', '')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    if args.json:
        print(json.dumps(doc, indent=2, sort_keys=True))
    else:
        print(format_table(doc))
    print(f"results: {out}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
