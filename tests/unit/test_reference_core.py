"""Fixed reference paths (eqs. 11–13, 28) and the reference source."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.paths import PATHS, PiecewisePath, eq13_step, eq28, get_path, initial_state
from services.common.reference import reference_at
from services.reference.core import ReferenceSource

MS = 1_000_000


def _eq28_printed(t, v=0.5):
    """Eq. (28) transcribed term by term (t in s)."""
    th = (math.pi / 4, 0.921, 0.701, 0.806)
    if t < 24:
        return math.cos(th[0]) * v * t, math.sin(th[0]) * v * t, th[0]
    if t < 35:
        return (math.cos(th[0]) * 24 * v + math.cos(th[1]) * v * (t - 24),
                math.sin(th[0]) * 24 * v + math.sin(th[1]) * v * (t - 24), th[1])
    if t < 45:
        return (math.cos(th[0]) * 24 * v + math.cos(th[1]) * 11 * v + math.cos(th[2]) * v * (t - 35),
                math.sin(th[0]) * 24 * v + math.sin(th[1]) * 11 * v + math.sin(th[2]) * v * (t - 35), th[2])
    return (math.cos(th[0]) * 24 * v + math.cos(th[1]) * 11 * v + math.cos(th[2]) * 10 * v
            + math.cos(th[3]) * v * (t - 45),
            math.sin(th[0]) * 24 * v + math.sin(th[1]) * 11 * v + math.sin(th[2]) * 10 * v
            + math.sin(th[3]) * v * (t - 45), th[3])


@settings(deadline=None)
@given(t=st.floats(0, 64.999))
def test_eq28_matches_the_printed_equation(t):
    Xd, Vd, Ad, mode = eq28().sample(t)
    np.testing.assert_allclose(Xd, _eq28_printed(t), rtol=0, atol=1e-12)
    assert mode == "track"
    assert math.hypot(Vd[0], Vd[1]) == pytest.approx(0.5, rel=1e-12)
    assert math.atan2(Vd[1], Vd[0]) == pytest.approx(Xd[2], abs=1e-12)  # travels along θ_d
    assert Vd[2] == 0.0 and np.all(Ad == 0.0)


def test_eq28_corners_are_steps_in_heading_with_continuous_position():
    p = eq28()
    assert p.duration == 65.0
    for tc, before, after in ((24.0, math.pi / 4, 0.921), (35.0, 0.921, 0.701), (45.0, 0.701, 0.806)):
        Xa, _, _, _ = p.sample(tc - 1e-9)
        Xb, Vb, _, _ = p.sample(tc)
        np.testing.assert_allclose(Xa[:2], Xb[:2], rtol=0, atol=1e-9)
        assert Xa[2] == before and Xb[2] == after  # instantaneous step, not smoothed
        assert math.atan2(Vb[1], Vb[0]) == pytest.approx(after, abs=1e-12)


def test_after_the_end_the_final_pose_is_held():
    p = eq28()
    Xend = np.array(_eq28_printed(65.0 - 1e-12))
    for t in (65.0, 70.0, 1e4):
        Xd, Vd, Ad, mode = p.sample(t)
        assert mode == "arrived"
        np.testing.assert_allclose(Xd, Xend, rtol=0, atol=1e-9)
        assert np.all(Vd == 0) and np.all(Ad == 0)
    assert p.sample(-1.0)[3] == "hold"


def test_eq13_step_first_corner():
    p = eq13_step()
    assert p.duration == 20.0
    assert p.sample(9.999)[0][2] == math.pi / 4 and p.sample(10.0)[0][2] == 0.136
    assert math.pi / 4 - 0.136 == pytest.approx(0.649, abs=5e-4)
    assert set(PATHS) == {"eq28", "eq13-step", "eq28-room", "shuttle"}
    assert get_path("eq13-step") == p
    with pytest.raises(ValueError, match="eq28"):
        get_path("nope")


def test_initial_state_is_on_the_path():
    X0, V0 = initial_state(eq28())
    np.testing.assert_allclose(X0, [0.0, 0.0, math.pi / 4], atol=0)
    np.testing.assert_allclose(V0, [0.5 * math.cos(math.pi / 4), 0.5 * math.sin(math.pi / 4), 0.0], rtol=1e-15)


@pytest.mark.parametrize(
    "kw",
    [{"headings": (0.1,), "durations": (1.0, 2.0)}, {"headings": (), "durations": ()},
     {"durations": (0.0,)}, {"v": -0.1}, {"v": math.nan}, {"headings": (math.inf,)}, {"start": (0.0,)}],
)
def test_path_validation(kw):
    base = {"start": (0.0, 0.0), "headings": (0.1,), "durations": (1.0,), "v": 0.5}
    with pytest.raises(ValueError):
        PiecewisePath(**(base | kw))


def test_source_publishes_on_a_grid_and_promises_the_next_sample():
    src = ReferenceSource(eq28(), period_s=0.05)
    published = [r for t in range(0, 205 * MS, 5 * MS) if (r := src.tick(t)) is not None]
    assert [r.stamp_ns for r in published] == [0, 50 * MS, 100 * MS, 150 * MS, 200 * MS]
    assert all(r.next_ns == r.stamp_ns + 50 * MS for r in published)
    assert all(r.mode == "track" for r in published)


def test_source_with_offset_and_extrapolation_is_exact_between_samples():
    t0 = 1_700_000_000 * 10**9 + 123
    src = ReferenceSource(eq28(), period_s=0.05, t0_ns=t0)
    r = src.tick(t0 + 24_000 * MS)  # the corner sample carries the new heading
    assert r.Xd[2] == 0.921 and r.next_ns == t0 + 24_050 * MS
    assert src.tick(t0 + 24_020 * MS) is None
    Xd, _, _ = reference_at(r, t0 + 24_020 * MS)
    np.testing.assert_allclose(Xd, eq28().sample(24.02)[0], rtol=0, atol=1e-9)
    late = src.tick(t0 + 24_070 * MS)  # off-grid (wall clock): next promise snaps back to the grid
    assert late.next_ns == t0 + 24_100 * MS
    assert src.tick(t0 + 65_000 * MS).mode == "arrived"
    with pytest.raises(ValueError):
        ReferenceSource(eq28(), period_s=0.0)


def test_eq28_room_is_eq28_scaled_into_the_camera_room():
    from services.common.paths import eq28, eq28_room

    big, room = eq28(), eq28_room()
    assert room.headings == big.headings and room.durations == big.durations and room.v == 0.1
    ts = np.linspace(0.0, room.duration, 651)
    P = np.array([room.sample(t)[0][:2] for t in ts])
    # Inside the 8 x 6 m room the roof camera sees, with a robot radius of margin.
    assert P[:, 0].min() >= 0.5 and P[:, 0].max() <= 7.5 and P[:, 1].min() >= 0.5 and P[:, 1].max() <= 5.5
