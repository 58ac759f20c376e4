"""`cushion sweep` (services/sim/sweep.py): JSON shape, totals, --jobs 1 vs 2, bad inputs.

Runs two generated rooms with a 15 s time limit so the module takes a few seconds.
"""

from __future__ import annotations

import json
import os

import pytest

from services.runtime.errors import ConfigError
from services.sim.sweep import main

SMALL = ["--generate", "2", "--seed", "3", "--time-limit", "15", "--planner", "both", "--json"]
METRICS = ("reached_goal", "time_s", "path_length_m", "collisions", "collision_ticks", "min_clearance_m",
           "max_abs_theta_d_dot", "max_abs_theta_dot", "theta_dot_violations")


def _run(capsys, argv) -> tuple[int, dict]:
    code = main(argv)
    out = capsys.readouterr().out
    return code, json.loads(out)


def _strip_wall(doc: dict) -> dict:
    doc = json.loads(json.dumps(doc))
    doc.pop("wall_time_s")
    doc.pop("jobs")
    for s in doc["scenarios"]:
        for p in doc["planners"]:
            s[p].pop("wall_s")
    for t in doc["totals"].values():
        t.pop("wall_s")
    return doc


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "serial.json"
    code = main([*SMALL, "--jobs", "1", "--out", str(out)])
    return code, json.loads(out.read_text())


def test_json_shape_and_totals(serial):
    code, doc = serial
    assert code == 0
    assert doc["planners"] == ["fuzzy", "apf"]
    assert [s["name"] for s in doc["scenarios"]] == ["room-3-0000", "room-3-0001"]
    for s in doc["scenarios"]:
        for p in ("fuzzy", "apf"):
            assert set(METRICS) <= set(s[p]), p
            assert s[p]["time_s"] <= 15.0
    for p in ("fuzzy", "apf"):
        t = doc["totals"][p]
        rows = [s[p] for s in doc["scenarios"]]
        assert t["scenarios"] == 2 and t["crashed"] == 0
        assert t["reached"] == sum(m["reached_goal"] for m in rows)
        assert t["collisions"] == sum(m["collisions"] for m in rows)
        assert t["collided"] == sum(m["collisions"] > 0 for m in rows)
        assert t["theta_dot_violations"] == sum(m["theta_dot_violations"] for m in rows)
        assert t["violated"] == sum(m["theta_dot_violations"] > 0 for m in rows)
        assert t["min_clearance_m"] == min(m["min_clearance_m"] for m in rows)
        assert t["max_abs_theta_dot"] == max(m["max_abs_theta_dot"] for m in rows)
        assert t["max_abs_theta_d_dot"] == max(m["max_abs_theta_d_dot"] for m in rows)


def test_two_jobs_give_the_same_results(serial, capsys):
    code, doc = _run(capsys, [*SMALL, "--jobs", "2"])
    assert code == 0 and doc["jobs"] == 2
    assert _strip_wall(doc) == _strip_wall(serial[1])


def test_table_output_and_builtin_name(capsys):
    code = main(["--scenarios", "doorway", "--planner", "fuzzy", "--time-limit", "5", "--jobs", "1"])
    out = capsys.readouterr().out
    assert code == 0
    assert "doorway" in out and "totals" in out and "fuzzy" in out and "apf" not in out


def test_progress_bar_only_when_asked(capsys):
    main(["--scenarios", "doorway", "--time-limit", "1", "--jobs", "1", "--json"])
    assert "[" not in capsys.readouterr().err
    main(["--scenarios", "doorway", "--time-limit", "1", "--jobs", "1", "--json", "--progress"])
    assert "1/1" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, match",
    [
        ([], "no scenarios"),
        (["--scenarios", "no/such/file.json"], "no such file"),
        (["--scenarios", "nonsense-name"], "unknown scenario"),
        (["--generate", "0"], "N >= 1"),
        (["--generate", "1", "--jobs", "0"], "--jobs"),
        (["--generate", "1", "--planner", "astar"], "invalid choice"),
        (["--generate", "1", "--planner-period", "0.13"], "planner period"),
        (["--generate", "1", "--gains", "nope"], "gain preset"),
    ],
)
def test_bad_arguments_raise_config_error(argv, match):
    with pytest.raises(ConfigError, match=match):
        main(argv)


def test_bad_scenario_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x", "room": [8, 6], "start": [1, 1, 0], "goal": [7, 5], "obstacles": [], "spd": 1}')
    with pytest.raises(ConfigError) as exc:
        main(["--scenarios", str(bad)])
    assert "spd" in str(exc.value) and "\n" not in str(exc.value)


def test_a_crashed_simulation_is_reported_and_exits_1(monkeypatch, capsys):
    import services.sim.worldsim

    real = services.sim.worldsim.simulate_world

    def boom(scenario, planner, **kw):
        if planner == "apf":
            raise RuntimeError("planner exploded")
        return real(scenario, planner, **kw)

    monkeypatch.setattr(services.sim.worldsim, "simulate_world", boom)
    code = main(["--scenarios", "doorway", "--planner", "both", "--time-limit", "1", "--jobs", "1", "--json"])
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert code == 1
    assert "planner exploded" in doc["scenarios"][0]["apf"]["error"]
    assert doc["totals"]["apf"]["crashed"] == 1 and doc["totals"]["fuzzy"]["crashed"] == 0
    assert "error: doorway (apf)" in cap.err


def _die(index, scenario, planner, options):
    os._exit(3)  # a worker killed mid-run


def test_a_dead_worker_is_a_crash_not_a_traceback(monkeypatch, capsys):
    import services.sim.sweep

    monkeypatch.setattr(services.sim.sweep, "run_one", _die)
    code = main(["--scenarios", "doorway", "corridor", "--time-limit", "1", "--jobs", "2", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 1
    assert doc["totals"]["fuzzy"]["crashed"] == 2
    assert all("worker failed" in s["fuzzy"]["error"] for s in doc["scenarios"])
