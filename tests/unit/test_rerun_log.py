"""rerun mapping: entity paths mirror the keys, the geometry is right, a short run makes a valid .rrd."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from schemas import EStop, PlantState, Ranges, Reference, SafetyStatus, codec
from services.common.limits import A_SAFE
from services.recorder.rerun_log import (
    FOOTPRINT_RADIUS,
    ROW_TYPES,
    RUN_TIMELINE,
    WALL_TIMELINE,
    LogCall,
    PointRow,
    PoseRow,
    RerunLogger,
    RerunMapper,
    ScalarRow,
    blueprint,
)
from tests.unit.test_mcap_writer import one_of_each

RERUN = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")


def state(i: int, wdot: float = 0.0, **kw) -> PlantState:
    return PlantState(stamp_ns=i * 5_000_000, X=(0.01 * i, 0.0, 0.0), Xdot=(2.0, 0.0, wdot), **kw)


def paths(items) -> set[str]:
    return {it.path for it in items}


def test_every_message_type_maps_under_its_key():
    m = RerunMapper("r1")
    for i in range(3):
        for rel, msg in one_of_each(i).items():
            _, items = m.map(f"cushion/r1/{rel}", codec.validate(msg))
            for it in items:
                assert isinstance(it, (LogCall, *ROW_TYPES))
                assert it.path.startswith(f"/cushion/r1/{rel}"), (rel, it.path)


def test_state_gives_theta_dot_band_errors_and_decimated_pose():
    m = RerunMapper("r1", map_period_s=0.025, path_period_s=0.1)
    when, items = m.map("cushion/r1/state/plant", state(0, wdot=0.2))
    rows = {it.path: it.values for it in items if isinstance(it, ScalarRow)}
    assert rows["/cushion/r1/state/plant/theta_dot"] == (0.2, A_SAFE, -A_SAFE)
    assert "/cushion/r1/state/plant/error" not in rows  # no reference yet
    assert when.run_ns == 0 and when.wall_ns is None
    # a reference moving at 1 m/s in x, 0.1 s old: X_d is extrapolated to the state's stamp
    m.map("cushion/r1/plan/reference", Reference(stamp_ns=100_000_000, Xd=(0.1, 0.5, 0.1), Xd_dot=(1.0, 0.0, 0.0),
                                                 Xd_ddot=(0.0, 0.0, 0.0)))
    _, items = m.map("cushion/r1/state/plant", PlantState(stamp_ns=200_000_000, X=(0.25, 0.4, -3.1),
                                                          Xdot=(1.0, 0.0, 0.0)))
    err = next(it.values for it in items if isinstance(it, ScalarRow) and it.path.endswith("/error"))
    np.testing.assert_allclose(err, (0.25 - 0.2, 0.4 - 0.5, -3.1 - 0.1 + 2 * math.pi), atol=1e-12)  # θ wrapped
    m = RerunMapper("r1", map_period_s=0.025, path_period_s=0.1)
    poses = paths_ = 0
    for i in range(200):  # 1 s at 200 Hz
        _, items = m.map("cushion/r1/state/plant", state(i))
        poses += sum(it.path == "/cushion/r1/state/plant/pose" for it in items)
        paths_ += sum(it.path.startswith("/cushion/r1/state/plant/path/") for it in items)
    assert (poses, paths_) == (40, 10)  # every 5th state, every 20th state
    _, items = RerunMapper("r1").map("cushion/r1/state/plant", state(3))  # the first state: a pose row (batched)
    assert [it.values for it in items if isinstance(it, PoseRow)] == [state(3).X]
    _, items = m.map("cushion/r1/plan/reference", Reference(stamp_ns=0, Xd=(0.1, 0.5, 0.1), Xd_dot=(1.0, 0.0, 0.0),
                                                            Xd_ddot=(0.0, 0.0, 0.0)))
    assert [it.values for it in items if isinstance(it, PointRow)] == [(0.1, 0.5)]  # batched, not a Points2D each


def test_path_segments_stay_bounded_and_join():
    m = RerunMapper("r1", path_period_s=0.005, segment_points=50)
    strips = []
    for i in range(500):
        _, items = m.map("cushion/r1/state/plant", state(i))
        strips += [it for it in items if isinstance(it, LogCall) and "/path/" in it.path]
    last = {}
    for c in strips:  # the last version of each segment
        last[c.path] = c.archetypes[0].strips.as_arrow_array().to_pylist()[0]
    assert len(last) == 11 and max(len(p) for p in last.values()) == 50
    segs = [last[f"/cushion/r1/state/plant/path/{k}"] for k in range(len(last))]
    for a, b in zip(segs, segs[1:], strict=False):
        assert a[-1] == b[0]  # no gap between segments
    assert sum(len(s) for s in segs) - (len(segs) - 1) == 500


def test_ranger_rays_start_on_the_footprint_and_have_the_measured_length():
    m = RerunMapper("r1")
    _, items = m.map("cushion/r1/sense/ranges", Ranges(stamp_ns=1, d_left=1.0, d_front=2.0, d_right=4.0))
    assert paths(items) == {"/cushion/r1/sense/ranges/d"}  # no pose yet: no rays
    th = 0.3
    m.map("cushion/r1/state/plant", PlantState(stamp_ns=2, X=(1.0, 2.0, th), Xdot=(0.0, 0.0, 0.0)))
    _, items = m.map("cushion/r1/sense/ranges", Ranges(stamp_ns=3, d_left=1.0, d_front=2.0, d_right=4.0))
    rays = next(it for it in items if it.path == "/cushion/r1/sense/ranges").archetypes[0]
    got = rays.strips.as_arrow_array().to_pylist()
    for ray, phi, d in zip(got, (math.pi / 4, 0.0, -math.pi / 4), (1.0, 2.0, 4.0), strict=True):
        (x0, y0), (x1, y1) = ray
        assert math.hypot(x0 - 1.0, y0 - 2.0) == pytest.approx(FOOTPRINT_RADIUS, abs=1e-6)
        assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(d, abs=1e-6)
        assert math.atan2(y1 - y0, x1 - x0) == pytest.approx(th + phi, abs=1e-6)


def test_events_on_crossing_estop_and_violation():
    m = RerunMapper("r1")
    texts = []
    for i, w in enumerate([0.1, 0.6, 0.7, 0.2, -0.6]):
        _, items = m.map("cushion/r1/state/plant", state(i, wdot=w))
        texts += [it.path for it in items if isinstance(it, LogCall) and it.path.endswith("/events")]
    assert len(texts) == 3  # up, back under, up again
    _, items = m.map("cushion/r1/safety/estop", EStop(stamp_ns=9, engaged=True, reason="|θ̇| > a"))
    assert paths(items) == {"/cushion/r1/safety/estop"}
    st = SafetyStatus(stamp_ns=10, theta_dot=0.6, a=0.5, margin=-0.1, peak=0.6, violations=1, estop=True)
    _, items = m.map("cushion/r1/safety/status", st)
    assert len(items) == 2 and m.a == 0.5  # a violation and the latched e-stop; a follows the monitor
    _, items = m.map("cushion/r1/safety/status", st)
    assert items == []  # nothing new


def test_wall_stamps_go_on_both_timelines():
    m = RerunMapper("r1")
    t0 = 1_700_000_000_000_000_000
    assert m.stamp(t0).run_ns == 0 and m.stamp(t0).wall_ns == t0
    assert m.stamp(t0 + 5_000_000).run_ns == 5_000_000
    assert m.stamp(0).wall_ns == t0 + 5_000_000  # stamp 0 (diagnostics): the latest time seen


def test_static_world_and_planned_path():
    world = paths(RerunMapper("r1", scenario="paper-sim").static_calls())
    assert {"/cushion/r1/world/room", "/cushion/r1/world/boxes", "/cushion/r1/world/circles",
            "/cushion/r1/world/goal"} <= world
    assert "/cushion/r1/world/planned" in paths(RerunMapper("r1", scenario="eq28").static_calls())
    assert not any("/world/" in p for p in paths(RerunMapper("r1").static_calls()))


def test_short_run_to_rrd(tmp_path):
    rrd = tmp_path / "run.rrd"
    lg = RerunLogger(rrd, recording_id="unit", scenario="paper-sim", batch_rows=50)
    for i in range(400):
        for rel, msg in one_of_each(i).items():
            lg.log(f"cushion/r1/{rel}", codec.validate(msg))
    lg.close()
    assert rrd.stat().st_size > 20_000
    assert lg.rows >= 400 * 4 and lg.messages == 400 * 12
    if RERUN is None:
        pytest.skip("no rerun CLI to read the file back")
    ok = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr[-2000:]
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60).stdout
    for p in ("/cushion/r1/state/plant/theta_dot", "/cushion/r1/state/plant/error", "/cushion/r1/state/plant/pose",
              "/cushion/r1/state/plant/path/0", "/cushion/r1/cmd/wheels", "/cushion/r1/plan/reference/point",
              "/cushion/r1/sense/ranges", "/cushion/r1/safety/estop", "/cushion/r1/world/boxes",
              "/cushion/r1/sense/camera"):
        assert f" - {p} " in out, p


def test_calls_per_control_tick_stay_few(tmp_path):
    """200 Hz states and commands, 20 Hz references and ranges: about one rerun call per tick (budget ~10)."""
    lg = RerunLogger(tmp_path / "cost.rrd", batch_rows=100, batch_wall_s=60.0)
    ticks = 2000
    for i in range(ticks):
        lg.log("cushion/r1/state/plant", state(i, wdot=0.1))
        lg.log("cushion/r1/cmd/wheels", codec.validate(one_of_each(i)["cmd/wheels"]))
        if i % 10 == 0:
            lg.log("cushion/r1/plan/reference", Reference(stamp_ns=i * 5_000_000, Xd=(0.01 * i, 0.0, 0.0),
                                                          Xd_dot=(2.0, 0.0, 0.0), Xd_ddot=(0.0, 0.0, 0.0)))
            lg.log("cushion/r1/sense/ranges", Ranges(stamp_ns=i * 5_000_000, d_left=1.0, d_front=2.0, d_right=3.0))
    lg.close()
    # θ̇ band, error (not before the 1st reference), forces; ranges; the pose every 5th state, the reference point
    assert lg.rows == ticks * 3 - 1 + ticks // 10 + ticks // 5 + ticks // 10
    assert lg.calls / ticks < 0.5, lg.calls / ticks


def test_blueprint_and_sinks():
    assert isinstance(blueprint("r2"), rr.blueprint.Blueprint)
    with pytest.raises(ValueError, match="sink"):
        RerunLogger()
    assert RUN_TIMELINE != WALL_TIMELINE
