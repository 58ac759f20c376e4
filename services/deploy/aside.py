"""Move a restarted recorder's previous files aside (`run.mcap` -> `run.1.mcap`, the next free number), so a
restart never overwrites a recording. `python -m services.deploy.aside FILE...` (the systemd unit's ExecStartPre)."""

from __future__ import annotations

import sys
from pathlib import Path


def set_aside(paths: list[str]) -> list[Path]:
    """Rename each existing file to `<stem>.<n><suffix>` with the first free n; return the new paths."""
    moved = []
    for a in paths:
        p = Path(a)
        if not p.is_file():
            continue
        n = 1
        while p.with_name(f"{p.stem}.{n}{p.suffix}").exists():
            n += 1
        target = p.with_name(f"{p.stem}.{n}{p.suffix}")
        p.replace(target)
        moved.append(target)
    return moved


if __name__ == "__main__":
    set_aside(sys.argv[1:])
