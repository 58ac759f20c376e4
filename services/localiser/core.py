"""Pure core of the camera localiser: ArUco marker on the robot → floor pose (x, y, θ) with an uncertainty.

Pipeline (`Localiser.locate`)
-----------------------------
1. `cv2.aruco.ArucoDetector` finds the marker; corners come sub-pixel refined
   (`CORNER_REFINE_SUBPIX`) in the order top-left, top-right, bottom-right, bottom-left. Tracking
   (`track`, default on): after a located frame the detector first searches only a window around the
   last corners (`_search_window`, ~1/50 of a 1280 × 720 frame: ~0.2 instead of ~2 ms), and the whole frame
   only when the marker is not there exactly once. The poses are those of whole-frame detection to
   ~2e-5 m (the accuracy over a 300-frame path is unchanged to 0.1 µm rms). What the window cannot see: a
   second marker with the robot's id elsewhere in the frame ("implausible" on the whole frame) while the
   robot's own is tracked.
2. Edge refinement: `cornerSubPix` on a marker only ~25 px wide is biased by the data bits next to the
   corner (≈ 0.2–0.5 px). So each of the four outer edges is located again from intensity profiles
   across it (the half-level crossing between the white quiet zone and the black border, sampled
   bilinearly, 1/20 px steps), the edge points are undistorted (`cv2.undistortPoints` with the camera's
   `K()` and `dist()`, iterated to 1e-12), a straight line is fitted to each side in the ideal
   normalised image (a 3D straight edge stays straight there) and the corners are the lines'
   intersections. If refinement fails (too few edge points) the detector's corners are used, undistorted.
3. Floor pose: the rays through the four corners are intersected with the plane z = marker_height (known
   extrinsics; the marker is flat on top of the robot at a known height), giving four floor points. A 2D
   rigid least-squares fit (Procrustes) of the model corners (`services.vision.camera.marker_corners_body`) to them
   gives the marker centre (x, y) and θ, the heading of the marker's x axis in the floor frame. This uses
   the known height, so it is better conditioned than a free 6-DoF `solvePnP` (IPPE_SQUARE) for a small
   marker seen from 2.4 m.
4. Plausibility: a fitted square whose residual exceeds `max_residual` (m, default 5 % of marker_size)
   is rejected ("implausible": wrong height, a misdetection, a corner bent by an occluder).

Uncertainty (documented model, not a filter)
--------------------------------------------
σ_pt (m) per floor corner = max(corner_std_px · gsd, residual σ), with gsd = (camera height − marker_height)
/ fx the ground sample distance at the marker plane (m/px) and residual σ² = Σ|rᵢ|² / (2·4 − 3) from the
rigid fit. Then std_x = std_y = σ_pt / √4 and std_θ = σ_pt / √(Σ|mᵢ|²) = σ_pt / (L √2) (rad), the
least-squares variances of a centroid and a rotation of 4 points at radius L/√2.

Errors
------
`LocaliserError` (a ValueError) only for programmer errors: an image that is not a uint8 ndarray of shape
(H, W) or (H, W, 3), or whose size does not match the calibration. Anything in the picture (no marker,
wrong id, a half-hidden marker, noise, garbage) gives None and is counted in `Localiser.counts`.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import cv2
import numpy as np

from services.common.limits import MARKER_HEIGHT
from services.vision.camera import UNDISTORT_CRITERIA, CameraModel, marker_corners_body, ray_plane_points

__all__ = ["LocaliserError", "Localiser", "PoseEstimate", "decode_jpeg", "STATUSES"]

STATUSES = ("located", "not_found", "wrong_id", "partial", "implausible", "undecodable")
TRACK_PAD_MIN_PX = 32.0
"""Tracking window (`Localiser.track`): least growth of the last corners' box each way (px)."""


class LocaliserError(ValueError):
    """A programmer error at the localiser's boundary (wrong image type or shape, bad parameters)."""


@dataclass(frozen=True)
class PoseEstimate:
    """Floor pose of the marker: x, y (m), theta (rad, in (-π, π]), their standard deviations (m, m, rad),
    the marker id and the rigid fit's rms residual on the marker plane (m)."""

    x: float
    y: float
    theta: float
    std_x: float
    std_y: float
    std_theta: float
    marker_id: int
    residual: float


def decode_jpeg(data) -> np.ndarray | None:
    """Grey uint8 image (H, W) from JPEG (or any cv2.imdecode format) bytes; None if they do not decode."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise LocaliserError(f"decode_jpeg needs bytes, got {type(data).__name__}")
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size == 0:
        return None
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return img if img is not None and img.size else None


class Localiser:
    """Marker localiser for one calibrated camera; `locate(image)` per frame (≈ 1–2 ms at 1280 × 720 tracking,
    ≈ 4 ms searching the whole frame).

    camera : the calibration (intrinsics, distortion, extrinsics), a `services.vision.camera.CameraModel`.
    marker_size : side of the marker's black square (m). marker_height : its height above the floor (m).
    dictionary : a cv2.aruco predefined dictionary id. marker_id : the robot's marker.
    corner_std_px : assumed corner noise (px) for the uncertainty floor.
    edge_margin_px : a corner closer than this to the image border is "partial" (the marker leaves the view).
    track : search a window around the last located marker first (step 1 of the module doc); `searches`
        counts the detections made in the window and on the whole frame.
    """

    def __init__(self, camera: CameraModel, marker_size: float = 0.20, marker_height: float = MARKER_HEIGHT,
                 dictionary: int = cv2.aruco.DICT_4X4_50, marker_id: int = 7, *, corner_std_px: float = 0.1,
                 edge_margin_px: float = 3.0, max_residual: float | None = None, track: bool = True):
        if not isinstance(camera, CameraModel):
            raise LocaliserError(f"camera must be a CameraModel, got {type(camera).__name__}")
        if not (marker_size > 0 and 0 <= marker_height < camera.mount_height):
            raise LocaliserError("marker size must be positive and its height between the floor and the camera")
        if corner_std_px <= 0 or edge_margin_px < 0:
            raise LocaliserError("corner_std_px must be positive and edge_margin_px non-negative")
        self.camera = camera
        self.marker_size = float(marker_size)
        self.marker_height = float(marker_height)
        self.marker_id = int(marker_id)
        self.corner_std_px = float(corner_std_px)
        self.edge_margin_px = float(edge_margin_px)
        self.max_residual = float(max_residual) if max_residual is not None else 0.05 * marker_size
        self._K, self._dist = camera.K(), camera.dist()
        # The camera is fixed: its floor rotation, centre and ground sample distance are built once, not per frame.
        self._R_cf, self._C = camera.rotation_cam_to_floor(), camera.center()
        self._gsd = (camera.mount_height - self.marker_height) / camera.fx  # m per px on the marker plane
        self._body = marker_corners_body(self.marker_size)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        aruco_dict = cv2.aruco.getPredefinedDictionary(dictionary)
        self._detector = cv2.aruco.ArucoDetector(aruco_dict, params)
        self._cells = aruco_dict.markerSize + 2
        self.counts: Counter[str] = Counter({s: 0 for s in STATUSES})
        self.last_status = ""
        self.track = bool(track)
        self._last_px: np.ndarray | None = None  # the last located frame's detector corners (4, 2), px
        self.searches = Counter(window=0, full=0)  # detections in the tracking window and on the whole frame

    # ------------------------------------------------------------------ public

    def locate_jpeg(self, data) -> PoseEstimate | None:
        """`locate` on JPEG bytes; undecodable bytes count as "undecodable" and give None."""
        img = decode_jpeg(data)
        if img is None:
            return self._fail("undecodable")
        return self.locate(img)

    def locate(self, image: np.ndarray) -> PoseEstimate | None:
        """The robot's floor pose from one frame, or None (reason in `last_status`, tallied in `counts`)."""
        gray = self._check(image)
        px = self._search_window(gray) if self.track and self._last_px is not None else None
        self._last_px = None
        if px is None:
            self.searches["full"] += 1
            corners, ids, _ = self._detector.detectMarkers(gray)
            if ids is None or len(ids) == 0:
                return self._fail("not_found")
            hits = [i for i, m in enumerate(ids.ravel()) if int(m) == self.marker_id]
            if not hits:
                return self._fail("wrong_id")
            if len(hits) > 1:
                return self._fail("implausible")
            px = corners[hits[0]].reshape(4, 2).astype(np.float64)
        m = self.edge_margin_px
        h, w = gray.shape
        if np.any(px < m) or np.any(px[:, 0] > w - 1 - m) or np.any(px[:, 1] > h - 1 - m):
            return self._fail("partial")
        norm = self._refine(gray, px)
        if norm is None:
            norm = cv2.undistortPoints(px.reshape(-1, 1, 2), self._K, self._dist,
                                       criteria=UNDISTORT_CRITERIA).reshape(4, 2)
        floor = self._plane_points(norm)
        if not np.all(np.isfinite(floor)):
            return self._fail("implausible")
        x, y, th, res = self._rigid_fit(floor)
        if res > self.max_residual:
            return self._fail("implausible")
        sigma = max(self.corner_std_px * self._gsd, res)
        self._last_px = px
        self.counts["located"] += 1
        self.last_status = "located"
        return PoseEstimate(x, y, th, sigma / 2, sigma / 2, sigma / (self.marker_size * math.sqrt(2)),
                            self.marker_id, res)

    # ------------------------------------------------------------------ steps

    def _check(self, image) -> np.ndarray:
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise LocaliserError("the image must be a uint8 numpy array")
        if image.ndim == 3 and image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if image.ndim != 2:
            raise LocaliserError(f"the image must have shape (H, W) or (H, W, 3), got {image.shape}")
        if image.shape != (self.camera.height, self.camera.width):
            raise LocaliserError(f"image {image.shape[1]}×{image.shape[0]} does not match the calibration's "
                                 f"{self.camera.width}×{self.camera.height}")
        return image

    def _search_window(self, gray: np.ndarray) -> np.ndarray | None:
        """The marker's detector corners (4, 2) (px, whole-image coordinates) found in a window around the last
        located frame's corners, or None (not there, or not exactly once): then the whole frame is searched.

        The window is the last corners' box grown by twice the marker's side (≥ `TRACK_PAD_MIN_PX`) each
        way: the robot moves a few pixels per frame, and the detector's thresholding and corner windows
        (≤ 23 px) see the same pixels as on the whole frame, so it finds the same corners (`_refine` then
        works on the whole image as before)."""
        last = self._last_px
        side = float(np.max(np.ptp(last, axis=0)))
        pad = max(2.0 * side, TRACK_PAD_MIN_PX)
        h, w = gray.shape
        u0, v0 = (max(int(math.floor(c - pad)), 0) for c in last.min(axis=0))
        u1, v1 = (int(math.ceil(c + pad)) for c in last.max(axis=0))
        u1, v1 = min(u1, w - 1), min(v1, h - 1)
        if u1 - u0 < 16 or v1 - v0 < 16:
            return None
        corners, ids, _ = self._detector.detectMarkers(gray[v0:v1 + 1, u0:u1 + 1])
        if ids is None:
            return None
        hits = [i for i, m in enumerate(ids.ravel()) if int(m) == self.marker_id]
        if len(hits) != 1:
            return None
        self.searches["window"] += 1
        return corners[hits[0]].reshape(4, 2).astype(np.float64) + (u0, v0)

    def _fail(self, status: str) -> None:
        self.counts[status] += 1
        self.last_status = status
        return None

    def _refine(self, gray: np.ndarray, px: np.ndarray) -> np.ndarray | None:
        """Corners (4, 2) in normalised ideal coordinates from lines fitted to the four outer edges."""
        side = float(np.mean(np.linalg.norm(px - np.roll(px, -1, axis=0), axis=1)))
        cell = side / self._cells
        if cell < 1.5:
            return None
        centre = px.mean(axis=0)
        t = np.linspace(0.15, 0.85, 16)
        s = np.arange(-0.45, 0.45 + 1e-9, 0.05) * cell  # offsets across the edge, outward positive (px)
        q = len(s) // 4
        a, b = px, np.roll(px, -1, axis=0)  # edge k runs from corner k to corner k + 1
        along = b - a
        normal = np.column_stack([along[:, 1], -along[:, 0]]) / np.linalg.norm(along, axis=1)[:, None]
        flip = np.sum(normal * ((a + b) / 2 - centre), axis=1) < 0
        normal[flip] = -normal[flip]
        base = a[:, None, :] + t[None, :, None] * along[:, None, :]  # (4 edges, 16 profiles, 2)
        pts = base[:, :, None, :] + s[None, None, :, None] * normal[:, None, None, :]  # (4, 16, len(s), 2)
        prof = cv2.remap(gray, pts[..., 0].reshape(64, -1).astype(np.float32),
                         pts[..., 1].reshape(64, -1).astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).astype(np.float64)  # one profile per row
        # per profile: the half level between the quiet zone (outside) and the border (inside), and its one
        # upward crossing; a profile without contrast or with several crossings is not used
        lo, hi = prof[:, :q].mean(axis=1), prof[:, -q:].mean(axis=1)
        level = (lo + hi) / 2
        cross = (prof[:, :-1] < level[:, None]) & (prof[:, 1:] >= level[:, None])
        good = (hi - lo >= 20) & (np.count_nonzero(cross, axis=1) == 1)
        counts = good.reshape(4, 16).sum(axis=1)
        if np.any(counts < 6):
            return None
        rows = np.flatnonzero(good)
        j = np.argmax(cross[rows], axis=1)
        pj, pj1 = prof[rows, j], prof[rows, j + 1]
        f = (level[rows] - pj) / (pj1 - pj)
        edge = rows // 16
        found = base.reshape(64, 2)[rows] + ((s[j] + f * (s[j + 1] - s[j]))[:, None]) * normal[edge]
        e_all = cv2.undistortPoints(found.reshape(-1, 1, 2), self._K, self._dist,
                                    criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
        lines = []
        for k in range(4):
            e = e_all[edge == k]
            c = e.mean(axis=0)
            _, _, vt = np.linalg.svd(e - c)
            n = vt[1]
            lines.append(np.array([n[0], n[1], -n @ c]))
        out = np.empty((4, 2))
        for k in range(4):  # corner k is between edge k-1 (from corner k-1) and edge k (to corner k+1)
            p = np.cross(lines[k - 1], lines[k])
            if abs(p[2]) < 1e-12:
                return None
            out[k] = p[:2] / p[2]
        return out

    def _plane_points(self, norm: np.ndarray) -> np.ndarray:
        """Floor x, y (m) on the marker plane of corners in normalised ideal coordinates (4, 2)."""
        return ray_plane_points(np.column_stack([norm, np.ones(len(norm))]) @ self._R_cf.T, self._C,
                                self.marker_height)

    def _rigid_fit(self, floor: np.ndarray) -> tuple[float, float, float, float]:
        """(x, y, θ, rms residual) of the rigid 2D fit of the model corners to the floor points (m, rad)."""
        c = floor.mean(axis=0)
        q = floor - c
        m = self._body  # already centred
        th = math.atan2(float(np.sum(m[:, 0] * q[:, 1] - m[:, 1] * q[:, 0])), float(np.sum(m * q)))
        R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        r = q - m @ R.T
        res = math.sqrt(float(np.sum(r * r)) / (2 * 4 - 3))
        return float(c[0]), float(c[1]), th, res
