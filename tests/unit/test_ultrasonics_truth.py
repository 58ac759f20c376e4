"""The ultrasonics' twin source casts from the true pose (`sim/truth`), never from the odometry in `state/plant`;
without a fresh truth it gives no reading (services/ultrasonics/node.py TwinRangers)."""

import subprocess
import sys

import pytest

from schemas import PlantState, SimTruth
from services.ultrasonics.node import TRUTH_MAX_AGE_S, TwinRangers
from tests.unit.fakes import FakeNode
from twin.catalog import rangers_for, resolve

MS = 1_000_000


@pytest.fixture
def rangers():
    sc = resolve("paper-sim").source
    world, arr = sc.world(), rangers_for(sc)
    node = FakeNode()
    return node, TwinRangers(node, world, arr, 0, 0.05), world, arr


def state(t_ms, X):
    return PlantState(stamp_ns=round(t_ms * MS), X=X, Xdot=(0.0, 0.0, 0.0))


def truth(t_ms, X, source="odrive"):
    return SimTruth(stamp_ns=round(t_ms * MS), X=X, Xdot=(0.0, 0.0, 0.0), source=source)


def reading(r):
    return (r.d_left, r.d_front, r.d_right)


def test_the_reading_is_cast_from_the_true_pose_not_the_odometry(rangers):
    node, src, world, arr = rangers
    true_pose, odometry = (2.0, 2.0, 0.785398), (1.0, 1.0, 0.0)  # the odometry a metre off, heading elsewhere
    node.subs["sim/truth"](truth(0, true_pose))
    node.subs["state/plant"](state(0, odometry))
    node.subs["sim/truth"](truth(48, true_pose))  # the simulated ODrive's truth: 100 Hz, its own stamps
    node.subs["state/plant"](state(50, odometry))
    got = node.pubs["sense/ranges"].sent
    want, wrong = arr.measure(world, *true_pose), arr.measure(world, *odometry)
    assert len(got) == 2 and [g.stamp_ns for g in got] == [0, 50 * MS]  # stamped as the states they answer
    assert reading(got[0]) == reading(want) != reading(wrong)


def test_the_twins_tick_waits_for_its_own_truth_whatever_the_arrival_order(rangers):
    """The twin's truth of tick t, not the newest one: the state may overtake its truth (another callback thread),
    and a sim lockstep run must cast from the same pose either way."""
    node, src, world, arr = rangers
    before, now = (2.0, 2.0, 0.0), (2.4, 2.0, 0.3)
    node.subs["sim/truth"](truth(45, before, "twin"))
    node.subs["state/plant"](state(0, before))  # tick 0: its truth never came
    node.subs["state/plant"](state(50, now))  # tick 50 overtakes its truth: pending
    assert not node.pubs["sense/ranges"].sent and src.no_truth == 1  # tick 0 counted as it was replaced
    node.subs["sim/truth"](truth(50, now, "twin"))
    got = node.pubs["sense/ranges"].sent
    assert len(got) == 1 and got[0].stamp_ns == 50 * MS and reading(got[0]) == reading(arr.measure(world, *now))
    assert reading(arr.measure(world, *before)) != reading(got[0])


def test_no_fresh_truth_no_reading(rangers):
    node, src, _, _ = rangers
    node.subs["sim/truth"](truth(0, (2.0, 2.0, 0.0)))
    node.subs["state/plant"](state(50 + TRUTH_MAX_AGE_S * 1e3, (2.0, 2.0, 0.0)))  # the newest truth too old
    node.subs["state/plant"](state(200, (2.0, 2.0, 0.0)))
    assert not node.pubs["sense/ranges"].sent
    assert src.no_truth == 1 and node.extra["no_truth"] == 1.0 and "no sim/truth" in node.events[0]
    node.subs["sim/truth"](truth(205, (2.0, 2.0, 0.0)))  # a truth within the limit answers the pending tick
    assert [r.stamp_ns for r in node.pubs["sense/ranges"].sent] == [200 * MS]


@pytest.mark.parametrize(("argv", "needle"), [
    (["--source", "serial", "--port", "/dev/null", "--clock", "sim"], "cannot serve a --clock sim run"),
    (["--source", "twin", "--port", "/dev/ttyUSB0"], "--port is for --source serial"),
])
def test_combinations_that_cannot_work_are_refused_with_one_line(argv, needle):
    r = subprocess.run([sys.executable, "-m", "services.ultrasonics.node", *argv], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr

