"""`cushion campaign` (services/sim/campaign.py): cases are pure functions of (seed, index), a small
seeded campaign has 0 violations and 0 collisions under gains that claim |θ̇| ≤ a, failures are
listed with the command that replays them (exit 1), bad arguments are one line and exit 2.

The 40-run campaign (seed 11, world runs capped at 30 s of sim time) covers every planner / path ×
gain set group at least twice; it takes about 25 s of CPU, run on two workers.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.runtime.errors import ConfigError
from services.sim import campaign as cp

SMALL = ["--runs", "40", "--seed", "11", "--time-limit", "30", "--json", "--no-progress"]


@pytest.fixture(scope="module")
def small():
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cp.main([*SMALL, "--jobs", "2"])
    return code, json.loads(buf.getvalue())


def test_a_case_is_a_function_of_seed_and_index_only():
    a = [cp.draw_case(5, i) for i in range(36)]
    assert a == [cp.draw_case(5, i) for i in range(36)]
    assert a != [cp.draw_case(6, i) for i in range(36)]
    assert cp.Case.from_dict(json.loads(json.dumps(a[7].to_dict()))) == a[7]
    # Every planner / path × gain set group once per 18 cases; world runs two thirds.
    assert sorted({c.group for c in a[:18]}) == sorted(f"{p}/{g}" for p in (*cp.PLANNERS, *cp.PATHS)
                                                       for g in cp.GAIN_SETS)
    assert sum(c.kind == "world" for c in a) == 24
    for c in (cp.draw_case(0, i) for i in range(600)):
        assert 0.0 <= c.load_kg <= 75.0
        if c.kind == "world":
            assert 0.3 <= c.speed <= 0.6 and 0.0 <= c.sensor_noise <= cp.MAX_NOISE_M
            assert c.planner in cp.PLANNERS and c.room_seed is not None
        else:
            assert c.planner in cp.PATHS and c.room_seed is None
    with pytest.raises(ValueError, match="unknown case field"):
        cp.Case.from_dict({**a[0].to_dict(), "bogus": 1})


def test_small_campaign_has_no_violation_and_no_collision(small):
    code, doc = small
    t = doc["totals"]
    assert code == 0, doc["failures"]
    assert t["runs"] == 40 and t["crashed"] == 0
    assert t["claimed_violations"] == 0 and t["claimed_violated_runs"] == 0
    assert t["collisions"] == 0 and t["collided_runs"] == 0
    assert t["failures"] == 0 and doc["failures"] == []
    assert len(doc["groups"]) == 12 and all(g["runs"] >= 2 for g in doc["groups"].values())
    assert t["reached"] >= 30  # most runs reach; a capped 30 s run may time out
    for name, g in doc["groups"].items():
        if g["claims_safe"]:
            assert g["max_abs_theta_dot"] <= doc["a"], name
        if name.split("/")[0] in cp.PLANNERS:
            assert g["min_clearance_m"] > 0, name
            assert g["max_abs_theta_d_dot"] <= doc["a"], name  # the planner's a_plan < a
        else:
            assert g["min_clearance_m"] is None


def test_the_campaign_sees_violations_where_gains_claim_none(small):
    """paper-unconstrained exceeds a on the eq13-step heading step at every load (tests/unit/test_batch.py):
    the campaign must see it, list it as expected, and not fail on it."""
    _, doc = small
    g = doc["groups"]["eq13-step/paper-unconstrained"]
    assert not g["claims_safe"]
    assert g["violated_runs"] == g["runs"] >= 2 and g["max_abs_theta_dot"] > doc["a"]
    assert doc["totals"]["expected_violated_runs"] == g["violated_runs"] == len(doc["expected"])
    assert all(e["case"]["planner"] == "eq13-step" for e in doc["expected"])


def test_a_failure_exits_1_and_is_listed_with_its_replay(small, capsys, monkeypatch):
    """Counting paper-unconstrained as claimed makes its eq13-step cases failures; --case replays one
    case of the 40-run campaign alone, serially, with the same outcome."""
    _, doc = small
    case = doc["expected"][0]["case"]
    monkeypatch.setattr(cp, "UNCLAIMED", frozenset())
    code = cp.main(["--seed", "11", "--case", str(case["index"]), "--time-limit", "30", "--json", "--jobs", "1"])
    one = json.loads(capsys.readouterr().out)
    assert code == 1
    (f,) = one["failures"]
    assert f["case"] == case and f["why"] == ["theta_dot"]
    assert f["command"] == f"cushion campaign --seed 11 --case {case['index']} --time-limit 30"
    assert f["theta_dot_violations"] == doc["expected"][0]["theta_dot_violations"]
    assert f["max_abs_theta_dot"] == doc["expected"][0]["max_abs_theta_dot"]


def test_a_world_case_replays_identically(small):
    _, doc = small
    case = cp.draw_case(11, 1, 30.0)  # an apf world run
    assert case.kind == "world"
    gains = cp.gain_table([case.gains])
    a, b = cp.run_case(case, gains), cp.run_case(case, gains, scenario=cp.scenario_for(case))
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b and "error" not in a


def test_the_table_lists_groups_and_failures(small):
    _, doc = small
    text = cp.table(doc)
    assert "eq13-step/paper-unconstrained *" in text and "no failures" in text
    bad = {**doc, "failures": [{"case": cp.draw_case(11, 5).to_dict(), "why": ["collision"],
                                "command": cp.draw_case(11, 5).command()}]}
    assert "#5 collision" in cp.table(bad) and "cushion campaign --seed 11 --case 5" in cp.table(bad)


@pytest.mark.parametrize("argv, match", [
    (["--runs", "0"], "--runs"),
    (["--jobs", "0"], "--jobs"),
    (["--seed", "-1"], "--seed"),
    (["--time-limit", "nan"], "--time-limit"),
    (["--time-limit", "-5"], "--time-limit"),
    (["--case", "-1"], "--case"),
    (["--out", "/nonexistent-dir/x.json"], "no such directory"),
    (["--bogus"], "unrecognized"),
    (["--runs", "ten"], "invalid int"),
])
def test_bad_arguments_are_config_errors(argv, match):
    with pytest.raises(ConfigError, match=match):
        cp.main(argv)


def test_bad_arguments_exit_2_with_one_line():
    r = subprocess.run([sys.executable, "-m", "services.cli", "campaign", "--runs", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--runs" in r.stderr
