"""Pure core of the camera localiser: ArUco marker on the robot → floor pose (x, y, θ) with an uncertainty.

Pipeline (`Localiser.locate`)
-----------------------------
1. `cv2.aruco.ArucoDetector` finds the marker; corners come sub-pixel refined
   (`CORNER_REFINE_SUBPIX`) in the order top-left, top-right, bottom-right, bottom-left.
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
    """Marker localiser for one calibrated camera; `locate(image)` per frame (≈ 2–4 ms at 1280 × 720).

    camera : the calibration (intrinsics, distortion, extrinsics), a `services.vision.camera.CameraModel`.
    marker_size : side of the marker's black square (m). marker_height : its height above the floor (m).
    dictionary : a cv2.aruco predefined dictionary id. marker_id : the robot's marker.
    corner_std_px : assumed corner noise (px) for the uncertainty floor.
    edge_margin_px : a corner closer than this to the image border is "partial" (the marker leaves the view).
    """

    def __init__(self, camera: CameraModel, marker_size: float = 0.20, marker_height: float = MARKER_HEIGHT,
                 dictionary: int = cv2.aruco.DICT_4X4_50, marker_id: int = 7, *, corner_std_px: float = 0.1,
                 edge_margin_px: float = 3.0, max_residual: float | None = None):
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
        lines = []
        for k in range(4):
            a, b = px[k], px[(k + 1) % 4]
            along = b - a
            normal = np.array([along[1], -along[0]]) / np.linalg.norm(along)
            if np.dot(normal, (a + b) / 2 - centre) < 0:
                normal = -normal
            base = a + t[:, None] * along
            pts = base[:, None, :] + s[None, :, None] * normal
            prof = cv2.remap(gray, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
            found = []
            for i in range(len(t)):
                p = prof[i]
                lo, hi = p[: len(p) // 4].mean(), p[-(len(p) // 4):].mean()
                if hi - lo < 20:
                    continue
                level = (lo + hi) / 2
                j = np.nonzero((p[:-1] < level) & (p[1:] >= level))[0]
                if len(j) != 1:
                    continue
                j = j[0]
                f = (level - p[j]) / (p[j + 1] - p[j])
                found.append(base[i] + (s[j] + f * (s[j + 1] - s[j])) * normal)
            if len(found) < 6:
                return None
            e = cv2.undistortPoints(np.array(found).reshape(-1, 1, 2), self._K, self._dist,
                                    criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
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
