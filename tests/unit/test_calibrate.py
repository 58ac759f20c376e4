"""`cushion calibrate` (issue 6, part 5): intrinsics from rendered ChArUco/chessboard views and the floor pose
from rendered floor markers recover the twin's known camera; the calibration file; the CLI.

Tolerances are stated per test; each names what was measured (15 ChArUco views or 8 chessboard views, noise
σ = 2 grey levels, both cameras, seeds 10–29) and sets the bound with margin over the worst case.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.calibrate import cli
from services.calibrate.core import (
    CalibrationError,
    calibrate_floor,
    calibrate_intrinsics,
    detect_board,
    intrinsics_difference_px,
    invertible_fraction,
    perturbed_camera,
)
from services.cli import VERBS
from services.common.limits import MARKER_HEIGHT
from services.localiser import Localiser
from services.runtime.config import DEPLOY_DIR, service_main
from services.vision.boards import BoardSpec, FloorLayout, FloorMarker
from services.vision.calibration import (
    format_calibration,
    load_calibration,
    load_floor_layout,
    load_intrinsics,
    load_quality,
    save_calibration,
)
from services.vision.camera import CameraError, CameraModel, _rot_x, _rot_y, _rot_z, marker_corners_body
from twin.boards import board_poses, render_board, render_floor_markers
from twin.camera import render_frame
from twin.world import Box, Circle, World

MARKERS_FILE = DEPLOY_DIR / "camera" / "floor_markers.toml"
LAYOUT = load_floor_layout(MARKERS_FILE)
CHARUCO = BoardSpec(kind="charuco")
CHESS = BoardSpec(kind="chessboard")
#: a camera unlike the twin's in every calibrated parameter (its distortion stays invertible over the image)
PERTURBED = CameraModel(fx=350.0, fy=347.0, cx=630.0, cy=370.0, k1=-0.05, k2=0.007, p1=-0.0006, p2=0.0005,
                        k3=-0.0005, mount_height=2.8, mount_x=3.9, mount_y=3.1, yaw=-0.04, tilt=0.03, roll=-0.02,
                        calibration_id="twin-perturbed")
CAMERAS = {"default": CameraModel(), "perturbed": PERTURBED}
N_VIEWS = 15
#: bound on the pixel distance between true and recovered intrinsics over the room in view; measured max 2.6 px
#: (rms ≤ 0.56 px) over 40 ChArUco and 12 chessboard calibrations, the worst at the image's edges, where no
#: board reached (over the whole image, the corners included, up to 8 px: extrapolated distortion)
MAX_ROOM_PX = 4.0
#: room floor and robot-top points (m): where the localiser needs the intrinsics to be right
ROOM = np.array([[x, y, z] for x in np.linspace(0, 8, 33) for y in np.linspace(0, 6, 25) for z in (0.0, 0.6)])


def room_pixels(cam):
    """The pixels of the room's floor and robot tops that are inside `cam`'s image (px)."""
    px = cam.project(ROOM)
    return px[np.all((px >= 0) & (px <= [cam.width - 1, cam.height - 1]), axis=1)]


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module", params=sorted(CAMERAS))
def calibrated(request):
    """Both steps on images rendered with a known camera: (true camera, board images, intrinsics, floor image,
    floor result)."""
    true = CAMERAS[request.param]
    rng = np.random.default_rng(10)
    images = [render_board(true, CHARUCO, R, t, rng) for R, t in board_poses(true, CHARUCO, N_VIEWS, rng)]
    intr = calibrate_intrinsics(images, CHARUCO)
    floor_img = render_floor_markers(true, LAYOUT, rng)
    floor = calibrate_floor(floor_img, LAYOUT, intr.K, intr.dist, calibration_id="test")
    return true, images, intr, floor_img, floor


# ---------------------------------------------------------------------- camera model: roll, from_extrinsics


def test_roll_zero_is_bit_identical_and_roll_rotates_about_the_camera_y_axis():
    cam = CameraModel()
    assert cam.roll == 0.0
    old = _rot_z(cam.yaw) @ np.diag([1.0, -1.0, -1.0]) @ _rot_x(cam.tilt)  # the model before roll existed
    assert np.array_equal(cam.rotation_cam_to_floor(), old)
    rolled = CameraModel(roll=0.1)
    np.testing.assert_allclose(rolled.rotation_cam_to_floor(), old @ _rot_y(0.1), rtol=0, atol=1e-15)
    # the camera's y axis (image down) is the roll axis: it stays where the unrolled camera has it
    np.testing.assert_allclose(rolled.rotation_cam_to_floor()[:, 1], old[:, 1], rtol=0, atol=1e-15)
    # rendering and back-projection use the rolled model: a floor point comes back through its pixel
    pts = np.array([[1.0, 1.0, 0.0], [6.5, 4.5, 0.6], [4.0, 3.0, 0.0]])
    for z in (0.0, 0.6):
        sel = pts[:, 2] == z
        np.testing.assert_allclose(rolled.intersect_plane(rolled.project(pts[sel]), z), pts[sel, :2], atol=1e-6)
    with pytest.raises(CameraError, match="roll must be below 45°"):
        CameraModel(roll=0.8)
    with pytest.raises(CameraError, match="finite"):
        CameraModel(roll=math.nan)


def test_from_extrinsics_inverts_extrinsics():
    rng = np.random.default_rng(0)
    for _ in range(200):
        cam = CameraModel(mount_x=rng.uniform(-5, 5), mount_y=rng.uniform(-5, 5), mount_height=rng.uniform(0.5, 5),
                          yaw=rng.uniform(-math.pi, math.pi), tilt=rng.uniform(-0.78, 0.78),
                          roll=rng.uniform(-0.78, 0.78))
        R, t = cam.extrinsics()
        back = CameraModel.from_extrinsics(R, t)
        for k in ("mount_x", "mount_y", "mount_height", "yaw", "tilt", "roll"):
            assert getattr(back, k) == pytest.approx(getattr(cam, k), abs=1e-12), k
    R, t = PERTURBED.extrinsics()
    intr = {k: getattr(PERTURBED, k) for k in ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3",
                                               "fps", "calibration_id")}
    back = CameraModel.from_extrinsics(R, t, **intr)
    np.testing.assert_allclose(back.project(ROOM), PERTURBED.project(ROOM), rtol=0, atol=1e-9)


def test_from_extrinsics_rejects_what_it_cannot_represent():
    R, t = CameraModel().extrinsics()
    with pytest.raises(CameraError, match="does not look down"):
        CameraModel.from_extrinsics(np.diag([1.0, -1.0, -1.0]) @ R, t)  # flipped upside down
    with pytest.raises(CameraError, match="not a rotation"):
        CameraModel.from_extrinsics(2 * R, t)
    with pytest.raises(CameraError, match="not a rotation"):
        CameraModel.from_extrinsics(np.diag([1.0, 1.0, -1.0]) @ R, t)  # a reflection
    with pytest.raises(CameraError, match="tilt must be below 45°"):  # looks down, but 52° off vertical
        CameraModel.from_extrinsics((np.diag([1.0, -1.0, -1.0]) @ _rot_x(0.9)).T, t)
    with pytest.raises(CameraError, match="above the floor"):
        CameraModel.from_extrinsics(R, -R @ np.array([4.0, 3.0, -1.0]))
    with pytest.raises(CameraError, match="not \\['tilt'\\]"):
        CameraModel.from_extrinsics(R, t, tilt=0.1)
    with pytest.raises(CameraError, match="finite 3 × 3"):
        CameraModel.from_extrinsics(R[:2], t)


# ---------------------------------------------------------------------- synthetic images


def test_rendered_boards_and_floor_markers_sit_at_their_projections():
    cam = PERTURBED
    rng = np.random.default_rng(3)
    poses = board_poses(cam, CHARUCO, 4, rng)
    for R, t in poses:
        img = render_board(cam, CHARUCO, R, t, rng, noise_std=0.0)
        obj, px = detect_board(img, CHARUCO)
        true, _ = cv2.projectPoints(obj @ R.T + t, np.zeros(3), np.zeros(3), cam.K(), cam.dist())
        err = np.linalg.norm(px - true.reshape(-1, 2), axis=1)
        # the detector's corners (not the renderer) limit this: measured rms 0.03–0.1 px
        assert len(px) >= CHARUCO.n_corners - 4 and np.sqrt(np.mean(err ** 2)) < 0.25 and np.median(err) < 0.15
    world = World(8.0, 6.0, (Box((2.0, 4.5), (1.2, 0.6)), Circle((5.0, 4.0), 0.4)))
    img = render_floor_markers(cam, LAYOUT, rng, world, noise_std=0.0)
    u, v = np.rint(cam.project([[2.0, 4.5, 0.0]])[0]).astype(int)
    assert img[v, u] == 45  # the obstacles are drawn as twin.camera.render_frame draws them
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(LAYOUT.dictionary_id))
    corners, ids, _ = det.detectMarkers(img)
    assert sorted(ids.ravel().tolist()) == [m.id for m in LAYOUT.markers]
    floor = LAYOUT.corners()
    for c, i in zip(corners, ids.ravel(), strict=True):
        np.testing.assert_allclose(c.reshape(4, 2), cam.project(floor[int(i)]), atol=1.0)  # pixel-level detector


def test_board_poses_are_spread_and_in_view():
    cam = CameraModel()
    poses = board_poses(cam, CHARUCO, 12, np.random.default_rng(5))
    assert len(poses) == 12
    centres, tilts = [], []
    for R, t in poses:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        p = CHARUCO.outline() @ R.T + t
        px, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K(), cam.dist())
        px = px.reshape(-1, 2)
        assert np.all(p[:, 2] > 0) and np.all(px > 0) and np.all(px < [cam.width, cam.height])
        centres.append(px.mean(axis=0))
        ray = t + R @ [CHARUCO.cols * CHARUCO.square / 2, CHARUCO.rows * CHARUCO.square / 2, 0]
        tilts.append(math.degrees(math.acos(abs(R[:, 2] @ ray) / np.linalg.norm(ray))))
    c = np.array(centres)
    for corner in ([0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height]):  # a board near each corner
        assert np.min(np.linalg.norm(c - corner, axis=1)) < 0.3 * cam.width
    assert 15 <= min(tilts) and max(tilts) <= 41


# ---------------------------------------------------------------------- recovery


def test_intrinsics_are_recovered(calibrated):
    true, images, intr, _, _ = calibrated
    assert len(intr.used) >= N_VIEWS - 1  # a view may show too little of the board to be used
    assert intr.rms_px < 0.15  # measured 0.05–0.07 px
    assert intr.invertible == 1.0 and intr.coverage > 0.55  # measured coverage 0.64–0.78
    # fx, fy within 0.5 % (measured ≤ 0.16 %), principal point within 2 px (measured ≤ 0.28 px)
    assert intr.K[0, 0] == pytest.approx(true.fx, rel=5e-3) and intr.K[1, 1] == pytest.approx(true.fy, rel=5e-3)
    assert abs(intr.K[0, 2] - true.cx) < 2.0 and abs(intr.K[1, 2] - true.cy) < 2.0
    assert intr.K[0, 1] == 0.0
    # the model as a whole: the same ray lands within MAX_ROOM_PX, rms 1 px, over the room's floor and robot
    # tops in view (compared this way because the k's trade off against fx and against each other)
    e = intrinsics_difference_px(true.K(), true.dist(), intr.K, intr.dist, room_pixels(true))
    assert e.max() < MAX_ROOM_PX and math.sqrt(np.mean(e ** 2)) < 1.0
    # the fit's own 1σ is a lower bound on the error: the errors stay within 5σ
    assert abs(intr.K[0, 0] - true.fx) < 5 * intr.std["fx"] and abs(intr.K[0, 2] - true.cx) < 5 * intr.std["cx"]


def test_floor_pose_is_recovered(calibrated):
    true, _, _, _, floor = calibrated
    cam = floor.camera
    assert floor.marker_ids == tuple(m.id for m in LAYOUT.markers) and not floor.missing_ids
    assert floor.rms_px < 1.0  # measured 0.22–0.40 px
    # mount within 1 cm per axis (measured ≤ 2.1 mm in x, y and ≤ 5.2 mm in height, which is the focal
    # length's relative error × the height)
    np.testing.assert_allclose(cam.center(), true.center(), rtol=0, atol=0.01)
    # angles within 0.1° (measured ≤ 0.027°)
    for k in ("yaw", "tilt", "roll"):
        assert abs(math.degrees(getattr(cam, k) - getattr(true, k))) < 0.1, k
    assert cam.calibration_id == "test" and (cam.width, cam.height) == (true.width, true.height)


def test_localiser_meets_its_bound_with_the_recovered_calibration(calibrated):
    true, _, _, _, floor = calibrated
    loc = Localiser(floor.camera, 0.20, MARKER_HEIGHT)
    rng = np.random.default_rng(77)
    errs = []
    while len(errs) < 20:
        pose = (rng.uniform(1.0, 7.0), rng.uniform(1.0, 5.0), rng.uniform(-np.pi, np.pi))
        corners = marker_corners_body(0.20) @ np.array([[math.cos(pose[2]), math.sin(pose[2])],
                                                        [-math.sin(pose[2]), math.cos(pose[2])]]) + pose[:2]
        px = true.project(np.column_stack([corners, np.full(4, MARKER_HEIGHT)]))
        if np.any(px < 10) or np.any(px > [true.width - 11, true.height - 11]):
            continue  # the marker leaves the view (the perturbed camera is lower and sees less): not the test
        est = loc.locate(render_frame(true, None, pose, rng))
        assert est is not None, loc.last_status
        errs.append((math.hypot(est.x - pose[0], est.y - pose[1]), abs(float(wrap(est.theta - pose[2])))))
    e = np.array(errs)
    med_p, med_t = np.median(e[:, 0]), math.degrees(np.median(e[:, 1]))
    assert med_p < 0.01 and med_t < 0.5  # the bound: 1 cm, 0.5° (median)
    # regression bounds, ~3x the worst medians measured over seeds 10–29 (1.34 mm, 0.071°)
    assert med_p < 4e-3 and med_t < 0.2
    assert e[:, 0].max() < 0.01 and math.degrees(e[:, 1].max()) < 1.0  # measured max ≤ 2.4 mm, 0.32°


def test_chessboard_intrinsics():
    true = PERTURBED
    rng = np.random.default_rng(4)
    images = [render_board(true, CHESS, R, t, rng) for R, t in board_poses(true, CHESS, 8, rng)]
    intr = calibrate_intrinsics(images, CHESS)
    assert len(intr.used) == 8 and intr.rms_px < 0.15  # measured 0.04–0.05 px
    # fx within 0.5 % (measured ≤ 0.055 %), cx within 2 px (measured ≤ 0.2 px)
    assert intr.K[0, 0] == pytest.approx(true.fx, rel=5e-3) and abs(intr.K[0, 2] - true.cx) < 2.0
    e = intrinsics_difference_px(true.K(), true.dist(), intr.K, intr.dist, room_pixels(true))
    assert e.max() < MAX_ROOM_PX and math.sqrt(np.mean(e ** 2)) < 1.0


def test_a_moved_marker_is_dropped(calibrated):
    true, _, intr, floor_img, _ = calibrated
    moved = FloorLayout(LAYOUT.dictionary, LAYOUT.size,
                        tuple(FloorMarker(m.id, m.x + (0.25 if m.id == 24 else 0.0), m.y) for m in LAYOUT.markers))
    res = calibrate_floor(floor_img, moved, intr.K, intr.dist)
    assert 24 not in res.marker_ids and [i for i, _ in res.rejected] == [24]
    np.testing.assert_allclose(res.camera.center(), true.center(), atol=0.01)


def test_too_few_views_or_markers():
    blank = np.full((720, 1280), 128, np.uint8)
    with pytest.raises(CalibrationError, match="found in 0 of 6 images, need at least 5"):
        calibrate_intrinsics([blank] * 6, CHARUCO)
    with pytest.raises(CalibrationError, match="found 0 of the layout's 8 floor markers"):
        calibrate_floor(blank, LAYOUT, CameraModel().K(), CameraModel().dist())
    with pytest.raises(CalibrationError, match="no skew"):
        calibrate_floor(blank, LAYOUT, [[320, 1, 640], [0, 320, 360], [0, 0, 1]], np.zeros(5))
    with pytest.raises(CalibrationError, match="uint8"):
        calibrate_intrinsics([blank.astype(float)], CHARUCO)


def test_perturbed_cameras_are_invertible_and_see_the_room():
    for seed in range(3):
        cam = perturbed_camera(np.random.default_rng(seed))
        assert cam != CameraModel() and invertible_fraction(cam.K(), cam.dist(), cam.width, cam.height) == 1.0
    # a distortion that folds over inside the image is caught
    folded = CameraModel(fx=335, fy=331, cx=630, cy=370, k1=-0.06, k2=0.01, k3=-0.001)
    assert invertible_fraction(folded.K(), folded.dist(), folded.width, folded.height) < 1.0


# ---------------------------------------------------------------------- the calibration file


def test_file_round_trip_is_exact(tmp_path, calibrated):
    recovered = calibrated[4].camera
    for cam in (CameraModel(), PERTURBED, recovered):
        p = save_calibration(cam, tmp_path / "cal.toml", meta={"rms_px": 0.0123456789, "ids": [20, 21],
                                                              "note": 'a "quoted" — line\nbreak', "ok": True})
        assert load_calibration(p) == cam
        assert load_quality(p) == {"rms_px": 0.0123456789, "ids": [20, 21], "note": 'a "quoted" — line\nbreak',
                                   "ok": True}
    p = save_calibration(PERTURBED, tmp_path / "intr.toml", mount=False)
    with pytest.raises(CalibrationError, match="no \\[mount\\] table"):
        load_calibration(p)
    intr = load_intrinsics(p)
    assert CameraModel.from_extrinsics(*PERTURBED.extrinsics(), **intr).project(ROOM) == pytest.approx(
        PERTURBED.project(ROOM), abs=1e-9)
    assert not list(tmp_path.glob("*.tmp"))


def test_deploy_files():
    assert load_calibration(DEPLOY_DIR / "camera" / "roof_camera.toml") == CameraModel()
    assert len(LAYOUT.markers) == 8 and LAYOUT.size == 0.30 and LAYOUT.dictionary == "DICT_4X4_50"
    assert 7 not in [m.id for m in LAYOUT.markers]  # the robot's marker
    for cam in CAMERAS.values():
        px = cam.project(np.vstack(list(LAYOUT.corners().values())))
        assert np.all(px > 20) and np.all(px < [cam.width - 20, cam.height - 20])
        xy = np.array([[m.x, m.y] for m in LAYOUT.markers])
        assert np.all(xy > 0.5) and np.all(xy < [7.5, 5.5])


GOOD = format_calibration(CameraModel())


@pytest.mark.parametrize(("text", "match"), [
    ("version = 1\n[camera\n", "invalid TOML"),
    (GOOD.replace("version = 1", "version = 2"), "unsupported version 2"),
    (GOOD.replace("version = 1\n", ""), "missing key version"),
    (GOOD.replace("fy = 320.0", "fy = 320.0\nfz = 1.0"), "unknown key camera.fz"),
    (GOOD.replace("fy = 320.0\n", ""), "missing key camera.fy"),
    (GOOD.replace("roll = 0.0\n", ""), "missing key mount.roll"),
    (GOOD.replace("fx = 320.0", "fx = nan"), "camera.fx must be finite"),
    (GOOD.replace("height = 3.0", "height = inf"), "mount.height must be finite"),
    (GOOD.replace("fx = 320.0", 'fx = "320"'), "camera.fx must be a number"),
    (GOOD.replace("width = 1280", "width = 1280.0"), "camera.width must be an integer"),
    (GOOD.replace("dist = [-0.045, 0.006, 0.0004, -0.0003, -0.0004]", "dist = [0.1, 0.2]"), "5 numbers"),
    (GOOD.replace("fx = 320.0", "fx = -320.0"), "focal lengths must be positive"),
    (GOOD.replace("\n[mount]\n", "\n[mount]\nz = 1.0\n"), "unknown key mount.z"),
    (GOOD + "\n[extra]\n", "unknown key extra"),
])
def test_bad_calibration_files(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        load_calibration(p)


def test_bad_layout_files_and_missing_files(tmp_path):
    with pytest.raises(CalibrationError, match="file not found"):
        load_calibration(tmp_path / "nope.toml")
    text = MARKERS_FILE.read_text()
    for bad, match in [(text.replace("id = 21", "id = 20"), "must be distinct"),
                       (text.replace('"DICT_4X4_50"', '"DICT_9X9"'), "unknown ArUco dictionary"),
                       (text.replace("id = 21", "id = 99"), "not in DICT_4X4_50"),
                       (text.replace("x = 4.0", "x = nan", 1), "must be finite"),
                       (text.replace("theta = 0.0", "heading = 0.0", 1), "unknown key marker\\[0\\].heading"),
                       (text.replace("size = 0.30", "size = -0.3"), "marker size must be positive")]:
        p = tmp_path / "layout.toml"
        p.write_text(bad)
        with pytest.raises(CalibrationError, match=match):
            load_floor_layout(p)


# ---------------------------------------------------------------------- the CLI


def run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        service_main(cli.main, argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.mark.parametrize("calibrated", ["perturbed"], indirect=True)
def test_cli_calibrates_from_files(tmp_path, capsys, calibrated):
    true, images, _, floor_img, floor = calibrated
    paths = []
    for k, img in enumerate(images):
        paths.append(str(tmp_path / f"b{k:02d}.png"))
        cv2.imwrite(paths[-1], img)
    cv2.imwrite(str(tmp_path / "floor.png"), floor_img)
    intr, cal = tmp_path / "intr.toml", tmp_path / "cal.toml"
    code, out, err = run(["intrinsics", "--board", "charuco", "--id", "roof-1", "--out", str(intr), *paths], capsys)
    assert code == 0, err
    assert f"intrinsics from {N_VIEWS} of {N_VIEWS} images" in out and "wrote" in out
    code, out, err = run(["floor", "--intrinsics", str(intr), "--markers", str(MARKERS_FILE), "--out", str(cal),
                          str(tmp_path / "floor.png")], capsys)
    assert code == 0, err
    assert "floor pose from 8 of 8 markers" in out
    got = load_calibration(cal)
    assert got.calibration_id == "roof-1"
    np.testing.assert_allclose(got.center(), floor.camera.center(), atol=1e-9)  # the same as the core's
    q = load_quality(cal)
    assert q["step"] == "floor" and q["intrinsics_views_used"] == N_VIEWS and q["floor_markers_used"] == 8
    # no board in the images: the calibration fails, exit 1
    blank = str(tmp_path / "blank.png")
    cv2.imwrite(blank, np.full((720, 1280), 128, np.uint8))
    code, _, err = run(["intrinsics", "--board", "charuco", *[blank] * 5], capsys)
    assert code == 1 and "found in 0 of 5 images" in err


def test_cli_bad_arguments_exit_2(tmp_path, capsys):
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    cal = save_calibration(CameraModel(), tmp_path / "cal.toml")
    cases = [
        ([], "required"),
        (["intrinsics", "a.png"], "--board"),
        (["intrinsics", "--board", "charuco", str(tmp_path / "missing.png")], "image not found"),
        (["intrinsics", "--board", "charuco", str(text)], "cannot read"),
        (["intrinsics", "--board", "charuco", "--cols", "2", str(text)], "at least 3 × 3"),
        (["intrinsics", "--board", "charuco", "--dictionary", "DICT_NOPE", str(text)], "unknown ArUco dictionary"),
        (["intrinsics", "--board", "charuco", "--fps", "0", str(text)], "--fps"),
        (["floor", "--intrinsics", str(tmp_path / "none.toml"), str(text)], "file not found"),
        (["floor", "--intrinsics", str(cal), "--markers", str(cal), str(text)], "unknown key camera"),
        (["floor", "--intrinsics", str(cal), str(text)], "cannot read"),
        (["demo", "--views", "2"], "--views"),
        (["bogus"], "invalid choice"),
    ]
    for argv, match in cases:
        code, out, err = run(argv, capsys)
        assert code == 2, (argv, err)
        assert match in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert "calibrate" in VERBS and VERBS["calibrate"][0] == "services.calibrate.cli"


def test_cli_demo(tmp_path, capsys):
    code, out, err = run(["demo", "--out", str(tmp_path), "--perturb", "--seed", "3", "--views", "8",
                          "--frames", "3"], capsys)
    assert code == 0, err
    assert "recovered against true" in out and "localiser with the recovered calibration" in out
    assert len(list((tmp_path / "boards").glob("*.png"))) == 8 and (tmp_path / "floor.png").is_file()
    cam = load_calibration(tmp_path / "roof_camera.toml")
    true = perturbed_camera(np.random.default_rng(3))
    np.testing.assert_allclose(cam.center(), true.center(), atol=0.02)  # 8 views: a looser bound
