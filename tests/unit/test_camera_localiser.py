"""Synthetic roof camera (`twin.camera`; its model `services.vision.camera`) and the marker localiser
(`services.localiser.core`), issue 6."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from services.common.limits import MARKER_HEIGHT
from services.localiser import Localiser, LocaliserError, decode_jpeg
from services.vision.camera import CameraError, CameraModel, marker_corners_body
from twin.camera import encode_jpeg, render_frame
from twin.world import Box, Circle, World

CAM = CameraModel()
WORLD = World(8.0, 6.0, (Box((2.0, 4.5), (1.2, 0.6)), Box((6.0, 1.5), (0.8, 0.8)), Circle((5.0, 4.0), 0.4)))
H = MARKER_HEIGHT  # marker height (m)
L = 0.20  # marker size (m)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def marker_corners_px(pose, cam=CAM):
    x, y, th = pose
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    p = marker_corners_body(L) @ R.T + [x, y]
    return cam.project(np.column_stack([p, np.full(4, H)]))


def random_poses(n, seed, margin=0.5):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(margin, 8 - margin), rng.uniform(margin, 6 - margin), rng.uniform(-np.pi, np.pi))
            for _ in range(n)], rng


def errors(loc, frames):
    """(position error m, |heading error| rad, std_xy m, std_theta rad) per frame; None frames raise."""
    out = []
    for pose, img in frames:
        est = loc.locate(img) if isinstance(img, np.ndarray) else loc.locate_jpeg(img)
        assert est is not None, f"lost the marker at {pose} ({loc.last_status})"
        out.append((math.hypot(est.x - pose[0], est.y - pose[1]), abs(float(wrap(est.theta - pose[2]))),
                    est.std_x, est.std_theta))
    return np.array(out)


# ---------------------------------------------------------------------- camera model


def test_project_and_back_projection_agree():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 8, 50), rng.uniform(0, 6, 50), rng.uniform(0, 1, 50)])
    px = CAM.project(pts)
    for z in np.unique(np.round(pts[:, 2], 6)):
        sel = np.isclose(pts[:, 2], z)
        # 1e-6 m ≈ 1e-4 px: the limit of cv2.undistortPoints' iteration, not of the model
        np.testing.assert_allclose(CAM.intersect_plane(px[sel], z), pts[sel, :2], rtol=0, atol=1e-6)


def test_straight_down_camera_is_not_mirrored():
    cam = CameraModel(tilt=0.0, yaw=0.0, k1=0, k2=0, p1=0, p2=0, k3=0)
    c, right, up = cam.project([[4, 3, 0], [5, 3, 0], [4, 4, 0]])
    np.testing.assert_allclose(c, [cam.cx, cam.cy], atol=1e-9)
    assert right[0] > c[0] and abs(right[1] - c[1]) < 1e-9  # +x is image right
    assert up[1] < c[1] and abs(up[0] - c[0]) < 1e-9  # +y is image up
    R, t = cam.extrinsics()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R @ [4, 3, 3.0] + t, 0.0, atol=1e-12)


def test_default_camera_sees_every_robot_pose_in_the_room():
    xs, ys = np.meshgrid(np.linspace(0.5 - 0.15, 7.5 + 0.15, 9), np.linspace(0.5 - 0.15, 5.5 + 0.15, 7))
    px = CAM.project(np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, H)]))
    assert np.all(px[:, 0] > 5) and np.all(px[:, 0] < CAM.width - 6)
    assert np.all(px[:, 1] > 5) and np.all(px[:, 1] < CAM.height - 6)


def test_render_is_seeded_and_shaped():
    a = render_frame(CAM, WORLD, (3, 2, 0.4), np.random.default_rng(5))
    b = render_frame(CAM, WORLD, (3, 2, 0.4), np.random.default_rng(5))
    c = render_frame(CAM, WORLD, (3, 2, 0.4), np.random.default_rng(6))
    assert a.shape == (720, 1280) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    clean = render_frame(CAM, WORLD, (3, 2, 0.4), np.random.default_rng(0), noise_std=0.0)
    u, v = np.rint(CAM.project([[6.0, 1.5, 0.0], [1.0, 1.0, 0.0]])).astype(int)
    assert clean[u[1], u[0]] == 45 and clean[v[1], v[0]] == 190  # obstacle dark, floor light


def test_rendered_marker_sits_at_its_projected_corners():
    pose = (2.7, 1.9, 1.1)
    img = render_frame(CAM, WORLD, pose, np.random.default_rng(1))
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [7]
    # the detector's own (pixel-level) corners are within a pixel of the exact projection
    np.testing.assert_allclose(corners[0].reshape(4, 2), marker_corners_px(pose), atol=1.0)


@pytest.mark.parametrize("dictionary", [cv2.aruco.DICT_4X4_50, cv2.aruco.DICT_5X5_100])
def test_rendered_marker_has_its_size_for_any_dictionary(dictionary):
    """The card around the marker is markerSize + 2 cells plus a white cell each side: for a 5x5 dictionary a
    card sized as for 4x4 drew the marker 3.7 % too large, which the rigid fit shows as a 4.6 mm residual."""
    loc = Localiser(CAM, 0.2, 0.6, dictionary=dictionary)
    rng = np.random.default_rng(0)
    for k in range(5):
        est = loc.locate(render_frame(CAM, None, (4.0 + 0.1 * k, 3.0, 0.3 * k), rng, dictionary=dictionary,
                                      noise_std=0.0))
        assert est is not None and est.residual < 1e-3, (k, est)


def test_camera_rejects_bad_parameters():
    with pytest.raises(CameraError, match="focal lengths must be positive"):
        CameraModel(fx=0)
    with pytest.raises(CameraError, match="above the floor"):
        CameraModel(mount_height=-1)
    with pytest.raises(CameraError, match="pose must be finite"):
        render_frame(CAM, None, (math.nan, 0, 0), np.random.default_rng(0))
    with pytest.raises(CameraError, match="uint8"):
        encode_jpeg(np.zeros((4, 4), float))


# ---------------------------------------------------------------------- accuracy


@pytest.fixture(scope="module")
def room_frames():
    poses, rng = random_poses(200, seed=2024)
    return [(p, render_frame(CAM, WORLD, p, rng, noise_std=2.0)) for p in poses]


def test_accuracy_across_the_room(room_frames):
    loc = Localiser(CAM, L, H)
    e = errors(loc, room_frames)
    med_p, p99_p = np.median(e[:, 0]), np.percentile(e[:, 0], 99)
    med_t, p99_t = np.degrees(np.median(e[:, 1])), np.degrees(np.percentile(e[:, 1], 99))
    print(f"\n200 poses: position median {med_p * 1e3:.3f} mm, p99 {p99_p * 1e3:.3f} mm; "
          f"heading median {med_t:.3f}°, p99 {p99_t:.3f}°")
    assert loc.counts["located"] == 200
    assert med_p < 0.01 and med_t < 0.5  # the bound: 1 cm, 0.5° (median)
    assert p99_p < 0.03 and p99_t < 2.0  # stated p99 bound: 3 cm, 2°
    # regression bounds, ~3x the measured figures (median ~0.05 mm / 0.05°, p99 ~0.6 mm / 0.5°)
    assert med_p < 0.5e-3 and p99_p < 2e-3
    assert med_t < 0.2 and p99_t < 1.0
    # the stated uncertainty is conservative: errors within 3 σ (position: σ of the 2D radius ≈ √2 std_x)
    assert np.mean(e[:, 0] < 3 * math.sqrt(2) * e[:, 2]) >= 0.95
    assert np.mean(e[:, 1] < 3 * e[:, 3]) >= 0.95


def test_jpeg_round_trip_keeps_the_accuracy(room_frames):
    loc = Localiser(CAM, L, H)
    frames = [(p, encode_jpeg(img, 90)) for p, img in room_frames[:60]]
    assert all(isinstance(b, bytes) and b[:2] == b"\xff\xd8" for _, b in frames)
    e = errors(loc, frames)
    assert np.median(e[:, 0]) < 0.01 and np.degrees(np.median(e[:, 1])) < 0.5
    assert np.percentile(e[:, 0], 99) < 0.03 and np.degrees(np.percentile(e[:, 1], 99)) < 2.0
    assert np.median(e[:, 0]) < 1e-3  # measured ~0.1 mm
    img = decode_jpeg(frames[0][1])
    assert img.shape == (720, 1280) and img.dtype == np.uint8


def test_blur_exposure_and_bgr_frames_still_locate():
    loc = Localiser(CAM, L, H)
    poses, rng = random_poses(10, seed=7)
    for i, p in enumerate(poses):
        img = render_frame(CAM, WORLD, p, rng, blur=3.0, blur_angle=0.3 * i, exposure=0.7 + 0.06 * i, noise_std=3.0)
        if i % 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        est = loc.locate(img)
        assert est is not None, loc.last_status
        # 3 px of motion blur and ±30 % exposure: stated bound 1 cm and 2° per frame (measured ≤ 1 mm, 1.2°)
        assert math.hypot(est.x - p[0], est.y - p[1]) < 0.01 and abs(wrap(est.theta - p[2])) < math.radians(2.0)


# ---------------------------------------------------------------------- losing the marker


def test_half_occluded_marker_gives_none():
    loc = Localiser(CAM, L, H)
    poses, rng = random_poses(10, seed=11)
    for p in poses:
        img = render_frame(CAM, WORLD, p, rng)
        c = marker_corners_px(p)
        u0, v0 = np.floor(c.min(axis=0)).astype(int) - 2
        u1, v1 = np.ceil(c.max(axis=0)).astype(int) + 2
        img[v0:v1 + 1, u0:(u0 + u1) // 2 + 1] = 128
        assert loc.locate(img) is None
    assert loc.counts["located"] == 0 and sum(loc.counts.values()) == 10


def test_no_marker_wrong_id_and_out_of_view():
    loc = Localiser(CAM, L, H)
    rng = np.random.default_rng(3)
    assert loc.locate(render_frame(CAM, WORLD, (3, 3, 0.2), rng, show_marker=False)) is None
    assert loc.last_status == "not_found"
    assert loc.locate(render_frame(CAM, WORLD, (3, 3, 0.2), rng, marker_id=3)) is None
    assert loc.last_status == "wrong_id"
    edge = np.rint(CAM.intersect_plane([[CAM.width - 1.0, 360.0]], H)[0]).tolist()
    assert loc.locate(render_frame(CAM, WORLD, (edge[0], 3.0, 0.0), rng)) is None  # half out of the image
    assert loc.last_status in ("partial", "not_found")
    assert loc.locate(rng.integers(0, 256, (720, 1280), dtype=np.uint8)) is None  # noise: no crash
    assert loc.counts["wrong_id"] == 1 and loc.counts["not_found"] >= 2


def test_bad_bytes_and_programmer_errors():
    loc = Localiser(CAM, L, H)
    assert decode_jpeg(b"not a jpeg") is None and decode_jpeg(b"") is None
    assert loc.locate_jpeg(b"\xff\xd8 garbage") is None and loc.counts["undecodable"] == 1
    with pytest.raises(LocaliserError, match="uint8"):
        loc.locate(np.zeros((720, 1280), float))
    with pytest.raises(LocaliserError, match="does not match the calibration"):
        loc.locate(np.zeros((480, 640), np.uint8))
    with pytest.raises(LocaliserError, match="shape"):
        loc.locate(np.zeros((720, 1280, 4), np.uint8))
    with pytest.raises(LocaliserError, match="needs bytes"):
        decode_jpeg("text")
    with pytest.raises(LocaliserError, match="marker size"):
        Localiser(CAM, -0.2, H)


def test_camera_fitted_to_a_room_sees_it_all_and_no_lower_one_does():
    from services.vision.camera import camera_for_room, in_view, marker_size_for, rect_outline

    for w, h in ((8.0, 6.0), (14.0, 10.0), (14.0, 3.0)):
        cam = camera_for_room(w, h, 0.45)
        outline = rect_outline(0.45, 0.45, w - 0.45, h - 0.45)
        assert in_view(cam, outline, 0.6).all()
        lower = dataclasses.replace(cam, mount_height=cam.mount_height - 0.01)
        assert not in_view(lower, outline, 0.6).all()
        assert (cam.mount_x, cam.mount_y, cam.tilt, cam.yaw, cam.roll) == (w / 2, h / 2, 0.0, 0.0, 0.0)
    # The twin's own camera (3 m) carries the 0.20 m marker; a higher one gets a bigger marker, capped.
    assert marker_size_for(CameraModel()) == pytest.approx(0.20, abs=0.005)
    assert marker_size_for(camera_for_room(14.0, 10.0, 0.45)) == pytest.approx(0.335, abs=0.01)
    assert marker_size_for(camera_for_room(25.0, 25.0, 0.45)) == 0.45
    with pytest.raises(CameraError):
        camera_for_room(3.0, 3.0, 2.0)


def test_fitted_camera_still_locates_to_a_centimetre():
    from services.vision.camera import camera_for_room, marker_size_for

    cam = camera_for_room(14.0, 10.0, 0.45)
    size = marker_size_for(cam)
    loc = Localiser(cam, size, H)
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(30):
        pose = (rng.uniform(0.5, 13.5), rng.uniform(0.5, 9.5), rng.uniform(-math.pi, math.pi))
        est = loc.locate(render_frame(cam, None, pose, rng, marker_size=size))
        assert est is not None
        errs.append((math.hypot(est.x - pose[0], est.y - pose[1]),
                     abs(math.remainder(est.theta - pose[2], 2 * math.pi))))
    e = np.array(errs)
    assert np.median(e[:, 0]) < 0.01 and math.degrees(np.median(e[:, 1])) < 0.5
