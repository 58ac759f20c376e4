"""`cushion <verb>`: one entry point for every service and tool.

Each verb is a module with `main(argv) -> int`; bad arguments or config give
one line on stderr and exit code 2, a failed run exit code 1.
"""

from __future__ import annotations

import importlib
import sys

from services.common.registry import ENTRIES
from services.runtime.config import service_main

#: verb -> (module, one-line help), from the registry
VERBS: dict[str, tuple[str, str]] = {e.verb: (e.module, e.help) for e in ENTRIES if e.verb is not None}


def usage() -> str:
    width = max(map(len, VERBS))
    rows = "\n".join(f"  {v:<{width}}  {h}" for v, (_, h) in VERBS.items())
    return f"usage: cushion <verb> [--help] [args]\n\nverbs:\n{rows}\n"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        sys.stdout.write(usage())
        sys.exit(0)
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"error: unknown verb {verb!r} (known: {', '.join(VERBS)})", file=sys.stderr)
        sys.exit(2)
    module = importlib.import_module(VERBS[verb][0])
    entry = getattr(module, "main", None) or module.run
    service_main(entry, rest)


if __name__ == "__main__":
    main()
