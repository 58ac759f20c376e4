"""Scenario files (README: Scenario files): a room, obstacles, a start pose and a goal.

Format
------
One JSON or TOML object per scenario, or ``{"scenarios": [...]}`` for a set::

    {"name": "demo", "room": [8, 6], "start": [1, 1, 0.785], "goal": [7, 5],
     "obstacles": [{"type": "box", "center": [4, 3], "size": [1, 2]},
                   {"type": "circle", "center": [2, 4], "radius": 0.5}]}

Required keys: ``name`` (str: letters, digits and ``_ . + : @ -``, at most 64
characters, unique within a loaded set), ``room`` [w, h] (m), ``start``
[x, y, θ] (m, m, rad, θ counter-clockwise from +x), ``goal`` [x, y] (m),
``obstacles`` (a list, may be empty). Walls bound [0, w] × [0, h].

Optional keys and defaults: ``speed`` 0.5 (m/s, in (0, 0.6]: 0.6 m/s is the
robot's Table I limit), ``load_kg`` 60 (kg, in [0, 75] as in Table I),
``goal_tolerance`` 0.3 (m, > 0), ``time_limit`` 120 (s, > 0), ``sensor_noise``
0 (m, standard deviation of the range noise, ≥ 0), ``seed`` 0 (int ≥ 0, seeds
the sensor noise), ``robot_radius`` 0.35 (m, > 0, the footprint disc).

Rejected, with one line naming the scenario and the field: unknown keys (at
the top, in a set, inside obstacles), missing keys, wrong types (booleans are
not numbers), non-finite numbers, non-positive sizes, out-of-range options,
duplicate JSON keys, and impossible scenes: a start or goal whose footprint
meets an obstacle or a wall (footprint clearance ≤ 0) or lies outside the room.
Every error is a `ScenarioError` (a `ValueError`).

Built-ins (`BUILTIN`, documented next to their definitions below): ``paper-sim``,
``paper-experiment``, ``corridor``, ``doorway``, ``clutter``. Each one is
solvable with 0.5 m clearance in the sense of `twin.rooms.find_path`
(checked by tests/unit/test_scenario.py).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twin.world import DEFAULT_ROBOT_RADIUS, Box, Circle, Obstacle, World

__all__ = [
    "BUILTIN",
    "MAX_SPEED",
    "Scenario",
    "ScenarioError",
    "dump",
    "dumps",
    "get_scenario",
    "load_scenarios",
    "parse_scenario",
    "to_dict",
]

MAX_SPEED = 0.6  # m/s, Table I: v ≤ 0.6 m/s
MAX_LOAD_KG = 75.0  # kg, Table I: m ≤ 75 kg
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+:@-]{0,63}$")

_REQUIRED = ("name", "room", "start", "goal", "obstacles")
_OPTIONAL = {
    "speed": 0.5,
    "load_kg": 60.0,
    "goal_tolerance": 0.3,
    "time_limit": 120.0,
    "sensor_noise": 0.0,
    "seed": 0,
    "robot_radius": DEFAULT_ROBOT_RADIUS,
}
_OBSTACLE_KEYS = {"box": ("type", "center", "size"), "circle": ("type", "center", "radius")}


class ScenarioError(ValueError):
    """A scenario file or object that cannot be used; the message is one line naming scenario and field."""


def _label(name: str | None, source: str, index: int | None = None) -> str:
    where = f" ({source})" if source else ""
    if name is not None:
        return f"scenario '{name}'{where}"
    if index is not None:
        return f"scenario #{index}{where}"
    return f"scenario{where}"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


@dataclass(frozen=True)
class Scenario:
    """One validated scenario (units: m, rad, s, kg).

    Constructing one directly (as `twin.rooms` does) runs the same semantic
    checks as parsing a file. `source` says where it came from (not part of equality).
    """

    name: str
    room: tuple[float, float]
    start: tuple[float, float, float]
    goal: tuple[float, float]
    obstacles: tuple[Obstacle, ...] = ()
    speed: float = 0.5
    load_kg: float = 60.0
    goal_tolerance: float = 0.3
    time_limit: float = 120.0
    sensor_noise: float = 0.0
    seed: int = 0
    robot_radius: float = DEFAULT_ROBOT_RADIUS
    source: str = field(default="", compare=False)

    def __post_init__(self):
        lab = _label(self.name if isinstance(self.name, str) else None, self.source)

        def fail(fld: str, msg: str):
            raise ScenarioError(f"{lab}: field '{fld}' {msg}")

        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            fail("name", f"must be 1-64 characters of letters, digits, '_.+:@-', got {self.name!r}")
        for fld, n in (("room", 2), ("start", 3), ("goal", 2)):
            v = getattr(self, fld)
            if not isinstance(v, tuple | list) or len(v) != n or not all(_is_number(c) for c in v):
                fail(fld, f"must be a list of {n} numbers, got {v!r}")
            if not all(math.isfinite(c) for c in v):
                fail(fld, f"must be finite, got {list(v)!r}")
            object.__setattr__(self, fld, tuple(float(c) for c in v))
        if self.room[0] <= 0 or self.room[1] <= 0:
            fail("room", f"sizes must be positive, got {list(self.room)!r}")
        if not isinstance(self.obstacles, tuple | list) or not all(
            isinstance(o, Box | Circle) for o in self.obstacles
        ):
            fail("obstacles", "must be Box or Circle obstacles")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))

        for fld in ("speed", "load_kg", "goal_tolerance", "time_limit", "sensor_noise", "robot_radius"):
            v = getattr(self, fld)
            if not _is_number(v):
                fail(fld, f"must be a number, got {v!r}")
            if not math.isfinite(v):
                fail(fld, f"must be finite, got {v!r}")
            object.__setattr__(self, fld, float(v))
        if not 0 < self.speed <= MAX_SPEED:
            fail("speed", f"must be in (0, {MAX_SPEED}] m/s (Table I limit), got {self.speed!r}")
        if not 0 <= self.load_kg <= MAX_LOAD_KG:
            fail("load_kg", f"must be in [0, {MAX_LOAD_KG:g}] kg (Table I), got {self.load_kg!r}")
        for fld in ("goal_tolerance", "time_limit", "robot_radius"):
            if getattr(self, fld) <= 0:
                fail(fld, f"must be positive, got {getattr(self, fld)!r}")
        if self.sensor_noise < 0:
            fail("sensor_noise", f"must be >= 0 m, got {self.sensor_noise!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**63:
            fail("seed", f"must be an integer in [0, 2**63), got {self.seed!r}")

        world = self.world()
        for fld, (x, y) in (("start", self.start[:2]), ("goal", self.goal)):
            if not (0 <= x <= self.room[0] and 0 <= y <= self.room[1]):
                fail(fld, f"({x:g}, {y:g}) is outside the room [0, {self.room[0]:g}] × [0, {self.room[1]:g}]")
            c = world.clearance(x, y)
            if c <= 0:
                fail(
                    fld,
                    f"({x:g}, {y:g}): the {self.robot_radius:g} m footprint meets an obstacle or a wall "
                    f"(clearance {c:.3f} m)",
                )

    def world(self) -> World:
        """The scenario's room and obstacles as a `World` with this scenario's footprint radius."""
        return World(self.room[0], self.room[1], self.obstacles, robot_radius=self.robot_radius)


# ---------------------------------------------------------------------- parsing


def _check_keys(obj: Mapping, allowed: Iterable[str], required: Iterable[str], fail, prefix: str = ""):
    allowed = tuple(allowed)
    for k in obj:
        if k not in allowed:
            fail(f"{prefix}{k}", f"is not a known field (known: {', '.join(allowed)})")
    for k in required:
        if k not in obj:
            fail(f"{prefix}{k}", "is missing")


def _numbers(v: Any, n: int, fld: str, fail) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) != n or not all(_is_number(c) for c in v):
        fail(fld, f"must be a list of {n} numbers, got {v!r}")
    if not all(math.isfinite(c) for c in v):
        fail(fld, f"must be finite, got {v!r}")
    return tuple(float(c) for c in v)


def _parse_obstacle(o: Any, i: int, fail) -> Obstacle:
    pre = f"obstacles[{i}]"
    if not isinstance(o, Mapping):
        fail(pre, f"must be an object with a 'type', got {o!r}")
    kind = o.get("type")
    if kind not in _OBSTACLE_KEYS:
        fail(f"{pre}.type", f"must be 'box' or 'circle', got {kind!r}")
    keys = _OBSTACLE_KEYS[kind]
    _check_keys(o, keys, keys, fail, prefix=f"{pre}.")
    center = _numbers(o["center"], 2, f"{pre}.center", fail)
    if kind == "box":
        size = _numbers(o["size"], 2, f"{pre}.size", fail)
        if size[0] <= 0 or size[1] <= 0:
            fail(f"{pre}.size", f"must be positive, got {list(size)!r}")
        return Box(center, size)
    r = o["radius"]
    if not _is_number(r) or not math.isfinite(r) or r <= 0:
        fail(f"{pre}.radius", f"must be a positive finite number, got {r!r}")
    return Circle(center, float(r))


def parse_scenario(obj: Any, source: str = "", index: int | None = None) -> Scenario:
    """Validate one scenario object (a dict as decoded from JSON/TOML) and build a `Scenario`.

    `source` (a file name, "builtin", …) and `index` (position in a set) only
    label error messages. Raises `ScenarioError` with one line on any fault.
    """
    name = obj.get("name") if isinstance(obj, Mapping) else None
    lab = _label(name if isinstance(name, str) else None, source, index)

    def fail(fld: str, msg: str):
        raise ScenarioError(f"{lab}: field '{fld}' {msg}")

    if not isinstance(obj, Mapping):
        raise ScenarioError(f"{lab}: must be an object (table), got {type(obj).__name__}")
    _check_keys(obj, (*_REQUIRED, *_OPTIONAL), _REQUIRED, fail)
    if not isinstance(name, str):
        fail("name", f"must be a string, got {name!r}")
    room = _numbers(obj["room"], 2, "room", fail)
    start = _numbers(obj["start"], 3, "start", fail)
    goal = _numbers(obj["goal"], 2, "goal", fail)
    obs_raw = obj["obstacles"]
    if not isinstance(obs_raw, list | tuple):
        fail("obstacles", f"must be a list, got {type(obs_raw).__name__}")
    obstacles = tuple(_parse_obstacle(o, i, fail) for i, o in enumerate(obs_raw))
    opts = {k: obj.get(k, d) for k, d in _OPTIONAL.items()}
    # Type errors on the options are caught by Scenario itself, with the same labels.
    return Scenario(name, room, start, goal, obstacles, **opts, source=source)


def _parse_document(doc: Any, source: str) -> list[Scenario]:
    if isinstance(doc, Mapping) and "scenarios" in doc:
        extra = [k for k in doc if k != "scenarios"]
        if extra:
            raise ScenarioError(
                f"scenario set ({source}): field '{extra[0]}' is not a known field (known: scenarios)"
            )
        items = doc["scenarios"]
        if not isinstance(items, list) or not items:
            raise ScenarioError(f"scenario set ({source}): field 'scenarios' must be a non-empty list")
        return [parse_scenario(o, source, index=i) for i, o in enumerate(items)]
    return [parse_scenario(doc, source)]


def _no_duplicate_keys(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise ScenarioError(f"duplicate key '{k}'")
        out[k] = v
    return out


def _read_file(path: Path) -> list[Scenario]:
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{src}: cannot read scenario file: {e}") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            doc = json.loads(text, object_pairs_hook=_no_duplicate_keys)
        elif suffix == ".toml":
            doc = tomllib.loads(text)
        else:
            raise ScenarioError(f"{src}: unknown scenario file type '{suffix}' (use .json or .toml)")
    except json.JSONDecodeError as e:
        raise ScenarioError(f"{src}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{src}: invalid TOML: {' '.join(str(e).split())}") from None
    except ScenarioError as e:
        if str(e).startswith(src):
            raise
        raise ScenarioError(f"{src}: invalid JSON: {e}") from None
    return _parse_document(doc, src)


def load_scenarios(path: str | Path) -> list[Scenario]:
    """Load scenarios from a .json/.toml file or from every such file in a directory (sorted, not recursive).

    Names must be unique across everything loaded. Raises `ScenarioError`.
    """
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in (".json", ".toml"))
        if not files:
            raise ScenarioError(f"{p}: directory holds no .json or .toml scenario files")
    elif p.is_file():
        files = [p]
    else:
        raise ScenarioError(f"{p}: no such scenario file or directory")
    out: list[Scenario] = []
    seen: dict[str, str] = {}
    for f in files:
        for s in _read_file(f):
            if s.name in seen:
                raise ScenarioError(
                    f"{_label(s.name, s.source)}: field 'name' duplicates the scenario in {seen[s.name]}"
                )
            seen[s.name] = s.source
            out.append(s)
    return out


# ---------------------------------------------------------------------- writing


def to_dict(s: Scenario) -> dict[str, Any]:
    """A JSON-ready dict of a scenario with every key spelled out; `parse_scenario` inverts it."""
    obs = []
    for o in s.obstacles:
        if isinstance(o, Box):
            obs.append({"type": "box", "center": list(o.center), "size": list(o.size)})
        else:
            obs.append({"type": "circle", "center": list(o.center), "radius": o.radius})
    return {
        "name": s.name,
        "room": list(s.room),
        "start": list(s.start),
        "goal": list(s.goal),
        "obstacles": obs,
        **{k: getattr(s, k) for k in _OPTIONAL},
    }


def dumps(scenarios: Scenario | Iterable[Scenario], indent: int | None = 1) -> str:
    """JSON text: a single object for one `Scenario`, a ``{"scenarios": [...]}`` set for an iterable."""
    if isinstance(scenarios, Scenario):
        doc: Any = to_dict(scenarios)
    else:
        doc = {"scenarios": [to_dict(s) for s in scenarios]}
    return json.dumps(doc, indent=indent, allow_nan=False) + "\n"


def dump(scenarios: Scenario | Iterable[Scenario], path: str | Path) -> Path:
    """Write `dumps(scenarios)` to `path` (a .json file) and return the path."""
    p = Path(path)
    p.write_text(dumps(scenarios), encoding="utf-8")
    return p


# ---------------------------------------------------------------------- built-ins

# The paper's coordinates start at the origin, which puts the 0.35 m footprint
# into the walls of a room bounded by [0, w] × [0, h]; every built-in therefore
# shifts the paper's origin to (1, 1), which also leaves the start 0.65 m of
# clearance (≥ the 0.5 m the room checker demands).
_BUILTIN_DEFS: list[dict[str, Any]] = [
    # paper-sim (Section V, eq. 13: 7 heading segments starting at π/4, 0.136, …,
    # 0.823, v = 0.5 m/s). A 14 × 10 m room; the paper's start (0, 0, π/4) is at
    # (1, 1, π/4). Four obstacles alternate across the start–goal diagonal so
    # that a reactive planner turns away, back, away again: the first box sits on
    # the π/4 ray (the paper's first turn is to the right, to 0.136 rad), the
    # others force the path up and down on its way to the far corner. Gaps are
    # ≥ 2 m so a three-sonar planner can pass.
    {
        "name": "paper-sim",
        "room": [14.0, 10.0],
        "start": [1.0, 1.0, math.pi / 4],
        "goal": [12.8, 8.8],
        "obstacles": [
            {"type": "box", "center": [3.4, 4.0], "size": [1.2, 2.0]},
            {"type": "circle", "center": [6.8, 2.6], "radius": 0.8},
            {"type": "box", "center": [8.2, 6.6], "size": [1.6, 1.2]},
            {"type": "circle", "center": [11.2, 5.0], "radius": 0.7},
        ],
        "speed": 0.5,
        "time_limit": 120.0,
    },
    # paper-experiment (Section VI, eq. 28: headings π/4, 0.921, 0.701, 0.806
    # over 24 + 11 + 10 + 20 s at 0.5 m/s, ≈ 32.5 m from (0, 0) to
    # (22.6, 23.3)). A 25 × 25.5 m hall holding that path shifted by (1, 1):
    # start (1, 1, π/4), goal (23.6, 24.3) = the end of eq. 28. Two 1.2 m boxes
    # lie on the floor 0.6 m either side of the straight start–goal line
    # (heading 0.80 rad): the first, 14 m along, on its right, so the planner
    # veers left (the paper's 0.921); the second, 22 m along, on its left, so
    # it veers right (0.701) and then heads for the goal (0.806). The paper's
    # experiment ran with m = 0 and 15 kg; 15 kg is used here.
    {
        "name": "paper-experiment",
        "room": [25.0, 25.5],
        "start": [1.0, 1.0, math.pi / 4],
        "goal": [23.6, 24.3],
        "obstacles": [
            {"type": "box", "center": [11.2, 10.6], "size": [1.2, 1.2]},
            {"type": "box", "center": [15.9, 17.2], "size": [1.2, 1.2]},
        ],
        "speed": 0.5,
        "load_kg": 15.0,
        "time_limit": 120.0,
    },
    # corridor: a 14 × 3 m corridor with a chicane: one 1 × 0.8 m box standing
    # out of each long wall, 4 m apart. The free width at each box is 2.2 m, so
    # a path with 0.5 m clearance must weave: its centre stays in y ∈ [1.65, 2.15]
    # beside the first box and in y ∈ [0.85, 1.35] beside the second.
    {
        "name": "corridor",
        "room": [14.0, 3.0],
        "start": [1.0, 1.5, 0.0],
        "goal": [13.0, 1.5],
        "obstacles": [
            {"type": "box", "center": [5.0, 0.4], "size": [1.0, 0.8]},
            {"type": "box", "center": [9.0, 2.6], "size": [1.0, 0.8]},
        ],
        "speed": 0.5,
        "time_limit": 90.0,
    },
    # doorway: a 10 × 8 m room split at x = 5 by a 0.2 m thick wall with a
    # 2.0 m door (y ∈ [3.0, 5.0]); the start–goal line crosses the door at
    # y = 4.0, so passing straight leaves 0.65 m to each jamb.
    {
        "name": "doorway",
        "room": [10.0, 8.0],
        "start": [1.5, 1.5, 0.0],
        "goal": [8.5, 6.5],
        "obstacles": [
            {"type": "box", "center": [5.0, 1.5], "size": [0.2, 3.0]},
            {"type": "box", "center": [5.0, 6.5], "size": [0.2, 3.0]},
        ],
        "speed": 0.5,
        "time_limit": 90.0,
    },
    # clutter: an 8 × 6 m room (the sweep's size) with six scattered obstacles
    # (three discs, three boxes). The 0.5 m-clearance route winds: up past the
    # first disc's left side, between it and the middle disc, right of the
    # middle disc and up to the goal; the passages on it are ≈ 1.75 m wide
    # between obstacle surfaces (the footprint plus 0.5 m each side needs 1.7 m).
    {
        "name": "clutter",
        "room": [8.0, 6.0],
        "start": [1.0, 1.0, 0.0],
        "goal": [7.0, 5.0],
        "obstacles": [
            {"type": "circle", "center": [3.0, 2.2], "radius": 0.35},
            {"type": "box", "center": [5.2, 1.0], "size": [0.6, 0.6]},
            {"type": "circle", "center": [4.8, 3.9], "radius": 0.35},
            {"type": "box", "center": [1.5, 4.6], "size": [0.6, 0.6]},
            {"type": "circle", "center": [6.9, 2.2], "radius": 0.3},
            {"type": "box", "center": [3.0, 5.5], "size": [0.8, 0.4]},
        ],
        "speed": 0.5,
        "time_limit": 90.0,
    },
]

BUILTIN: dict[str, Scenario] = {d["name"]: parse_scenario(d, source="builtin") for d in _BUILTIN_DEFS}


def get_scenario(name_or_path: str | Path) -> list[Scenario]:
    """A built-in scenario by name, else the scenarios in a file or directory.

    Raises `ScenarioError` naming the known built-ins when neither matches.
    """
    key = str(name_or_path)
    if key in BUILTIN:
        return [BUILTIN[key]]
    p = Path(key)
    if p.exists():
        return load_scenarios(p)
    raise ScenarioError(
        f"unknown scenario '{key}': not a built-in ({', '.join(BUILTIN)}) and no such file or directory"
    )
