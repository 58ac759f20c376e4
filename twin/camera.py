"""Synthetic roof camera for the twin: a calibrated pinhole camera with lens distortion that renders
the floor, the obstacles and the ArUco marker on top of the robot (issue 6, paper Section VI).

Frames
------
Floor frame: x, y on the floor (m, the room's frame of `twin.world`), z up, z = 0 the floor.
Camera frame (OpenCV): x right in the image, y down, z along the optical axis. With tilt = yaw = 0
the camera looks straight down, image right is floor +x and image up is floor +y, so the room is
drawn the way `services.sim.figures` plots it (not mirrored).

`extrinsics()` gives (R, t) with p_cam = R @ p_floor + t. The camera's orientation in the floor
frame is R_wc = Rz(yaw) @ R0 @ Rx(tilt) @ Ry(roll), where R0 = diag(1, -1, -1) is the straight-down
camera, Rx(tilt) a pitch about the camera's own x axis and Ry(roll) a roll about its own y axis;
R = R_wcᵀ, t = -R @ C with C = (x, y, height). Every floor → camera pose whose camera looks down
(|tilt|, |roll| < 45°) has exactly one such (x, y, height, yaw, tilt, roll): `CameraModel.from_extrinsics`
recovers them from a calibrated (R, t).

Lens model: OpenCV's 5-coefficient Brown–Conrady model (k1, k2, p1, p2, k3), exactly what
`cv2.projectPoints` and `cv2.undistortPoints` implement.

Rendering (how the image is made, and why the localiser's model matches it exactly)
-----------------------------------------------------------------------------------
Every output pixel is *ray cast*: its (sub-)pixel position in the distorted image is mapped to an
ideal normalised ray with `cv2.undistortPoints` (iterated to 1e-12, the exact inverse of
`projectPoints`), the ray is intersected with the plane of the surface it may hit (the floor z = 0, the
robot's top z = marker_height) and the scene is sampled there. So a 3D point X appears at exactly
`camera.project(X)`, distortion included, with no image warping or resampling between two models; the
localiser undoes the same model with the same `K()` and `dist()`. The robot's region is supersampled
(`supersample`² samples per pixel, default 4 × 4) so the marker's edges are anti-aliased and the
detected corners land within a few hundredths of a pixel of the projected corners.

The scene: a light floor (grey 190), dark obstacles (grey 45, `Box`/`Circle` of a `World`, drawn at
floor height), the area outside the room mid grey (100), the robot's top as a grey (150) disc of the
world's `robot_radius` at `marker_height`, and on it a white card carrying the marker: the marker's
black square is `marker_size` on a side (the corners the detector reports), with a white quiet zone of
one marker cell around it. The marker's x axis (image columns of `cv2.aruco.generateImageMarker`) is
the robot's heading, its "up" (decreasing rows) the robot's +y, so the corners top-left, top-right,
bottom-right, bottom-left sit at (-L/2, +L/2), (+L/2, +L/2), (+L/2, -L/2), (-L/2, -L/2) in the robot's
frame (`marker_corners_body`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.common.limits import MARKER_HEIGHT
from twin.sensor import shared_sensor
from twin.world import DEFAULT_ROBOT_RADIUS, Box, Circle, World

__all__ = [
    "CameraError",
    "CameraModel",
    "camera_for_room",
    "in_view",
    "marker_size_for",
    "rect_outline",
    "encode_jpeg",
    "marker_corners_body",
    "FLOOR_GREY",
    "OBSTACLE_GREY",
    "OUTSIDE_GREY",
    "ROBOT_GREY",
]

FLOOR_GREY = 190.0
OBSTACLE_GREY = 45.0
OUTSIDE_GREY = 100.0
ROBOT_GREY = 150.0
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
"""cv2.undistortPoints iteration bounds used wherever pixels are undistorted (camera, localiser, calibration)."""
_TEXEL_PER_CELL = 16  # marker texture resolution (texels per marker cell)


class CameraError(ValueError):
    """A camera model or a render request with impossible parameters."""


def marker_corners_body(marker_size: float) -> np.ndarray:
    """(4, 2) marker corners in the robot's frame (m), in the detector's order TL, TR, BR, BL."""
    h = marker_size / 2
    return np.array([[-h, h], [h, h], [h, -h], [-h, -h]], dtype=float)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraModel:
    """A calibrated roof camera: intrinsics (px), distortion (OpenCV model) and mounting (m, rad).

    Attributes
    ----------
    width, height : image size (px).
    fx, fy, cx, cy : focal lengths and principal point (px). The default (fx = fy = 320 px, a wide
        ~127° lens with mild barrel distortion) at 3 m sees an 8 × 6 m room, robot tops included.
    k1, k2, p1, p2, k3 : distortion coefficients (dimensionless), OpenCV order.
    mount_height : camera centre above the floor (m).
    mount_x, mount_y : camera centre over the room (m, floor frame).
    tilt : pitch about the camera's x axis (rad, small; 0 = straight down).
    yaw : rotation about the vertical (rad; 0 = image right along floor +x).
    roll : rotation about the camera's own y axis, after the tilt (rad, small; 0 = none).
    fps : frame rate (Hz), metadata for the publisher.
    calibration_id : a name for this calibration, carried in frame metadata.
    """

    width: int = 1280
    height: int = 720
    fx: float = 320.0
    fy: float = 320.0
    cx: float = 641.3
    cy: float = 358.2
    k1: float = -0.045
    k2: float = 0.006
    p1: float = 0.0004
    p2: float = -0.0003
    k3: float = -0.0004
    mount_height: float = 3.0
    mount_x: float = 4.0
    mount_y: float = 3.0
    tilt: float = 0.015
    yaw: float = 0.01
    fps: float = 30.0
    calibration_id: str = "twin-default"
    roll: float = 0.0

    def __post_init__(self):
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 16 or self.height < 16:
            raise CameraError(f"image size must be whole pixels of at least 16, got {self.width!r} × {self.height!r}")
        nums = (self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2, self.k3,
                self.mount_height, self.mount_x, self.mount_y, self.tilt, self.yaw, self.fps, self.roll)
        if not all(math.isfinite(float(v)) for v in nums):
            raise CameraError("camera parameters must be finite numbers")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"focal lengths must be positive, got fx={self.fx!r}, fy={self.fy!r}")
        if self.mount_height <= 0:
            raise CameraError(f"the camera must be above the floor, got mount_height={self.mount_height!r} m")
        if abs(self.tilt) >= math.pi / 4:
            raise CameraError(f"tilt must be below 45° so the camera looks down, got {self.tilt!r} rad")
        if abs(self.roll) >= math.pi / 4:
            raise CameraError(f"roll must be below 45° so the camera looks down, got {self.roll!r} rad")
        if self.fps <= 0:
            raise CameraError(f"fps must be positive, got {self.fps!r}")

    # ------------------------------------------------------------------ calibration

    def K(self) -> np.ndarray:
        """3 × 3 intrinsic matrix (px)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def dist(self) -> np.ndarray:
        """Distortion coefficients (k1, k2, p1, p2, k3), OpenCV order, shape (5,)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    def center(self) -> np.ndarray:
        """Camera centre in the floor frame (m), shape (3,)."""
        return np.array([self.mount_x, self.mount_y, self.mount_height], dtype=float)

    def rotation_cam_to_floor(self) -> np.ndarray:
        """R_wc (3 × 3): camera axes expressed in the floor frame (columns)."""
        R = _rot_z(self.yaw) @ np.diag([1.0, -1.0, -1.0]) @ _rot_x(self.tilt)
        return R @ _rot_y(self.roll) if self.roll else R  # roll = 0: bit for bit the model without roll

    @classmethod
    def from_extrinsics(cls, R, t, **intrinsics) -> CameraModel:
        """The camera whose `extrinsics()` are the floor → camera pose (R, t) (p_cam = R @ p_floor + t, m).

        `intrinsics` are the other fields (width, height, fx, …, fps, calibration_id; defaults otherwise),
        not the mounting, which comes from (R, t): C = -Rᵀ t, and R_wc = Rᵀ = Rz(yaw) R0 Rx(tilt) Ry(roll)
        read off its columns. The camera's y axis in the floor frame is Rz(yaw) (0, -cos tilt, -sin tilt),
        so yaw = atan2(y_x, -y_y) and tilt = atan2(-y_z, |y_xy|); then Ry(roll) = Rx(-tilt) R0 Rz(-yaw) R_wc.
        Raises CameraError if R is not a rotation (within 1e-6), or the pose is not representable:
        the camera not above the floor, or not looking down (|tilt| or |roll| ≥ 45°).
        """
        mounting = {"mount_x", "mount_y", "mount_height", "yaw", "tilt", "roll"} & set(intrinsics)
        if mounting:
            raise CameraError(f"from_extrinsics takes the mounting from (R, t), not {sorted(mounting)}")
        R = np.asarray(R, dtype=float)
        t = np.asarray(t, dtype=float).reshape(-1)
        if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise CameraError("from_extrinsics needs a finite 3 × 3 rotation and a 3-vector translation")
        if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0:
            raise CameraError("from_extrinsics: R is not a rotation matrix")
        u, _, vt = np.linalg.svd(R)
        R_wc = (u @ vt).T  # the nearest rotation, transposed: camera → floor
        C = -R_wc @ t
        y = R_wc[:, 1]
        if R_wc[2, 2] >= 0:
            raise CameraError("from_extrinsics: the camera does not look down at the floor")
        yaw = math.atan2(y[0], -y[1])
        tilt = math.atan2(-y[2], math.hypot(y[0], y[1]))
        Ry = _rot_x(-tilt) @ np.diag([1.0, -1.0, -1.0]) @ _rot_z(-yaw) @ R_wc
        roll = math.atan2(Ry[0, 2], Ry[0, 0])
        return cls(mount_x=float(C[0]), mount_y=float(C[1]), mount_height=float(C[2]), yaw=yaw, tilt=tilt,
                   roll=roll, **intrinsics)

    def extrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t), floor → camera: p_cam = R @ p_floor + t (R 3 × 3, t (3,) in m)."""
        R = self.rotation_cam_to_floor().T
        return R, -R @ self.center()

    def project(self, points_floor_xyz) -> np.ndarray:
        """Pixels (N, 2) of floor-frame points (N, 3) in m, through `cv2.projectPoints` (distortion included)."""
        pts = np.asarray(points_floor_xyz, dtype=float).reshape(-1, 3)
        R, t = self.extrinsics()
        rvec, _ = cv2.Rodrigues(R)
        px, _ = cv2.projectPoints(pts, rvec, t, self.K(), self.dist())
        return px.reshape(-1, 2)

    def rays(self, pixels) -> np.ndarray:
        """Unit-free ray directions (N, 3) in the floor frame through distorted pixels (N, 2) (px)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        n = cv2.undistortPoints(px, self.K(), self.dist(), criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
        d_cam = np.column_stack([n, np.ones(len(n))])
        return d_cam @ self.rotation_cam_to_floor().T

    def intersect_plane(self, pixels, z: float) -> np.ndarray:
        """(N, 2) floor x, y (m) where the rays through `pixels` (N, 2) meet the plane at height z (m).

        A ray that does not come down to the plane (parallel or pointing up) gives NaN.
        """
        return ray_plane_points(self.rays(pixels), self.center(), z)

    # ------------------------------------------------------------------ rendering

    def render(
        self,
        world: World | None,
        pose,
        rng: np.random.Generator,
        *,
        marker_id: int = 7,
        marker_size: float = 0.20,
        dictionary: int = cv2.aruco.DICT_4X4_50,
        marker_height: float = MARKER_HEIGHT,
        noise_std: float = 2.0,
        blur: float = 0.0,
        blur_angle: float = 0.0,
        exposure: float = 1.0,
        show_marker: bool = True,
        supersample: int = 4,
    ) -> np.ndarray:
        """A grey frame (height, width) uint8 of the room with the robot at `pose` = (x m, y m, θ rad).

        noise_std : Gaussian sensor noise (grey levels), drawn from `rng`.
        blur : motion-blur length (px, 0 = none), a line kernel at `blur_angle` (rad, image x axis).
        exposure : gain on the scene's grey levels before noise (1 = nominal).
        show_marker : False renders the robot's top without the marker card.
        supersample : samples per pixel side in the robot's region (≥ 1).
        """
        x, y, th = (float(v) for v in pose)
        if not all(math.isfinite(v) for v in (x, y, th)):
            raise CameraError(f"pose must be finite, got {pose!r}")
        if marker_size <= 0 or not (0 <= marker_height < self.mount_height):
            raise CameraError("marker size must be positive and its height between the floor and the camera")
        if noise_std < 0 or blur < 0 or exposure <= 0 or int(supersample) < 1:
            raise CameraError("noise_std and blur must be non-negative, exposure positive and supersample ≥ 1")
        img = _floor_image(self, world).copy()
        radius = world.robot_radius if world is not None else DEFAULT_ROBOT_RADIUS
        # The card is the marker (markerSize + 2 border cells) plus a one-cell white zone each side, as
        # _marker_texture draws it: 8/6 of the marker for 4x4 dictionaries, 9/7 for 5x5, ...
        cells = cv2.aruco.getPredefinedDictionary(dictionary).markerSize + 2
        card = marker_size * (cells + 2) / cells if show_marker else 0.0
        reach = max(radius, card / math.sqrt(2))
        self._draw_robot(img, (x, y, th), reach, radius, card, marker_height,
                         _marker_texture(dictionary, marker_id) if show_marker else None, int(supersample))
        if blur > 0:
            n = max(1, int(math.ceil(blur)) | 1)
            k = np.zeros((n, n), np.float32)
            c = n // 2
            ends = (c - c * math.cos(blur_angle), c + c * math.sin(blur_angle),
                    c + c * math.cos(blur_angle), c - c * math.sin(blur_angle))
            cv2.line(k, (round(ends[0]), round(ends[1])), (round(ends[2]), round(ends[3])), 1.0, 1)
            img = cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REPLICATE)
        # Exposure, Gaussian read noise from a pre-drawn bank (one rng draw per frame; see twin.sensor for
        # what that keeps of the statistics), rounding and clipping: one OpenCV pass instead of ~10 ms.
        return shared_sensor(img.shape).apply(img, exposure, noise_std=noise_std, rng=rng)

    def _plane_from_block(self, u0: int, u1: int, v0: int, v1: int, offs: np.ndarray, z: float) -> np.ndarray:
        """Floor x, y (m) at height z of the rays through sub-pixel samples, shape (rows·ss, cols·ss, 2).

        The samples are pixel (u, v) + (offs[a], offs[b]) for u in [u0, u1], v in [v0, v1] (px) and the
        offsets |offs| < 1/2. Their ideal normalised coordinates are interpolated bilinearly from the
        per-pixel map of `cv2.undistortPoints` (cached); the map is smooth, so the error is far below
        1e-4 px.
        """
        n = normalised_block(self, u0, u1, v0, v1, offs).reshape(-1, 2)
        return ray_plane_points(np.column_stack([n, np.ones(len(n))]) @ self.rotation_cam_to_floor().T,
                                self.center(), z)

    def _draw_robot(self, img, pose, reach, radius, card, h, texture, ss):
        x, y, th = pose
        corners = np.array([[x + sx * reach, y + sy * reach, h] for sx in (-1, 1) for sy in (-1, 1)])
        # The bounding square's image is not a bounding box under distortion; pad it.
        px = self.project(np.vstack([corners, [[x, y, h]]]))
        u0, v0 = np.floor(px.min(axis=0)).astype(int) - 3
        u1, v1 = np.ceil(px.max(axis=0)).astype(int) + 3
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.width - 1), min(v1, self.height - 1)
        if u1 < u0 or v1 < v0:
            return
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        p = self._plane_from_block(u0, u1, v0, v1, offs, h)
        nv, nu = (v1 - v0 + 1) * ss, (u1 - u0 + 1) * ss
        c, s = math.cos(th), math.sin(th)
        dx, dy = p[:, 0] - x, p[:, 1] - y
        xb, yb = c * dx + s * dy, -s * dx + c * dy
        background = np.repeat(np.repeat(img[v0:v1 + 1, u0:u1 + 1], ss, axis=0), ss, axis=1).ravel()
        with np.errstate(invalid="ignore"):
            val = np.where(xb * xb + yb * yb <= radius * radius, ROBOT_GREY, background)
            if texture is not None:
                n = texture.shape[0]
                on_card = (np.abs(xb) <= card / 2) & (np.abs(yb) <= card / 2)
                mx = ((xb / card + 0.5) * n - 0.5).astype(np.float32)
                my = ((0.5 - yb / card) * n - 0.5).astype(np.float32)
                shape = (nv, nu)
                tex = cv2.remap(texture, mx.reshape(shape), my.reshape(shape), cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE).ravel()
                val = np.where(on_card, tex, val)
        block = val.reshape(nv // ss, ss, nu // ss, ss).mean(axis=(1, 3))
        img[v0:v1 + 1, u0:u1 + 1] = block


@functools.lru_cache(maxsize=8)
def _marker_texture(dictionary: int, marker_id: int) -> np.ndarray:
    """float32 texture of the card: the marker (6 cells incl. its black border) plus a 1-cell white zone."""
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    cells = d.markerSize + 2
    side = cells * _TEXEL_PER_CELL
    try:
        m = cv2.aruco.generateImageMarker(d, int(marker_id), side, borderBits=1)
    except cv2.error:
        raise CameraError(f"marker id {marker_id!r} is not in dictionary {dictionary!r}") from None
    pad = _TEXEL_PER_CELL
    return cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255).astype(np.float32)


def ray_plane_points(d: np.ndarray, c: np.ndarray, z: float) -> np.ndarray:
    """(N, 2) floor x, y (m) where rays d (N, 3, floor frame) from the camera centre c (3,) (m) meet the plane
    at height z (m); a ray that does not come down to it (parallel or pointing up) gives NaN."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z - c[2]) / d[:, 2]
    s = np.where(s > 0, s, np.nan)
    return c[:2] + s[:, None] * d[:, :2]


def in_view(camera: CameraModel, points_xy, z: float, margin_px: float = 10.0) -> np.ndarray:
    """Boolean mask: which floor points (N, 2) (m) seen at height z (m) land inside the image, margin_px from
    its edges (a point behind the camera or off the lens model's range is out)."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    px = camera.project(np.column_stack([pts, np.full(len(pts), float(z))]))
    m = float(margin_px)
    return (np.isfinite(px).all(axis=1) & (px[:, 0] >= m) & (px[:, 0] <= camera.width - 1 - m)
            & (px[:, 1] >= m) & (px[:, 1] <= camera.height - 1 - m))


def rect_outline(x0: float, y0: float, x1: float, y1: float, n: int = 41) -> np.ndarray:
    """(4n, 2) points along the edges of the rectangle [x0, x1] × [y0, y1] (m)."""
    s = np.linspace(0.0, 1.0, n)
    return np.vstack([np.column_stack([x0 + s * (x1 - x0), np.full_like(s, y)]) for y in (y0, y1)]
                     + [np.column_stack([np.full_like(s, x), y0 + s * (y1 - y0)]) for x in (x0, x1)])


def camera_for_room(width: float, height: float, inset: float, marker_height: float = MARKER_HEIGHT,
                    base: CameraModel | None = None, margin_px: float = 10.0,
                    origin: tuple[float, float] = (0.0, 0.0)) -> CameraModel:
    """The base camera's lens (default the twin's) mounted over the centre of a width × height room (m,
    from `origin`), straight down, as low as it can be while every robot pose `inset` (m) clear of the
    walls keeps its marker (at marker_height, m) in view: the smallest such mount height, to 1 mm."""
    base = base or CameraModel()
    if not (width > 0 and height > 0 and 0 <= inset < min(width, height) / 2):
        raise CameraError(f"room {width!r} × {height!r} m with inset {inset!r} m is not a room")
    x0, y0 = (float(v) for v in origin)
    outline = rect_outline(x0 + inset, y0 + inset, x0 + width - inset, y0 + height - inset)

    def at(h: float) -> CameraModel:
        return dataclasses.replace(base, mount_x=x0 + width / 2, mount_y=y0 + height / 2, mount_height=h, tilt=0.0,
                                   yaw=0.0, roll=0.0, calibration_id=f"room-{width:g}x{height:g}")

    lo, hi = marker_height + 0.1, marker_height + 100.0
    if not in_view(at(hi), outline, marker_height, margin_px).all():
        raise CameraError(f"no mount height shows a {width:g} × {height:g} m room through this lens")
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if in_view(at(mid), outline, marker_height, margin_px).all() else (mid, hi)
    return at(math.ceil(hi * 1000.0) / 1000.0)  # up to the next mm: still in view


def marker_size_for(camera: CameraModel, marker_height: float = MARKER_HEIGHT, px: float = 27.0,
                    lo: float = 0.20, hi: float = 0.45) -> float:
    """Marker side (m) that spans `px` pixels under the camera's centre at marker_height (the twin's default
    camera gives its 0.20 m marker 27 px), within [lo, hi] m (the robot's top carries at most ~0.45 m)."""
    gsd = (camera.mount_height - marker_height) / camera.fx
    return float(min(hi, max(lo, round(px * gsd, 3))))


def normalised_block(camera: CameraModel, u0: int, u1: int, v0: int, v1: int, offs: np.ndarray) -> np.ndarray:
    """Ideal normalised coordinates (rows·ss, cols·ss, 2) of the sub-pixel samples (u, v) + (offs[a], offs[b])
    for u in [u0, u1], v in [v0, v1] (px), |offs| < 1/2, interpolated bilinearly from the cached per-pixel
    map of `cv2.undistortPoints` (`_normalised_map`; the map is smooth, so the error is far below 1e-4 px)."""
    g = _normalised_map(camera)[v0:v1 + 3, u0:u1 + 3]  # padded by one pixel: map row j + 1 is pixel row j
    nv, nu, ss = v1 - v0 + 1, u1 - u0 + 1, len(offs)
    n = np.empty((nv, ss, nu, ss, 2))
    for b, ov in enumerate(offs):
        jv, fv = (0, 1 + ov) if ov < 0 else (1, ov)
        rows = (1 - fv) * g[jv:jv + nv] + fv * g[jv + 1:jv + 1 + nv]
        for a, ou in enumerate(offs):
            iu, fu = (0, 1 + ou) if ou < 0 else (1, ou)
            n[:, b, :, a] = (1 - fu) * rows[:, iu:iu + nu] + fu * rows[:, iu + 1:iu + 1 + nu]
    return n.reshape(nv * ss, nu * ss, 2)


@functools.lru_cache(maxsize=4)
def _normalised_map(camera: CameraModel) -> np.ndarray:
    """(H + 2, W + 2, 2) ideal normalised coordinates of every pixel centre (`cv2.undistortPoints`, to 1e-12),
    edge-padded by one pixel on each side."""
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    px = np.column_stack([uu.ravel(), vv.ravel()]).reshape(-1, 1, 2)
    n = cv2.undistortPoints(px, camera.K(), camera.dist(), criteria=UNDISTORT_CRITERIA)
    return np.pad(n.reshape(camera.height, camera.width, 2), ((1, 1), (1, 1), (0, 0)), mode="edge")


@functools.lru_cache(maxsize=4)
def _floor_image(camera: CameraModel, world: World | None) -> np.ndarray:
    """float32 (H, W) grey levels of the floor, obstacles and outside-the-room area (1 sample per pixel)."""
    p = camera._plane_from_block(0, camera.width - 1, 0, camera.height - 1, np.zeros(1), 0.0)
    img = np.full(len(p), FLOOR_GREY, dtype=np.float32)
    if world is not None:
        px, py = p[:, 0], p[:, 1]
        with np.errstate(invalid="ignore"):
            img[~((px >= 0) & (px <= world.width) & (py >= 0) & (py <= world.height))] = OUTSIDE_GREY
            for o in world.obstacles:
                if isinstance(o, Box):
                    (lx, ly), (hx, hy) = o.lo, o.hi
                    inside = (px >= lx) & (px <= hx) & (py >= ly) & (py <= hy)
                elif isinstance(o, Circle):
                    inside = np.hypot(px - o.center[0], py - o.center[1]) <= o.radius
                else:  # pragma: no cover - World rejects other types
                    continue
                img[inside] = OBSTACLE_GREY
    img[~np.isfinite(p[:, 0])] = OUTSIDE_GREY
    return img.reshape(camera.height, camera.width)


def encode_jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of a uint8 grey (H, W) or BGR (H, W, 3) image; quality 1–100."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise CameraError("encode_jpeg needs a uint8 image of shape (H, W) or (H, W, 3)")
    if not 1 <= int(quality) <= 100:
        raise CameraError(f"JPEG quality must be 1–100, got {quality!r}")
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - imencode fails only on unsupported images, rejected above
        raise CameraError("cv2.imencode could not encode the image as JPEG")
    return buf.tobytes()
