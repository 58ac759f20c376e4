"""`cushion fuzzy`: evaluate the fuzzy steering system for one input and show how it decided.

    cushion fuzzy --dl 1.1 --df 2.3 --dr 3 --af 15 [--rules FILE] [--json]

prints the memberships of every input term, the rules that fired with their strengths and
the steering angle A_D [deg, positive = turn right]. Exit codes: 0 success, 2 bad arguments
(non-finite numbers) or a bad rules file, each reported in one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TextIO

from .fuzzy import INPUTS, OUTPUT, UNITS, Explanation, FuzzyConfigError, FuzzySystem


class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of printing the usage, so an error is one line."""

    def error(self, message: str):
        raise _ArgError(f"{self.prog}: {message}")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cushion fuzzy", description="Evaluate the fuzzy steering system (paper Section III) "
                                                  "for one input: memberships, fired rules and A_D.")
    for flag, name, side in (("--dl", "D_L", "left"), ("--df", "D_F", "front"), ("--dr", "D_R", "right")):
        p.add_argument(flag, type=float, required=True, metavar="M",
                       help=f"{name}, distance to the {side} obstacle [m]")
    p.add_argument("--af", type=float, required=True, metavar="DEG",
                   help="A_F, angle to the goal [deg], positive = goal to the right")
    p.add_argument("--rules", metavar="FILE", help="fuzzy data file (default: the packaged fuzzy_rules.toml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def format_explanation(e: Explanation, raw: dict[str, float], source: str) -> str:
    """The human-readable report of one evaluation."""
    lines = [f"fuzzy steering ({source}; Mamdani min/max, centroid: {e.method})", "inputs:"]
    for name in INPUTS:
        used = e.inputs[name]
        how = "wrapped" if name == "A_F" else "clipped"
        note = "" if used == raw[name] else f"   (given {raw[name]:g}; {how})"
        lines.append(f"  {name} = {used:g} {UNITS[name]}{note}")
    lines.append("memberships:")
    for name, terms in e.memberships.items():
        cells = "  ".join(f"{t}={mu:.4f}" for t, mu in terms.items())
        lines.append(f"  {name:<4} {cells}")
    lines.append("fired rules:")
    lines.append(f"  {'rule':>4}  {'D_L':<4}{'D_F':<4}{'D_R':<4}{'A_F':<4}   {OUTPUT:<5}{'strength':>9}")
    for f in e.fired:
        conds = "".join(f"{f.conditions[n]:<4}" for n in INPUTS)
        lines.append(f"  {f.number:>4}  {conds}-> {f.consequent:<5}{f.strength:>9.4f}")
    turn = "turn right" if e.a_d > 0 else "turn left" if e.a_d < 0 else "straight on"
    lines.append(f"A_D = {e.a_d:.4f} deg ({turn})")
    return "\n".join(lines)


def run(argv: list[str], stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    """Entry point of `cushion fuzzy`; returns the exit code."""
    out = sys.stdout if stdout is None else stdout
    err = sys.stderr if stderr is None else stderr
    try:
        args = _parser().parse_args(argv)
    except _ArgError as exc:
        print(f"error: {exc}", file=err)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    raw = {"D_L": args.dl, "D_F": args.df, "D_R": args.dr, "A_F": args.af}
    for flag, (name, v) in zip(("--dl", "--df", "--dr", "--af"), raw.items(), strict=True):
        if not math.isfinite(v):
            print(f"error: cushion fuzzy: {flag} ({name}) must be a finite number, got {v}", file=err)
            return 2
    try:
        system = FuzzySystem.from_file(args.rules) if args.rules else FuzzySystem.default()
    except FuzzyConfigError as exc:
        print(f"error: {exc}", file=err)
        return 2
    e = system.explain(args.dl, args.df, args.dr, args.af)
    if args.json:
        obj = {"given": raw, **e.to_dict(), "rules_file": system.source}
        print(json.dumps(obj, indent=2), file=out)
    else:
        print(format_explanation(e, raw, system.source), file=out)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`cushion fuzzy` (and `python -m services.planner.fuzzy_cli`)."""
    return run(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
