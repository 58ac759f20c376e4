"""The localiser's tracking window (`Localiser(track=True)`, issue 15): the same poses as searching the whole
frame, and the whole frame again whenever the marker is not in the window."""

from __future__ import annotations

import math

import numpy as np

from services.localiser import Localiser
from services.vision.camera import CameraModel
from twin.camera import render_frame

CAM = CameraModel()


def test_tracking_finds_the_poses_whole_frame_search_finds():
    rng = np.random.default_rng(4)
    poses = [(4 + 2.5 * math.cos(a), 3 + 1.8 * math.sin(a), 2 * a) for a in np.linspace(0, 1.5, 12)]
    frames = [render_frame(CAM, None, p, rng) for p in poses]
    tracked, whole = Localiser(CAM), Localiser(CAM, track=False)
    for pose, img in zip(poses, frames, strict=True):
        a, b = tracked.locate(img), whole.locate(img)
        assert a is not None and b is not None
        assert math.hypot(a.x - b.x, a.y - b.y) < 1e-4 and abs(a.theta - b.theta) < 1e-3
        assert math.hypot(a.x - pose[0], a.y - pose[1]) < 2e-3
    assert tracked.searches == {"window": len(poses) - 1, "full": 1}
    assert whole.searches == {"window": 0, "full": len(poses)}


def test_a_marker_that_left_the_window_or_vanished_is_searched_on_the_whole_frame():
    rng = np.random.default_rng(5)
    loc = Localiser(CAM)
    assert loc.locate(render_frame(CAM, None, (2.0, 2.0, 0.3), rng)) is not None
    far = loc.locate(render_frame(CAM, None, (6.0, 4.5, -1.0), rng))  # a jump out of the window
    assert far is not None and math.hypot(far.x - 6.0, far.y - 4.5) < 2e-3
    assert loc.searches == {"window": 0, "full": 2}
    assert loc.locate(render_frame(CAM, None, (6.0, 4.5, -1.0), rng, show_marker=False)) is None
    assert loc.last_status == "not_found"
    back = loc.locate(render_frame(CAM, None, (6.01, 4.5, -1.0), rng))  # no window after a lost frame
    assert back is not None and loc.searches == {"window": 0, "full": 4}
    assert loc.locate(render_frame(CAM, None, (6.02, 4.5, -1.0), rng, marker_id=3)) is None
    assert loc.last_status == "wrong_id" and loc.searches == {"window": 0, "full": 5}
