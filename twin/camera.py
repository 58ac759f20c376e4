"""Synthetic roof camera for the twin: renders the floor, the obstacles and the ArUco marker on top of the
robot as a calibrated camera (`services.vision.camera.CameraModel`: pinhole, lens distortion, mounting) sees
them (issue 6, paper Section VI). The frames and the lens model are described in `services.vision.camera`.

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
frame (`services.vision.camera.marker_corners_body`).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from services.common.limits import MARKER_HEIGHT
from services.vision.camera import UNDISTORT_CRITERIA, CameraError, CameraModel, ray_plane_points
from twin.sensor import shared_sensor
from twin.world import DEFAULT_ROBOT_RADIUS, Box, Circle, World

__all__ = [
    "render_frame",
    "encode_jpeg",
    "FLOOR_GREY",
    "OBSTACLE_GREY",
    "OUTSIDE_GREY",
    "ROBOT_GREY",
]

FLOOR_GREY = 190.0
OBSTACLE_GREY = 45.0
OUTSIDE_GREY = 100.0
ROBOT_GREY = 150.0
_TEXEL_PER_CELL = 16  # marker texture resolution (texels per marker cell)


def render_frame(
    camera: CameraModel,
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
    """A grey frame (height, width) uint8 of the room seen by `camera`, the robot at `pose` = (x m, y m, θ rad).

    noise_std : Gaussian sensor noise (grey levels), drawn from `rng`.
    blur : motion-blur length (px, 0 = none), a line kernel at `blur_angle` (rad, image x axis).
    exposure : gain on the scene's grey levels before noise (1 = nominal).
    show_marker : False renders the robot's top without the marker card.
    supersample : samples per pixel side in the robot's region (≥ 1).
    """
    x, y, th = (float(v) for v in pose)
    if not all(math.isfinite(v) for v in (x, y, th)):
        raise CameraError(f"pose must be finite, got {pose!r}")
    if marker_size <= 0 or not (0 <= marker_height < camera.mount_height):
        raise CameraError("marker size must be positive and its height between the floor and the camera")
    if noise_std < 0 or blur < 0 or exposure <= 0 or int(supersample) < 1:
        raise CameraError("noise_std and blur must be non-negative, exposure positive and supersample ≥ 1")
    img = _floor_image(camera, world).copy()
    radius = world.robot_radius if world is not None else DEFAULT_ROBOT_RADIUS
    # The card is the marker (markerSize + 2 border cells) plus a one-cell white zone each side, as
    # _marker_texture draws it: 8/6 of the marker for 4x4 dictionaries, 9/7 for 5x5, ...
    cells = cv2.aruco.getPredefinedDictionary(dictionary).markerSize + 2
    card = marker_size * (cells + 2) / cells if show_marker else 0.0
    reach = max(radius, card / math.sqrt(2))
    _draw_robot(camera, img, (x, y, th), reach, radius, card, marker_height,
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


def plane_from_block(camera: CameraModel, u0: int, u1: int, v0: int, v1: int, offs: np.ndarray, z: float) -> np.ndarray:
    """Floor x, y (m) at height z of the rays through sub-pixel samples, shape (rows·ss, cols·ss, 2).

    The samples are pixel (u, v) + (offs[a], offs[b]) for u in [u0, u1], v in [v0, v1] (px) and the
    offsets |offs| < 1/2. Their ideal normalised coordinates are interpolated bilinearly from the
    per-pixel map of `cv2.undistortPoints` (cached); the map is smooth, so the error is far below
    1e-4 px.
    """
    n = normalised_block(camera, u0, u1, v0, v1, offs).reshape(-1, 2)
    return ray_plane_points(np.column_stack([n, np.ones(len(n))]) @ camera.rotation_cam_to_floor().T,
                            camera.center(), z)


def _draw_robot(camera: CameraModel, img, pose, reach, radius, card, h, texture, ss):
    x, y, th = pose
    corners = np.array([[x + sx * reach, y + sy * reach, h] for sx in (-1, 1) for sy in (-1, 1)])
    # The bounding square's image is not a bounding box under distortion; pad it.
    px = camera.project(np.vstack([corners, [[x, y, h]]]))
    u0, v0 = np.floor(px.min(axis=0)).astype(int) - 3
    u1, v1 = np.ceil(px.max(axis=0)).astype(int) + 3
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, camera.width - 1), min(v1, camera.height - 1)
    if u1 < u0 or v1 < v0:
        return
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    p = plane_from_block(camera, u0, u1, v0, v1, offs, h)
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
    p = plane_from_block(camera, 0, camera.width - 1, 0, camera.height - 1, np.zeros(1), 0.0)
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
