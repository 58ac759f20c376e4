"""Pure core of `cushion calibrate` (issue 6): camera intrinsics from board images, the floor pose from
markers at known floor positions. numpy and cv2 only, no I/O: images come in as arrays, results go out as
dataclasses and a `services.vision.camera.CameraModel`.

Intrinsics (`calibrate_intrinsics`)
-----------------------------------
Each image is searched for the board: a chessboard with `cv2.findChessboardCornersSB` (the sector-based
detector; flags NORMALIZE_IMAGE | EXHAUSTIVE | ACCURACY), a ChArUco board with `cv2.aruco.CharucoDetector`
(its markers located first, then the chessboard corners between them, each identified by id, so a partly
hidden board still counts); the corners are then refined with `cv2.cornerSubPix` in windows scaled to each
corner's square (`detect_board`). An image is used if it shows at least
`min_corners` corners not all on one line. `cv2.calibrateCameraExtended` then fits fx, fy, cx, cy and OpenCV's
5-coefficient distortion (k1, k2, p1, p2, k3; no skew, no rational or thin-prism terms: the model
`services.vision.camera.CameraModel` uses) to all views. A view whose reprojection rms is both above `outlier_px` and
3 × the median is dropped once and the fit repeated (a misdetected board, a board that bent).

What the result is worth: the rms reprojection error (px) says how well the model explains the corners, not
how well it extrapolates. `coverage` is the fraction of an 8 × 8 grid over the image that holds a corner;
distortion is only known where corners were, so aim for boards in every part of the image, the corners
included (coverage ≥ 0.6 or so).

Floor pose (`calibrate_floor`)
------------------------------
The floor markers are found with `cv2.aruco.ArucoDetector` (corners refined with `CORNER_REFINE_SUBPIX`,
a 3 px half-window so the refinement stays inside a marker cell of ≈ 5 px) and matched by id to the
layout's known floor corners (z = 0). `cv2.solvePnP` (`SOLVEPNP_IPPE`, planar points) on all matched corners
with the calibrated K and distortion, then `cv2.solvePnPRefineLM`, gives the floor → camera (R, t). While a
marker's reprojection rms is above `outlier_px`, the marker whose omission lets the others fit best is
dropped (one that was moved, or is not where the layout says). `CameraModel.from_extrinsics` turns (R, t)
into mount x, y, height, yaw, tilt, roll.

Errors: `CalibrationError` (a ValueError) for images that do not allow a calibration (too few views with the
board, too few floor markers, an unrepresentable pose) and for inputs of the wrong type or shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.boards import BoardSpec, FloorLayout
from services.vision.calibration import CalibrationError
from services.vision.camera import UNDISTORT_CRITERIA, CameraError, CameraModel

__all__ = [
    "CalibrationError",
    "FloorResult",
    "IntrinsicsResult",
    "calibrate_floor",
    "calibrate_intrinsics",
    "detect_board",
    "detect_floor_markers",
    "intrinsics_difference_px",
    "invertible_fraction",
    "perturbed_camera",
]

_CB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
_COVERAGE_GRID = 8
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-4)


@dataclass(frozen=True)
class IntrinsicsResult:
    """Intrinsics fitted to board views.

    width, height : image size (px). K : 3 × 3 (px). dist : (k1, k2, p1, p2, k3).
    rms_px : rms reprojection error over every corner of the views used (px).
    per_view_rms_px : rms per used view (px), in the order of `used`.
    used : indices (into the input images) of the views in the fit. rejected : (index, reason) of the others.
    n_points : corners in the fit. coverage : fraction of an 8 × 8 image grid with at least one corner.
    std : OpenCV's standard deviations of fx, fy, cx, cy (px) and k1, k2, p1, p2, k3, from the fit's
        residuals (they assume independent corner noise: a lower bound on the real error).
    invertible : fraction of a 33 × 19 grid of pixels over the whole image (borders included) that the fitted
        model maps to a ray and back to within 0.01 px; below 1 the distortion polynomial folds over inside
        the image (typically in corners no board reached) and rays there are wrong.
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    used: tuple[int, ...]
    rejected: tuple[tuple[int, str], ...]
    n_points: int
    coverage: float
    std: dict
    invertible: float

    def intrinsics(self, *, calibration_id: str = "calibrated", fps: float = 30.0) -> dict:
        """The intrinsic fields of a `CameraModel` (keyword arguments, e.g. for `CameraModel.from_extrinsics`)."""
        k1, k2, p1, p2, k3 = (float(v) for v in self.dist)
        return dict(width=self.width, height=self.height, fx=float(self.K[0, 0]), fy=float(self.K[1, 1]),
                    cx=float(self.K[0, 2]), cy=float(self.K[1, 2]), k1=k1, k2=k2, p1=p1, p2=p2, k3=k3,
                    fps=float(fps), calibration_id=calibration_id)

    def quality(self) -> dict:
        """Figures for the calibration file's [quality] table."""
        return {"intrinsics_rms_px": self.rms_px, "intrinsics_views_used": len(self.used),
                "intrinsics_views_rejected": len(self.rejected), "intrinsics_points": self.n_points,
                "intrinsics_coverage": self.coverage, "intrinsics_invertible": self.invertible,
                **{f"std_{k}": v for k, v in self.std.items()}}


@dataclass(frozen=True)
class FloorResult:
    """The camera's floor pose from floor markers, with the intrinsics it was solved with.

    camera : the full calibration (intrinsics + mount). rms_px : reprojection rms over the corners used (px).
    max_px : the largest corner reprojection error (px). marker_ids : markers used.
    rejected : (id, reason) of markers seen but not used. missing_ids : layout markers not seen.
    per_marker_rms_px : rms per used marker (px), in the order of `marker_ids`.
    """

    camera: CameraModel
    rms_px: float
    max_px: float
    marker_ids: tuple[int, ...]
    rejected: tuple[tuple[int, str], ...]
    missing_ids: tuple[int, ...]
    per_marker_rms_px: tuple[float, ...]

    def quality(self) -> dict:
        """Figures for the calibration file's [quality] table."""
        return {"floor_rms_px": self.rms_px, "floor_max_px": self.max_px, "floor_markers_used": len(self.marker_ids),
                "floor_marker_ids": list(self.marker_ids), "floor_markers_missing": list(self.missing_ids)}


def _gray(image, what: str) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise CalibrationError(f"{what} must be a uint8 numpy array")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise CalibrationError(f"{what} must have shape (H, W) or (H, W, 3), got {image.shape}")
    return image


# ---------------------------------------------------------------------- intrinsics


def _refine_corners(gray: np.ndarray, pts: np.ndarray, frac: float, min_half: int) -> np.ndarray:
    """`cv2.cornerSubPix` on each corner with a window scaled to its own square: half-size round(frac × the
    distance to its nearest neighbour corner) px, at most 10; a corner whose window would be below `min_half`
    keeps its position."""
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    np.fill_diagonal(d, np.inf)
    half = np.minimum(np.rint(frac * d.min(axis=1)), 10)
    out = pts.copy()
    for w in np.unique(half[half >= min_half]).astype(int):
        sel = half == w
        c = pts[sel].reshape(-1, 1, 2).astype(np.float32)
        out[sel] = cv2.cornerSubPix(gray, c, (w, w), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    return out


def detect_board(gray: np.ndarray, board: BoardSpec) -> tuple[np.ndarray, np.ndarray] | str:
    """(object points (N, 3) m, image points (N, 2) px) of the board's inner corners found in `gray`, or the
    reason (a short string) they were not.

    Each detector's corners are refined by `cv2.cornerSubPix` with a window scaled to the corner's square
    (half-size a quarter of the corner spacing for a chessboard; for ChArUco half the gap between the corner
    and the markers, and only where that is ≥ 3 px, since the markers' bits bias a larger window). On
    rendered boards this halves the chessboard detector's corner error on small, oblique squares (mean rms
    0.11 → 0.05 px, worst view 0.25 → 0.07 px at noise σ = 2 grey levels).
    """
    if board.kind == "chessboard":
        found, corners = cv2.findChessboardCornersSB(gray, board.pattern_size, flags=_CB_FLAGS)
        if not found or corners is None:
            return f"no {board.pattern_size[0]} × {board.pattern_size[1]} chessboard found"
        return board.object_points(), _refine_corners(gray, corners.reshape(-1, 2).astype(np.float64), 0.25, 2)
    cb = board.cv_board()
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) == 0:
        n = 0 if marker_ids is None else len(marker_ids)
        return f"no ChArUco corners found ({n} markers of the board)"
    ids = ids.ravel().astype(int)
    if cb.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return f"the {len(ids)} ChArUco corners found lie on one line"
    pts = corners.reshape(-1, 2).astype(np.float64)
    if len(pts) >= 2:
        pts = _refine_corners(gray, pts, (1 - board.marker / board.square) / 4, 3)
    return board.object_points()[ids], pts


def _coverage(points: list[np.ndarray], width: int, height: int) -> float:
    p = np.vstack(points)
    gx = np.clip((p[:, 0] * _COVERAGE_GRID / width).astype(int), 0, _COVERAGE_GRID - 1)
    gy = np.clip((p[:, 1] * _COVERAGE_GRID / height).astype(int), 0, _COVERAGE_GRID - 1)
    return len(set(zip(gx.tolist(), gy.tolist(), strict=True))) / _COVERAGE_GRID ** 2


def image_grid(width: int, height: int) -> np.ndarray:
    """A 33 × 19 grid of pixels (N, 2) over the whole image, borders included."""
    uu, vv = np.meshgrid(np.linspace(0, width - 1, 33), np.linspace(0, height - 1, 19))
    return np.column_stack([uu.ravel(), vv.ravel()])


def invertible_fraction(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> float:
    """Fraction of `image_grid` that `cv2.undistortPoints` then `cv2.projectPoints` with (K, dist) bring back
    to within 0.01 px: where the model has a ray per pixel."""
    return float(np.mean(intrinsics_difference_px(K, dist, K, dist, image_grid(width, height)) < 0.01))


def intrinsics_difference_px(true_K, true_dist, K, dist, pixels) -> np.ndarray:
    """Per pixel (N,) distance (px) between `pixels` (N, 2) and where (K, dist) project the rays that
    (true_K, true_dist) give them: how far apart two intrinsic models put the same ray. This compares the
    models as a whole; fx, cx and the k's trade off against each other, so their raw differences do not."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    n = cv2.undistortPoints(px.reshape(-1, 1, 2), np.asarray(true_K, float), np.asarray(true_dist, float),
                            criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
    q, _ = cv2.projectPoints(np.column_stack([n, np.ones(len(n))]), np.zeros(3), np.zeros(3),
                             np.asarray(K, float), np.asarray(dist, float))
    return np.linalg.norm(q.reshape(-1, 2) - px, axis=1)


def perturbed_camera(rng: np.random.Generator, base: CameraModel | None = None, *,
                     calibration_id: str = "twin-perturbed") -> CameraModel:
    """A random camera near `base` (default `CameraModel()`) for testing a calibration on other parameters:
    fx, fy ± 6 %, cx, cy ± 15 px, k1 ± 0.01, k2 ± 0.002, p1, p2 ± 0.0008, k3 ± 0.0002, height ± 0.3 m,
    x, y ± 0.2 m, yaw ± 0.1 rad, tilt and roll ± 0.04 rad; redrawn until its model is invertible over the
    whole image (`invertible_fraction` = 1) and the floor of an 8 × 6 m room is inside the image."""
    base = CameraModel() if base is None else base
    u = lambda a: float(rng.uniform(-a, a))  # noqa: E731
    room = np.array([[x, y, 0.0] for x in np.linspace(0.5, 7.5, 8) for y in np.linspace(0.5, 5.5, 6)])
    for _ in range(200):
        f = base.fx * (1 + u(0.06))
        cam = CameraModel(
            width=base.width, height=base.height, fx=f, fy=f * (1 + u(0.01)), cx=base.cx + u(15), cy=base.cy + u(15),
            k1=base.k1 + u(0.01), k2=base.k2 + u(0.002), p1=base.p1 + u(0.0008), p2=base.p2 + u(0.0008),
            k3=base.k3 + u(0.0002), mount_height=base.mount_height + u(0.3), mount_x=base.mount_x + u(0.2),
            mount_y=base.mount_y + u(0.2), yaw=base.yaw + u(0.1), tilt=base.tilt + u(0.04), roll=base.roll + u(0.04),
            fps=base.fps, calibration_id=calibration_id)
        if invertible_fraction(cam.K(), cam.dist(), cam.width, cam.height) < 1.0:
            continue
        px = cam.project(room)
        if np.all(px >= 20) and np.all(px[:, 0] <= cam.width - 21) and np.all(px[:, 1] <= cam.height - 21):
            return cam
    raise CalibrationError("could not draw a perturbed camera that sees the room in 200 tries")


def calibrate_intrinsics(images, board: BoardSpec, *, min_views: int = 5, min_corners: int = 8,
                         outlier_px: float = 1.0) -> IntrinsicsResult:
    """Intrinsics (K, 5 distortion coefficients) from images (uint8, grey or BGR, all one size) of `board`.

    min_views : views with the board needed (CalibrationError below). min_corners : corners a view needs.
    outlier_px : a view's rms above this and 3 × the median is dropped once and the fit repeated (px).
    """
    if not isinstance(board, BoardSpec):
        raise CalibrationError(f"board must be a services.vision.boards.BoardSpec, got {type(board).__name__}")
    images = list(images)
    if not images:
        raise CalibrationError("no images to calibrate from")
    size = None
    obj, img, used, rejected = [], [], [], []
    for i, image in enumerate(images):
        gray = _gray(image, f"image {i}")
        if size is None:
            size = gray.shape
        elif gray.shape != size:
            rejected.append((i, f"size {gray.shape[1]}×{gray.shape[0]} differs from the first image's "
                                f"{size[1]}×{size[0]}"))
            continue
        found = detect_board(gray, board)
        if isinstance(found, str):
            rejected.append((i, found))
            continue
        o, p = found
        if len(p) < min_corners:
            rejected.append((i, f"only {len(p)} corners (need {min_corners})"))
            continue
        obj.append(o.astype(np.float32))
        img.append(p.astype(np.float32).reshape(-1, 1, 2))
        used.append(i)
    if len(used) < min_views:
        why = "; ".join(f"image {i}: {r}" for i, r in rejected[:5]) + (" …" if len(rejected) > 5 else "")
        raise CalibrationError(f"the board was found in {len(used)} of {len(images)} images, need at least "
                               f"{min_views}" + (f" ({why})" if why else ""))
    height, width = size
    for attempt in range(2):
        rms, K, dist, _, _, std, _, per_view = cv2.calibrateCameraExtended(
            obj, img, (width, height), None, None, flags=0, criteria=_CALIB_CRITERIA)
        per_view = per_view.ravel()
        med = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        if attempt or per_view[worst] <= max(outlier_px, 3 * med) or len(used) <= min_views:
            break
        rejected.append((used[worst], f"reprojection rms {per_view[worst]:.2f} px (median {med:.2f} px)"))
        del obj[worst], img[worst], used[worst]
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError("the intrinsics fit did not converge (non-finite or negative focal length)")
    pts = [p.reshape(-1, 2) for p in img]
    K, dist = np.array(K, dtype=float), np.array(dist, dtype=float).ravel()[:5]
    std = dict(zip(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"), (float(v) for v in std.ravel()[:9]),
                   strict=True))
    return IntrinsicsResult(width=int(width), height=int(height), K=K, dist=dist, rms_px=float(rms),
                            per_view_rms_px=tuple(float(v) for v in per_view), used=tuple(used),
                            rejected=tuple(sorted(rejected)), n_points=int(sum(len(p) for p in pts)),
                            coverage=_coverage(pts, width, height), std=std,
                            invertible=invertible_fraction(K, dist, int(width), int(height)))


# ---------------------------------------------------------------------- floor pose


def detect_floor_markers(gray: np.ndarray, layout: FloorLayout) -> tuple[dict[int, np.ndarray], list[tuple[int, str]]]:
    """Marker id → its (4, 2) corners (px, TL TR BR BL) for the layout's markers seen once in `gray`;
    plus (id, reason) for markers seen but unusable (not in the layout, seen twice)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(layout.dictionary_id), params)
    corners, ids, _ = det.detectMarkers(gray)
    known = {m.id for m in layout.markers}
    found: dict[int, np.ndarray] = {}
    rejected: list[tuple[int, str]] = []
    if ids is None:
        return found, rejected
    ids = [int(i) for i in ids.ravel()]
    for c, i in zip(corners, ids, strict=True):
        if i not in known:
            if (i, "not in the layout") not in rejected:
                rejected.append((i, "not in the layout"))
        elif ids.count(i) > 1:
            if (i, "seen more than once") not in rejected:
                rejected.append((i, "seen more than once"))
        else:
            found[i] = c.reshape(4, 2).astype(np.float64)
    return found, rejected


def _solve_pose(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray):
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("solvePnP found no floor pose for the markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec,
                                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    px, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    err = np.linalg.norm(px.reshape(-1, 2) - img, axis=1)
    return rvec, tvec.ravel(), err


def calibrate_floor(image, layout: FloorLayout, K, dist, *, calibration_id: str = "calibrated", fps: float = 30.0,
                    min_markers: int = 3, outlier_px: float = 1.5) -> FloorResult:
    """The camera's pose over the floor from one image of `layout`'s floor markers, with intrinsics K, dist.

    min_markers : layout markers that must be found (CalibrationError below; 3 spread markers fix the pose).
    outlier_px : while some marker's rms is above this (px), the marker whose omission leaves the best fit of
        the others (rms ≤ outlier_px) is dropped, down to min_markers, if it is clearly off under that fit
        (rms above 2 × outlier_px and 4 × the others').
    calibration_id, fps : carried into the resulting CameraModel.
    """
    if not isinstance(layout, FloorLayout):
        raise CalibrationError(f"layout must be a services.vision.boards.FloorLayout, got {type(layout).__name__}")
    gray = _gray(image, "the floor image")
    K = np.asarray(K, dtype=float)
    dist = np.asarray(dist, dtype=float).ravel()
    if K.shape != (3, 3) or dist.shape != (5,) or not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
        raise CalibrationError("K must be a finite 3 × 3 matrix and dist 5 finite coefficients (k1, k2, p1, p2, k3)")
    if abs(K[0, 1]) > 1e-9 * K[0, 0] or np.any(K[2] != [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise CalibrationError("K must have the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    found, rejected = detect_floor_markers(gray, layout)
    if len(found) < min_markers:
        raise CalibrationError(f"found {len(found)} of the layout's {len(layout.markers)} floor markers "
                               f"({sorted(found) or 'none'}), need at least {min_markers}")
    floor = layout.corners()

    def solve(use):
        rvec, tvec, err = _solve_pose(np.vstack([floor[i] for i in use]), np.vstack([found[i] for i in use]), K, dist)
        return rvec, tvec, err, np.sqrt(np.mean(err.reshape(-1, 4) ** 2, axis=1))

    ids = sorted(found)
    rvec, tvec, err, per = solve(ids)
    # A marker that is not where the layout says pulls the least-squares pose towards it, spreading its error
    # over the others; so find it by leaving each marker out in turn and keeping the fit that explains the
    # rest best, as long as some marker is off by more than outlier_px and enough markers remain.
    while per.max() > outlier_px and len(ids) > min_markers:
        trials = [(float(np.sqrt(np.mean(t[2] ** 2))), i, t) for i in ids
                  for t in [solve([j for j in ids if j != i])]]
        rms_rest, drop, fit = min(trials, key=lambda x: x[0])
        if rms_rest > outlier_px:
            break  # no single marker explains the misfit: keep them all and report it
        px, _ = cv2.projectPoints(floor[drop], fit[0], fit[1], K, dist)
        off = float(np.sqrt(np.mean(np.sum((px.reshape(-1, 2) - found[drop]) ** 2, axis=1))))
        if off < max(2 * outlier_px, 4 * rms_rest):
            break  # not clearly off: a poorer fit overall (intrinsics?), not one misplaced marker
        rejected.append((drop, f"reprojection rms {off:.2f} px against the other markers' pose: "
                               "not where the layout says?"))
        ids.remove(drop)
        rvec, tvec, err, per = fit
    R, _ = cv2.Rodrigues(rvec)
    intr = dict(width=gray.shape[1], height=gray.shape[0], fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                cy=float(K[1, 2]), k1=float(dist[0]), k2=float(dist[1]), p1=float(dist[2]), p2=float(dist[3]),
                k3=float(dist[4]), fps=float(fps), calibration_id=calibration_id)
    try:
        camera = CameraModel.from_extrinsics(R, tvec, **intr)
    except CameraError as exc:
        raise CalibrationError(f"the floor pose is not a roof camera looking down: {exc}") from None
    return FloorResult(camera=camera, rms_px=float(math.sqrt(np.mean(err ** 2))), max_px=float(err.max()),
                       marker_ids=tuple(ids), rejected=tuple(sorted(rejected)),
                       missing_ids=tuple(sorted({m.id for m in layout.markers} - set(found))),
                       per_marker_rms_px=tuple(float(v) for v in per))
