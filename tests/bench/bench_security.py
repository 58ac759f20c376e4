"""Benchmark: what zenoh's security costs, side by side in one invocation.

- Session open + close against a local router: no credentials (no access control), user/password with the
  generated ACL, mutual TLS with the ACL (median of N each, ms).
- The `make run` eq. (28) run (68 s of sim time) with `cushion run`'s default security (usrpwd + ACL) and
  with `--insecure`, alternating (median wall s each, and the ratio).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path


def open_times(n: int, d: Path) -> dict[str, list[float]]:
    """Open + close times (s) against three routers up at once (none, usrpwd + ACL, mTLS + ACL), interleaved
    round-robin so the machine's load falls on each alike."""
    import contextlib

    import zenoh

    from services.runtime import security as sec
    from services.runtime.launch import Stack

    kinds = ("none", "usrpwd", "mtls")
    out: dict[str, list[float]] = {k: [] for k in kinds}
    with contextlib.ExitStack() as es:
        confs = {}
        for kind in kinds:
            prep = None if kind == "none" else sec.prepare(d / kind, sec.principals_for(["controller"]), mode=kind)
            stack = es.enter_context(Stack(d / f"logs-{kind}", security=prep))
            stack.start_router()
            confs[kind] = stack.client_config("controller")
            zenoh.open(confs[kind]).close()  # warm up
        for _ in range(n):
            for kind in kinds:
                t0 = time.perf_counter()
                zenoh.open(confs[kind]).close()
                out[kind].append(time.perf_counter() - t0)
    return out


def main(argv: list[str]) -> int:
    from services.run.cli import parser, run

    p = argparse.ArgumentParser(prog="bench_security")
    p.add_argument("--json", action="store_true")
    p.add_argument("--opens", type=int, default=30)
    p.add_argument("--repeat", type=int, default=2, help="eq28 runs per setting")
    p.add_argument("--no-runs", action="store_true", help="session open times only")
    args = p.parse_args(argv)

    out: dict = {"open_ms_median": {}, "runs": args.repeat}
    with tempfile.TemporaryDirectory() as d:
        for kind, times in open_times(args.opens, Path(d)).items():
            out["open_ms_median"][kind] = 1e3 * statistics.median(times)
        walls: dict[str, list[float]] = {"secure": [], "insecure": []}
        for i in range(0 if args.no_runs else args.repeat):
            for label, extra in (("secure", []), ("insecure", ["--insecure"])):
                code, s = run(parser().parse_args(["--scenario", "eq28", "--out", f"{d}/{label}{i}", *extra]))
                if code != 0:
                    raise RuntimeError(f"{label} run failed: {s['failures']}")
                walls[label].append(s["wall_time_s"])
    if walls["secure"]:
        out["eq28_wall_s_median"] = {k: statistics.median(v) for k, v in walls.items()}
        out["eq28_wall_s"] = walls
        out["ratio_secure_over_insecure"] = out["eq28_wall_s_median"]["secure"] / out["eq28_wall_s_median"]["insecure"]
    if args.json:
        print(json.dumps(out))
        return 0
    o = out["open_ms_median"]
    print(f"session open + close, median of {args.opens}: none {o['none']:.2f} ms, usrpwd + ACL {o['usrpwd']:.2f} ms, "
          f"mTLS + ACL {o['mtls']:.2f} ms")
    if walls["secure"]:
        w = out["eq28_wall_s_median"]
        print(f"eq28 (68 s sim), median of {args.repeat}: usrpwd + ACL {w['secure']:.2f} s wall, --insecure "
              f"{w['insecure']:.2f} s wall (x{out['ratio_secure_over_insecure']:.3f})")
    return 0
