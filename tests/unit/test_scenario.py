"""Scenario files: JSON/TOML, sets, directories, every rejection, and the built-ins."""

import json
import math

import numpy as np
import pytest

from twin.rooms import find_path
from twin.scenario import (
    BUILTIN,
    Scenario,
    ScenarioError,
    dump,
    dumps,
    get_scenario,
    load_scenarios,
    parse_scenario,
    to_dict,
)
from twin.world import Box, Circle

BASE = {
    "name": "demo",
    "room": [8, 6],
    "start": [1, 1, 0.5],
    "goal": [7, 5],
    "obstacles": [
        {"type": "box", "center": [4, 3], "size": [1, 2]},
        {"type": "circle", "center": [2, 4.5], "radius": 0.5},
    ],
}

TOML_ONE = """
name = "tdemo"
room = [8.0, 6.0]
start = [1.0, 1.0, 0.0]
goal = [7.0, 5.0]
speed = 0.4
obstacles = [
  { type = "box", center = [4.0, 3.0], size = [1.0, 2.0] },
]
"""

TOML_SET = """
[[scenarios]]
name = "a"
room = [8.0, 6.0]
start = [1.0, 1.0, 0.0]
goal = [7.0, 5.0]
obstacles = []

[[scenarios]]
name = "b"
room = [8.0, 6.0]
start = [1.0, 5.0, 0.0]
goal = [7.0, 1.0]
seed = 7
[[scenarios.obstacles]]
type = "circle"
center = [4.0, 3.0]
radius = 0.8
"""


def with_(**changes):
    d = json.loads(json.dumps(BASE))
    for k, v in changes.items():
        if v is ...:
            d.pop(k)
        else:
            d[k] = v
    return d


def test_parse_defaults_and_types():
    s = parse_scenario(BASE, source="t")
    assert s.name == "demo" and s.room == (8.0, 6.0) and s.start == (1.0, 1.0, 0.5) and s.goal == (7.0, 5.0)
    assert s.obstacles == (Box((4.0, 3.0), (1.0, 2.0)), Circle((2.0, 4.5), 0.5))
    assert (s.speed, s.load_kg, s.goal_tolerance, s.time_limit, s.sensor_noise, s.seed, s.robot_radius) == (
        0.5,
        60.0,
        0.3,
        120.0,
        0.0,
        0,
        0.35,
    )
    w = s.world()
    assert (w.width, w.height, w.robot_radius, len(w.obstacles)) == (8.0, 6.0, 0.35, 2)


def test_load_json_toml_set_and_directory(tmp_path):
    (tmp_path / "one.json").write_text(json.dumps(BASE))
    (tmp_path / "two.toml").write_text(TOML_ONE)
    (tmp_path / "set.toml").write_text(TOML_SET)
    (tmp_path / "notes.txt").write_text("ignored: not a scenario suffix")
    assert [s.name for s in load_scenarios(tmp_path / "one.json")] == ["demo"]
    t = load_scenarios(tmp_path / "two.toml")[0]
    assert t.speed == 0.4 and t.obstacles == (Box((4.0, 3.0), (1.0, 2.0)),)
    a, b = load_scenarios(tmp_path / "set.toml")
    assert (a.name, a.obstacles, b.name, b.seed, b.obstacles) == ("a", (), "b", 7, (Circle((4.0, 3.0), 0.8),))
    names = [s.name for s in load_scenarios(tmp_path)]  # sorted by file name: one.json, set.toml, two.toml
    assert names == ["demo", "a", "b", "tdemo"]
    assert load_scenarios(tmp_path)[0].source.endswith("one.json")
    js = tmp_path / "jset" / "s.json"
    js.parent.mkdir()
    js.write_text(json.dumps({"scenarios": [BASE, with_(name="demo2")]}))
    assert [s.name for s in load_scenarios(js)] == ["demo", "demo2"]


def test_round_trip_and_dump(tmp_path):
    s = parse_scenario(with_(speed=0.3, seed=5, sensor_noise=0.01, robot_radius=0.3))
    assert parse_scenario(to_dict(s)) == s
    assert parse_scenario(json.loads(dumps(s))) == s
    path = dump(list(BUILTIN.values()), tmp_path / "all.json")
    assert load_scenarios(path) == list(BUILTIN.values())


REJECTIONS = [
    (with_(sped=0.5), r"scenario 'demo' \(t\): field 'sped' is not a known field"),
    (
        with_(obstacles=[{"type": "box", "center": [4, 3], "size": [1, 1], "colour": "red"}]),
        r"obstacles\[0\]\.colour",
    ),
    (with_(obstacles=[{"type": "circle", "center": [4, 3]}]), r"'obstacles\[0\]\.radius' is missing"),
    (
        with_(obstacles=[{"type": "triangle", "center": [4, 3]}]),
        r"obstacles\[0\]\.type' must be 'box' or 'circle'",
    ),
    (
        with_(obstacles=[{"type": "box", "center": [4, 3], "size": [0, 1]}]),
        r"obstacles\[0\]\.size' must be positive",
    ),
    (
        with_(obstacles=[{"type": "circle", "center": [4, 3], "radius": -1}]),
        r"obstacles\[0\]\.radius' must be a positive finite",
    ),
    (
        with_(obstacles=[{"type": "circle", "center": [4], "radius": 1}]),
        r"obstacles\[0\]\.center' must be a list of 2",
    ),
    (with_(obstacles=["box"]), r"'obstacles\[0\]' must be an object"),
    (with_(obstacles={"type": "box"}), r"'obstacles' must be a list"),
    (with_(goal=...), r"field 'goal' is missing"),
    (with_(room="8x6"), r"field 'room' must be a list of 2 numbers"),
    (with_(room=[8, 0]), r"field 'room' sizes must be positive"),
    (with_(start=[1, 1]), r"field 'start' must be a list of 3 numbers"),
    (with_(start=[True, 1, 0]), r"field 'start' must be a list of 3 numbers"),
    (with_(start=[float("nan"), 1, 0]), r"field 'start' must be finite"),
    (with_(name=3), r"field 'name' must be a string"),
    (with_(name="two words"), r"field 'name' must be 1-64 characters"),
    (with_(speed=0.7), r"field 'speed' must be in \(0, 0.6\] m/s \(Table I limit\), got 0.7"),
    (with_(speed=0), r"field 'speed' must be in \(0, 0.6\]"),
    (with_(speed="fast"), r"field 'speed' must be a number"),
    (with_(speed=True), r"field 'speed' must be a number"),
    (with_(time_limit=float("inf")), r"field 'time_limit' must be finite"),
    (with_(time_limit=0), r"field 'time_limit' must be positive"),
    (with_(goal_tolerance=-0.1), r"field 'goal_tolerance' must be positive"),
    (with_(load_kg=80), r"field 'load_kg' must be in \[0, 75\] kg"),
    (with_(sensor_noise=-0.01), r"field 'sensor_noise' must be >= 0"),
    (with_(seed=1.5), r"field 'seed' must be an integer"),
    (with_(seed=-1), r"field 'seed' must be an integer"),
    (with_(robot_radius=0), r"field 'robot_radius' must be positive"),
    (with_(start=[4, 3, 0]), r"field 'start' \(4, 3\): the 0.35 m footprint meets an obstacle"),
    (
        with_(goal=[4.5, 4.3]),
        r"field 'goal' \(4.5, 4.3\): the 0.35 m footprint meets",
    ),  # 0.3 m from the box top
    (with_(goal=[9, 5]), r"field 'goal' \(9, 5\) is outside the room"),
    (with_(start=[0.2, 3, 0]), r"field 'start' \(0.2, 3\): the 0.35 m footprint meets an obstacle or a wall"),
    (with_(goal=[7.8, 5], robot_radius=0.1, obstacles=[]), None),  # small footprint: legal
]


@pytest.mark.parametrize("obj,pattern", REJECTIONS)
def test_rejections_one_line(obj, pattern):
    if pattern is None:
        parse_scenario(obj, source="t")
        return
    with pytest.raises(ScenarioError, match=pattern) as e:
        parse_scenario(obj, source="t")
    assert "\n" not in str(e.value)
    assert isinstance(e.value, ValueError)


def test_file_level_rejections(tmp_path):
    cases = {
        "bad.json": ('{"name": "x", ', r"bad.json: invalid JSON at line 1"),
        "dup.json": ('{"name": "x", "name": "y"}', r"dup.json: invalid JSON: duplicate key 'name'"),
        "nan.json": (json.dumps(with_(speed=float("nan"))), r"field 'speed' must be finite"),
        "bad.toml": ("name = ", r"bad.toml: invalid TOML"),
        "inf.toml": (
            TOML_ONE.replace("speed = 0.4", "speed = inf"),
            r"scenario 'tdemo' .*field 'speed' must be fin",
        ),
        "extra.json": (
            json.dumps({"scenarios": [BASE], "version": 1}),
            r"scenario set .*field 'version' is not",
        ),
        "empty.json": (json.dumps({"scenarios": []}), r"field 'scenarios' must be a non-empty list"),
        "list.json": (json.dumps([BASE]), r"scenario .*must be an object"),
        "idx.json": (
            json.dumps({"scenarios": [BASE, {"room": [1, 1]}]}),
            r"scenario #1 .*field 'name' is missing",
        ),
        "twice.json": (
            json.dumps({"scenarios": [BASE, BASE]}),
            r"scenario 'demo' .*duplicates the scenario in",
        ),
        "scene.yaml": ("name: x", r"unknown scenario file type '.yaml'"),
    }
    for fname, (text, pattern) in cases.items():
        p = tmp_path / fname
        p.write_text(text)
        with pytest.raises(ScenarioError, match=pattern) as e:
            load_scenarios(p)
        assert "\n" not in str(e.value), fname
    with pytest.raises(ScenarioError, match="no such scenario file or directory"):
        load_scenarios(tmp_path / "missing.json")
    empty = tmp_path / "emptydir"
    empty.mkdir()
    with pytest.raises(ScenarioError, match="holds no .json or .toml scenario files"):
        load_scenarios(empty)


def test_get_scenario(tmp_path):
    assert get_scenario("corridor") == [BUILTIN["corridor"]]
    f = tmp_path / "s.json"
    f.write_text(json.dumps(BASE))
    assert [s.name for s in get_scenario(str(f))] == ["demo"]
    with pytest.raises(
        ScenarioError, match=r"unknown scenario 'nowhere'.*paper-sim, paper-experiment, corridor"
    ):
        get_scenario("nowhere")


def test_direct_construction_is_validated():
    with pytest.raises(ScenarioError, match=r"scenario 'x': field 'speed'"):
        Scenario("x", (8.0, 6.0), (1.0, 1.0, 0.0), (7.0, 5.0), (), speed=0.61)


def test_builtins_match_the_paper():
    assert set(BUILTIN) == {"paper-sim", "paper-experiment", "corridor", "doorway", "clutter"}
    sim = BUILTIN["paper-sim"]
    assert sim.start[2] == pytest.approx(math.pi / 4, abs=1e-12) and sim.speed == 0.5
    assert len(sim.obstacles) >= 3
    exp = BUILTIN["paper-experiment"]
    assert len(exp.obstacles) == 2 and exp.start[2] == pytest.approx(math.pi / 4, abs=1e-12)
    # eq. (28) end point, shifted by the built-ins' (1, 1) origin: ≈ 32.5 m of path at 0.5 m/s in 65 s
    th = [math.pi / 4, 0.921, 0.701, 0.806]
    dur = [24, 11, 10, 20]
    end = (
        1 + sum(0.5 * d * math.cos(t) for t, d in zip(th, dur, strict=True)),
        1 + sum(0.5 * d * math.sin(t) for t, d in zip(th, dur, strict=True)),
    )
    assert exp.goal == pytest.approx(end, abs=0.05)


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_builtins_solvable_with_half_metre_clearance(name):
    s = BUILTIN[name]
    w = s.world()
    path = find_path(w, s.start[:2], s.goal, clearance=0.5, resolution=0.05)
    assert path is not None, name
    np.testing.assert_allclose(path[0], s.start[:2], atol=1e-12)
    np.testing.assert_allclose(path[-1], s.goal, atol=1e-12)
    # The certificate holds when the polyline is sampled densely (≈ 1 cm); tolerance 1e-9 m.
    seg = np.diff(path, axis=0)
    u = np.linspace(0.0, 1.0, 6)[:, None, None]
    pts = (path[:-1][None] + u * seg[None]).reshape(-1, 2)
    assert w.clearance(pts[:, 0], pts[:, 1]).min() >= 0.5 - 1e-9
    # Not trivial: in these three the straight start-goal segment runs into an obstacle (the doorway's
    # straight line passes the door 0.65 m from each jamb; the corridor's only asks for a weave).
    line = np.linspace(s.start[:2], s.goal, 400)
    if name in ("paper-sim", "paper-experiment", "clutter"):
        assert w.clearance(line[:, 0], line[:, 1]).min() < 0
