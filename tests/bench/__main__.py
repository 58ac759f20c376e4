"""Run every benchmark in tests/bench: `python -m tests.bench [--json] [NAME ...]` (`make bench`).

A benchmark is a module `bench_<name>.py` in this folder with `main(argv: list[str]) -> int`
that accepts `--json` (print one JSON object). They are found by file name, so a new one
needs no registration here. With NAME only the named ones run (`fuzzy` or `bench_fuzzy`).
With --json the output is one object {name: that benchmark's object}.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def discover() -> list[str]:
    """Module stems of the benchmarks in this folder, sorted."""
    return sorted(p.stem for p in HERE.glob("bench_*.py"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.bench", description="Run the benchmarks in tests/bench")
    p.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON object keyed by benchmark")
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

    code = 0
    results: dict[str, object] = {}
    for stem in stems:
        name = stem.removeprefix("bench_")
        try:
            mod = importlib.import_module(f"{__package__}.{stem}")
            if args.json:
                buf = io.StringIO()
                with contextlib.redirect_stdout(buf):
                    rc = mod.main(["--json"])
                results[name] = json.loads(buf.getvalue()) if buf.getvalue().strip() else None
            else:
                print(f"== {name} ==", flush=True)
                rc = mod.main([])
                print(flush=True)
        except Exception as exc:  # one broken benchmark must not hide the others
            traceback.print_exc(file=sys.stderr)
            print(f"error: benchmark {name} failed: {exc}", file=sys.stderr)
            results[name] = {"error": str(exc)}
            rc = 1
        code = max(code, int(rc or 0))
    if args.json:
        print(json.dumps(results, indent=2))
    return code


if __name__ == "__main__":
    sys.exit(main())
