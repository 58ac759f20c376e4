"""The twin camera's fast renderer (`twin.camera._draw_robot_fast`, issue 15) draws exactly the reference
renderer's frame (`method="reference"`, every pixel of the robot's box supersampled): same pixels, bit for bit."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from services.vision.camera import CameraError, CameraModel
from twin.camera import RENDER_METHODS, render_frame
from twin.world import Box, Circle, World

CAM = CameraModel()
WORLD = World(8.0, 6.0, (Box((2.0, 4.5), (1.2, 0.6)), Box((6.0, 1.5), (0.8, 0.8)), Circle((5.0, 4.0), 0.4)))


def both(cam, world, pose, **kw):
    fast = render_frame(cam, world, pose, np.random.default_rng(1), method="fast", **kw)
    ref = render_frame(cam, world, pose, np.random.default_rng(1), method="reference", **kw)
    return fast, ref


@pytest.mark.parametrize("kw", [
    {},
    {"dictionary": cv2.aruco.DICT_5X5_50, "marker_size": 0.3},
    {"show_marker": False},
    {"supersample": 3, "exposure": 0.8},
    {"supersample": 1},
    {"blur": 3.0, "blur_angle": 0.4},
    {"marker_size": 0.6},  # the card reaches past the robot's disc
], ids=lambda kw: ",".join(kw) or "default")
def test_fast_renderer_draws_the_reference_frame(kw):
    rng = np.random.default_rng(7)
    poses = [(rng.uniform(0.3, 7.7), rng.uniform(0.3, 5.7), rng.uniform(-np.pi, np.pi)) for _ in range(2)]
    poses += [(2.6, 4.7, 0.3), (0.05, 3.0, 1.0), (-0.8, -0.5, 0.2)]  # on an obstacle's edge, half out, out of view
    for pose in poses:
        fast, ref = both(CAM, WORLD, pose, **kw)
        assert np.array_equal(fast, ref), (pose, int(np.count_nonzero(fast != ref)))


def test_fast_renderer_matches_on_a_tilted_rolled_low_camera():
    cam = dataclasses.replace(CAM, width=320, height=240, fx=110.0, fy=112.0, cx=161.0, cy=118.5, mount_height=1.6,
                              tilt=0.3, roll=-0.2, yaw=0.7, k1=-0.2, k2=0.05)  # small: its maps are built here
    for pose in ((4.0, 3.0, 0.0), (3.4, 2.2, 2.5), (4.8, 3.9, -1.2)):
        fast, ref = both(cam, None, pose)
        assert np.array_equal(fast, ref), pose


def test_unknown_render_method_is_refused():
    assert RENDER_METHODS == ("fast", "reference")
    with pytest.raises(CameraError, match="render method"):
        render_frame(CAM, None, (4.0, 3.0, 0.0), np.random.default_rng(0), method="quick")
