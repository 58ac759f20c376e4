"""The sim lockstep wait, the tick-grid rule and the nesting of the lockstep bounds
(services/runtime/lockstep.py, services/common/ticks.py).

The waits run on real threads; a second thread delivers the sample only once the waiter is inside
its wait (it needs the condition, which the waiter holds until then), and every wait is bounded, so
no test sleeps to synchronise.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
import threading
import time
import tomllib
from fractions import Fraction
from pathlib import Path

import pytest

from services.common.ticks import TickGrid
from services.common.timeouts import NESTING, WAITS, default_timeout, nesting_violations
from services.runtime.config import DEPLOY_DIR
from services.runtime.lockstep import LockstepWait

MS = 1_000_000
BOUND_S = 10.0  # generous wall bound on anything that should be prompt (a loaded machine)


class FakeNode:
    def __init__(self):
        self.events: list[tuple[str, int]] = []
        self.stale_events = 0
        self.statuses = 0
        self.on_status = None

    def event(self, text, level=30):
        self.events.append((text, level))

    def publish_status(self):
        self.statuses += 1
        if self.on_status is not None:
            self.on_status()


class Source:
    """A sample source behind a condition, as a node's callbacks keep it."""

    def __init__(self):
        self.cond = threading.Condition()
        self.newest = -1

    def ready_for(self, t):
        return lambda: self.newest >= t

    def deliver(self, t):
        with self.cond:
            self.newest = max(self.newest, t)
            self.cond.notify_all()


def waiter(node, src, timeout_s=BOUND_S, **kw):
    return LockstepWait(node, src.cond, timeout_s, sample="sample for", source="the source", resumed="samples", **kw)


def in_wait(src, action):
    """Run action on a thread once the caller's wait has released the condition."""
    def go():
        with src.cond:  # only once the waiter is inside its wait
            pass
        action()
    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th


def wait_with(w, src, t, action=None, **kw):
    """w.wait for the sample stamped t, the condition held, action run on a thread once it waits."""
    with src.cond:
        th = in_wait(src, action) if action is not None else None
        t_start = time.monotonic()
        ok = w.wait(src.ready_for(t), t, **kw)
        elapsed = time.monotonic() - t_start
    if th is not None:
        th.join(BOUND_S)
        assert not th.is_alive()
    return ok, elapsed


# -- the wait ---------------------------------------------------------------------------------

def test_the_wait_returns_on_the_sample():
    node, src = FakeNode(), Source()
    w = waiter(node, src)
    ok, elapsed = wait_with(w, src, 5 * MS, lambda: src.deliver(5 * MS))
    assert ok and elapsed < BOUND_S
    assert not w.lost and w.timeouts == 0 and node.stale_events == 0 and node.events == []
    ok, _ = wait_with(w, src, 5 * MS)  # already there: no wait at all
    assert ok


def test_a_wait_that_runs_out_marks_the_source_lost_once_then_it_resumes():
    node, src = FakeNode(), Source()
    w = waiter(node, src, timeout_s=0.05)
    ok, elapsed = wait_with(w, src, 10 * MS)
    assert not ok and 0.05 <= elapsed < BOUND_S
    assert w.lost and w.timeouts == 1 and node.stale_events == 1
    assert node.events == [("no sample for t=0.010 s within 0.05 s (wall): the source lost", 30)]
    # Lost: later waits only look (lost_wait_s = 0) and count nothing more.
    for t in (15 * MS, 20 * MS):
        ok, _ = wait_with(w, src, t)
        assert not ok
    assert w.timeouts == 1 and node.stale_events == 1 and len(node.events) == 1
    # The sample is there again: resumed, logged once, and the next wait is a full one.
    src.deliver(25 * MS)
    ok, _ = wait_with(w, src, 25 * MS)
    assert ok and not w.lost and node.events[-1] == ("samples resumed at t=0.025 s", 30)
    ok, _ = wait_with(w, src, 30 * MS, lambda: src.deliver(30 * MS))
    assert ok and len(node.events) == 2 and w.timeouts == 1


def test_the_loss_of_the_liveliness_token_ends_the_wait_at_once():
    node, src = FakeNode(), Source()
    alive = {"v": True}

    def vanish():
        with src.cond:
            alive["v"] = False
            src.cond.notify_all()

    w = waiter(node, src, timeout_s=60.0, alive=lambda: alive["v"], not_alive="commander not alive")
    ok, elapsed = wait_with(w, src, 40 * MS, vanish)
    assert not ok and elapsed < BOUND_S < 60.0
    assert w.lost and w.timeouts == 0 and node.stale_events == 1
    assert node.events == [("the source lost at t=0.040 s (commander not alive)", 30)]
    ok, _ = wait_with(w, src, 45 * MS)  # still gone: no second count
    assert not ok and node.stale_events == 1


def test_a_heartbeat_while_waiting_and_stop_ends_the_wait_uncounted():
    node, src = FakeNode(), Source()
    beat = threading.Event()
    node.on_status = beat.set
    w = waiter(node, src, heartbeat_s=0.01)

    def deliver_after_a_beat():
        assert beat.wait(BOUND_S)
        src.deliver(50 * MS)

    ok, _ = wait_with(w, src, 50 * MS, deliver_after_a_beat)
    assert ok and node.statuses >= 1 and not w.lost

    stop = threading.Event()

    def stop_it():
        with src.cond:
            stop.set()
            src.cond.notify_all()

    ok, elapsed = wait_with(w, src, 55 * MS, stop_it, stop=stop)
    assert not ok and elapsed < BOUND_S and not w.lost and node.stale_events == 0 and w.timeouts == 0


def test_a_lost_source_that_shows_progress_gets_full_waits_again():
    """The estimator's camera: while lost each wait is brief; any newer outcome resumes it."""
    node, src = FakeNode(), Source()
    w = waiter(node, src, timeout_s=0.05, lost_wait_s=0.01, progress=lambda: src.newest, resumed_level=20)
    ok, _ = wait_with(w, src, 60 * MS)
    assert not ok and w.lost
    ok, elapsed = wait_with(w, src, 65 * MS)  # lost: a brief wait, not counted
    assert not ok and 0.01 <= elapsed < BOUND_S and w.timeouts == 1
    src.deliver(62 * MS)  # an answer to an older frame: the source is alive, behind
    ok, _ = wait_with(w, src, 70 * MS, lambda: src.deliver(70 * MS), now_ns=75 * MS)
    assert ok and not w.lost and w.timeouts == 1
    assert node.events[-1] == ("samples resumed at t=0.075 s", 20)
    assert sum("resumed" in e for e, _ in node.events) == 1


def test_the_timeout_must_be_positive():
    with pytest.raises(ValueError, match="> 0 s"):
        waiter(FakeNode(), Source(), timeout_s=0.0)


# -- the tick grid ------------------------------------------------------------------------------

def old_frame_grid(fps, stamps):
    """The camera's rule as it was written (twin.camera.FrameGrid)."""
    t0, k, last, out = None, 0, None, []
    for t in stamps:
        if t0 is None:
            t0 = t
        if (last is not None and t <= last) or t < t0 + round(k * 1e9 / fps):
            continue
        last = t
        while t0 + round(k * 1e9 / fps) <= t:
            k += 1
        out.append(t)
    return out


def old_modulo_rule(period_s, stamps):
    """The planner's and the ultrasonics' rule as it was written."""
    period_ns, t0, last, out = round(period_s * 1e9), None, None, []
    for t in stamps:
        if t0 is None:
            t0 = t
        if (t - t0) % period_ns or t == last:
            continue
        last = t
        out.append(t)
    return out


def old_reference_rule(period_s, t0, stamps):
    """The reference source's rule as it was written: (stamp, promised next) per sample."""
    period_ns, nxt, out = int(round(period_s * 1e9)), None, []
    for t in stamps:
        if nxt is None or t >= nxt:
            nxt = t0 + ((t - t0) // period_ns + 1) * period_ns
            out.append((t, nxt))
    return out


def taken(grid, stamps):
    return [t for t in stamps if grid.offer(t)]


@pytest.mark.parametrize("fps", [30.0, 15.0, 60.0, 25.0, 29.97, 24.0, 7.5, 12.5, 200.0, 33.0])
def test_frame_grids_pick_the_same_ticks_as_the_camera_did(fps):
    t0 = 1_700_000_000 * 10**9 + 123
    on_grid = [t0 + k * 5 * MS for k in range(20_000)]  # 100 s of 200 Hz states, re-sends included
    on_grid = on_grid[:50] + on_grid[49:51] + on_grid[50:]
    wall = [t0 + k * 5 * MS + (k * 7919) % (3 * MS) for k in range(5_000)]  # jittered stamps
    for stamps in (on_grid, wall):
        assert taken(TickGrid.per_second(fps), stamps) == old_frame_grid(fps, stamps)


@pytest.mark.parametrize("period_s", [0.05, 0.1, 0.025, 0.005])
def test_period_grids_pick_the_same_ticks_as_the_planner_and_ultrasonics_did(period_s):
    stamps = [k * 5 * MS for k in range(20_000)]
    stamps = stamps[:21] + [stamps[20]] + stamps[21:]  # a re-sent state on the grid
    assert taken(TickGrid.every(period_s), stamps) == old_modulo_rule(period_s, stamps)


def test_the_reference_grid_promises_what_the_reference_source_did():
    t0 = 1_700_000_000 * 10**9 + 123
    stamps = [t0 + k * 5 * MS for k in range(4_000)] + [t0 + 20_070 * MS, t0 + 20_071 * MS, t0 + 65_000 * MS]
    g = TickGrid(round(0.05 * 1e9), t0)
    got = [(t, g.next_ns) for t in stamps if g.offer(t)]
    assert got == old_reference_rule(0.05, t0, stamps)


def test_the_grid_takes_no_repeated_or_older_stamp_and_peeking_changes_nothing():
    g = TickGrid.per_second(30.0)
    assert g.takes(0) and g.t0 is None  # peeking does not fix t0
    assert g.offer(0) and g.next_ns == 33_333_333
    assert not g.takes(0) and not g.offer(0) and not g.offer(-5)
    assert not g.offer(30 * MS) and g.takes(35 * MS) and g.k == 1
    assert g.offer(35 * MS) and not g.offer(35 * MS) and g.next_ns == 66_666_667
    assert g.offer(10**9) and g.next_ns == 1_033_333_333  # a jump: the grid moves past it
    assert TickGrid(Fraction(10**9, 3)).period_ns == Fraction(10**9, 3)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_the_grid_needs_a_positive_finite_rate(bad):
    with pytest.raises(ValueError):
        TickGrid.per_second(bad)
    with pytest.raises(ValueError):
        TickGrid.every(bad)


# -- the nesting ---------------------------------------------------------------------------------

def test_the_lockstep_bounds_nest():
    assert nesting_violations({}) == [], nesting_violations({})
    assert [w.timeout_s for w in WAITS.values()] == sorted(w.timeout_s for w in WAITS.values())
    for inner, outer, why in NESTING:
        assert outer in WAITS and all(s in WAITS for s in inner) and why


@pytest.mark.parametrize("bad", [{"estimator": 1.0}, {"monitor": 2.0}, {"planner": 2.5}, {"twin": 2.5},
                                 {"controller": 0.9}])
def test_a_bound_that_breaks_the_nesting_is_found(bad):
    assert nesting_violations(bad)


def test_the_parameter_files_keep_the_nesting():
    """A parameter file may set a service's bound; the set it gives must nest too."""
    values, seen = {}, []
    for path in sorted((DEPLOY_DIR / "params").glob("*.toml")):
        data = tomllib.loads(path.read_text())
        w = WAITS.get(path.stem)
        if w is not None and w.param is not None and w.param in data:
            values[w.service] = float(data[w.param])
        seen.append(path.stem)
    assert {"twin", "monitor"} <= set(seen)
    assert nesting_violations(values) == [], f"deploy/params: {nesting_violations(values)}"


def test_every_default_reads_the_table():
    from services.estimator.node import NodeParams
    from services.monitor.core import MonitorParams
    from twin.plant import TwinParams

    assert TwinParams().lockstep_timeout_s == WAITS["twin"].timeout_s
    assert MonitorParams().state_wall_timeout_s == WAITS["monitor"].timeout_s
    assert NodeParams().lockstep_timeout_s == WAITS["estimator"].timeout_s
    assert default_timeout("controller") == WAITS["controller"].timeout_s


@pytest.mark.parametrize("service", ["controller", "planner", "estimator"])
def test_the_command_line_defaults_read_the_table(service):
    import importlib

    main = importlib.import_module(f"services.{service}.node").main
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(out.getvalue().split())
    m = re.search(r"--lockstep-timeout LOCKSTEP_TIMEOUT .*?default (\d+(?:\.\d+)?)", text)
    assert m and float(m.group(1)) == WAITS[service].timeout_s


def test_the_table_and_the_grid_pull_no_zenoh():
    """Cores (twin.plant, the monitor core, the reference core) read them: they must stay light."""
    code = ("import sys, services.runtime.lockstep, services.common.ticks, twin.plant, services.monitor.core, "
            "services.reference.core; print(sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'cv2')))")
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(root), os.environ.get("PYTHONPATH"))))}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True, cwd=root,
                         env=env)
    assert out.stdout.strip() == "[]"
