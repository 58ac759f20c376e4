"""JSON Schemas exported from the msgspec Structs (for MCAP and other languages).

`cushion schemas export` writes `schemas/json/<Type>.json`; a test fails when
the files on disk differ from what the Structs give, so they cannot go stale.
Each schema has the message object at its root (`$defs` for nested types),
which is what MCAP's `jsonschema` encoding and Foxglove expect.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgspec

from .messages import MESSAGE_TYPES, Message

JSON_DIR = Path(__file__).resolve().parent / "json"


def schema_for(tp: type[Message]) -> dict:
    """Root-level JSON Schema (draft 2020-12) of one message type."""
    (_,), components = msgspec.json.schema_components([tp], ref_template="#/$defs/{name}")
    root = dict(components.pop(tp.__name__))
    out: dict = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"cushion.{tp.__name__}"}
    out.update(root)
    if components:
        out["$defs"] = components
    return out


def schema_text(tp: type[Message]) -> str:
    return json.dumps(schema_for(tp), indent=2, sort_keys=True) + "\n"


def export(directory: Path = JSON_DIR) -> list[Path]:
    """Write every schema; return the paths written."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, tp in sorted(MESSAGE_TYPES.items()):
        path = directory / f"{name}.json"
        path.write_text(schema_text(tp))
        written.append(path)
    return written


def stale(directory: Path = JSON_DIR) -> list[str]:
    """Names of schemas whose file is missing or differs from the Struct."""
    out = []
    for name, tp in sorted(MESSAGE_TYPES.items()):
        path = directory / f"{name}.json"
        if not path.exists() or path.read_text() != schema_text(tp):
            out.append(name)
    known = {f"{n}.json" for n in MESSAGE_TYPES}
    out += [f"{p.name} (no such type)" for p in directory.glob("*.json") if p.name not in known]
    return out
