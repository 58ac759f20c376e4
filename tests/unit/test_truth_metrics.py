"""Collisions and clearance come from `sim/truth`, not from the plant's states (services/sim/metrics.py
metrics_from, services/run/summary.py collisions_line)."""

from schemas import PlantState, Reference, SimTruth
from services.common.limits import A_SAFE
from services.run.summary import collisions_line
from services.sim.metrics import metrics_from
from twin.catalog import resolve

MS = 1_000_000
GOAL = resolve("paper-sim").source  # goal (12.8, 8.8), tolerance 0.3 m


def run(truths, old_fields: bool = False):
    """Ten states, the last two at the goal at rest after the planner said "arrived" (arrival at 40 ms); truths
    every 5 ms up to 60 ms, one in collision at 20 ms and one at 60 ms (after the arrival: not counted)."""
    states = {}
    for k in range(10):
        at = k >= 8
        X = (12.8, 8.8, 0.0) if at else (1.0 + k, 1.0, 0.0)
        kw = {"clearance": -0.01 if k == 4 else 0.3, "collision": k == 4} if old_fields else {}
        states[k * 5 * MS] = PlantState(stamp_ns=k * 5 * MS, X=X, Xdot=(0.0, 0.0, 0.0), **kw)
    refs = {0: Reference(stamp_ns=0, Xd=(12.8, 8.8, 0.0), Xd_dot=(0.0, 0.0, 0.0), Xd_ddot=(0.0, 0.0, 0.0),
                         mode="arrived")}
    return metrics_from(states, refs, A_SAFE, GOAL, truths)[1]


def truth(t_ms, clearance):
    return SimTruth(stamp_ns=t_ms * MS, X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0), clearance=clearance,
                    collision=clearance <= 0)


def test_collisions_and_clearance_are_the_truths_up_to_the_arrival():
    truths = {t * MS: truth(t, -0.02 if t in (20, 60) else 0.4) for t in range(0, 65, 5)}
    nav = run(truths)
    assert nav["arrival_t_s"] == 0.04 and nav["collisions_observed"]
    assert nav["collisions"] == 1 and nav["collision_ticks"] == 1 and nav["min_clearance_m"] == -0.02
    assert not nav["reached_goal"]  # arrived, but through an obstacle


def test_without_truth_collisions_are_not_observed():
    nav = run({})
    assert nav["arrived"] and not nav["collisions_observed"] and nav["min_clearance_m"] is None
    line = collisions_line({"safety": {"collisions": {"truth_samples": 0, "monitor": "unobserved"}}})
    assert "NOT OBSERVED" in line
    assert "LOST" in collisions_line({"safety": {"collisions": {"truth_samples": 9, "monitor": "lost"}}})
    assert "observed on sim/truth (9 samples" in collisions_line(
        {"safety": {"collisions": {"truth_samples": 9, "monitor": "observed"}}})


def test_a_recording_from_before_the_split_reads_the_deprecated_state_fields():
    nav = run(None, old_fields=True)
    assert nav["collisions_observed"] and nav["collisions"] == 1 and nav["min_clearance_m"] == -0.01
