"""`cushion schemas export|check`: write the JSON Schemas, or fail when they are stale."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import export


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="cushion schemas", description=__doc__)
    p.add_argument("action", choices=["export", "check"])
    p.add_argument("--dir", type=Path, default=export.JSON_DIR)
    args = p.parse_args(argv)
    if args.action == "export":
        for path in export.export(args.dir):
            print(path)
        return 0
    stale = export.stale(args.dir)
    if stale:
        print("stale JSON Schemas (run `cushion schemas export`): " + ", ".join(stale))
        return 1
    print(f"{len(export.MESSAGE_TYPES)} schemas up to date in {args.dir}")
    return 0
