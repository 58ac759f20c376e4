"""Every failing case a campaign found, replayed: `tests/regression/campaign.json`.

`cushion campaign ... --save-failures tests/regression/campaign.json` adds each failing case (its
seed, index and parameters, its world scenario spelled out, the figures found) with status "open".
Triage sets the status: "fixed" (the replay must pass), or "xfail" with the reason when the fix is
out of reach for now (strict: when it starts passing the test fails, so the entry is promoted to
"fixed"). An "open" entry must pass like a fixed one, so a new failure fails the suite until triaged.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.sim import campaign as cp
from twin.scenario import parse_scenario

FILE = Path(__file__).resolve().parents[1] / "regression" / "campaign.json"
ENTRIES = json.loads(FILE.read_text(encoding="utf-8"))["cases"]
STATUSES = ("open", "fixed", "xfail")


def _params():
    for e in ENTRIES:
        c = e["case"]
        marks = [pytest.mark.xfail(strict=True, reason=e["reason"])] if e["status"] == "xfail" else []
        yield pytest.param(e, id=f"seed{c['seed']}-case{c['index']}-{c['planner']}-{c['gains']}", marks=marks)


def test_the_regression_file_is_well_formed():
    for e in ENTRIES:
        assert e["status"] in STATUSES, e["status"]
        assert e["status"] != "xfail" or e["reason"], "an xfail entry says why"
        case = cp.Case.from_dict(e["case"])
        assert (e["scenario"] is not None) == (case.kind == "world")
        assert e["command"] == case.command()


@pytest.mark.parametrize("entry", list(_params()))
def test_campaign_failure_replays_clean(entry):
    case = cp.Case.from_dict(entry["case"])
    scenario = parse_scenario(entry["scenario"], source=str(FILE)) if entry["scenario"] else None
    out = cp.run_case(case, cp.gain_table([case.gains]), scenario=scenario)
    assert cp.failure_kinds(case, out) == [], {k: out.get(k) for k in (
        "error", "theta_dot_violations", "max_abs_theta_dot", "collisions", "min_clearance_m")}
