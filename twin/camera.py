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
    "RENDER_METHODS",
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
RENDER_METHODS = ("fast", "reference")
_REMAP_ROW = 4096  # cv2.remap takes maps below 32767 columns: flat sample lists are remapped in rows of this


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
    method: str = "fast",
) -> np.ndarray:
    """A grey frame (height, width) uint8 of the room seen by `camera`, the robot at `pose` = (x m, y m, θ rad).

    noise_std : Gaussian sensor noise (grey levels), drawn from `rng`.
    blur : motion-blur length (px, 0 = none), a line kernel at `blur_angle` (rad, image x axis).
    exposure : gain on the scene's grey levels before noise (1 = nominal).
    show_marker : False renders the robot's top without the marker card.
    supersample : samples per pixel side in the robot's region (≥ 1).
    method : "fast" (default) supersamples only the pixels the robot's or the card's outline may cross
        (`_draw_robot_fast`); "reference" supersamples the robot's whole bounding box (`_draw_robot`, the
        renderer as it was, kept as the benchmarks' baseline). Both give the same frame up to float rounding.
    """
    x, y, th = (float(v) for v in pose)
    if not all(math.isfinite(v) for v in (x, y, th)):
        raise CameraError(f"pose must be finite, got {pose!r}")
    if marker_size <= 0 or not (0 <= marker_height < camera.mount_height):
        raise CameraError("marker size must be positive and its height between the floor and the camera")
    if noise_std < 0 or blur < 0 or exposure <= 0 or int(supersample) < 1:
        raise CameraError("noise_std and blur must be non-negative, exposure positive and supersample ≥ 1")
    if method not in RENDER_METHODS:
        raise CameraError(f"render method must be one of {RENDER_METHODS}, got {method!r}")
    draw = _draw_robot_fast if method == "fast" else _draw_robot
    img = _floor_image(camera, world).copy()
    radius = world.robot_radius if world is not None else DEFAULT_ROBOT_RADIUS
    # The card is the marker (markerSize + 2 border cells) plus a one-cell white zone each side, as
    # _marker_texture draws it: 8/6 of the marker for 4x4 dictionaries, 9/7 for 5x5, ...
    cells = cv2.aruco.getPredefinedDictionary(dictionary).markerSize + 2
    card = marker_size * (cells + 2) / cells if show_marker else 0.0
    reach = max(radius, card / math.sqrt(2))
    draw(camera, img, (x, y, th), reach, radius, card, marker_height,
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
    return _plane_points(camera, normalised_block(camera, u0, u1, v0, v1, offs).reshape(-1, 2), z)


def _robot_box(camera: CameraModel, pose, reach, h) -> tuple[int, int, int, int] | None:
    """Pixel box [u0, u1] × [v0, v1] (clipped to the image) holding the square of half-side `reach` (m) around
    the robot at height h; None when it is out of the image."""
    x, y, _ = pose
    corners = np.array([[x + sx * reach, y + sy * reach, h] for sx in (-1, 1) for sy in (-1, 1)])
    # The bounding square's image is not a bounding box under distortion; pad it.
    px = camera.project(np.vstack([corners, [[x, y, h]]]))
    u0, v0 = np.floor(px.min(axis=0)).astype(int) - 3
    u1, v1 = np.ceil(px.max(axis=0)).astype(int) + 3
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, camera.width - 1), min(v1, camera.height - 1)
    return None if u1 < u0 or v1 < v0 else (int(u0), int(u1), int(v0), int(v1))


def _draw_robot(camera: CameraModel, img, pose, reach, radius, card, h, texture, ss):
    """The reference renderer: every pixel of the robot's box supersampled (ss² samples)."""
    x, y, th = pose
    box = _robot_box(camera, pose, reach, h)
    if box is None:
        return
    u0, u1, v0, v1 = box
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


def _draw_robot_fast(camera: CameraModel, img, pose, reach, radius, card, h, texture, ss):
    """What `_draw_robot` draws, supersampling only the pixels where it can matter.

    A pixel's samples lie at most (ss − 1) / (2 ss) px from its centre along u and v, so on the marker plane
    within `margin` = 1.25 (ss − 1) / ss × the largest centre-to-centre step of the box's pixels (m) of the
    centre's floor point (the 1.25 covers the lens's curvature across one pixel many times over). A pixel whose
    centre is farther than `margin` from the disc's rim and from the card has all its samples on the
    same side of both: inside the disc it is exactly ROBOT_GREY, outside it keeps its background (the
    reference's mean of ss² equal values). Only the rest, the card and a ring along the rim (~1/4 of
    the box for the default camera), is sampled ss² times, with the reference's arithmetic per sample
    (the same bilinear interpolation of the normalised map, ray-plane cut and texture remap).
    """
    x, y, th = pose
    box = _robot_box(camera, pose, reach, h)
    if box is None:
        return
    u0, u1, v0, v1 = box
    c, s = math.cos(th), math.sin(th)
    gmap = _normalised_map(camera)
    centre = _plane_points(camera, gmap[v0 + 1:v1 + 2, u0 + 1:u1 + 2].reshape(-1, 2), h)
    nv, nu = v1 - v0 + 1, u1 - u0 + 1
    p = centre.reshape(nv, nu, 2)
    with np.errstate(invalid="ignore"):
        step = max(np.nanmax(np.hypot(*np.moveaxis(np.diff(p, axis=a), -1, 0)), initial=0.0)
                   if p.shape[a] > 1 else 0.0 for a in (0, 1))
        # a sample is at most (ss - 1) / (2 ss) px from the centre along u and v: (ss - 1) / ss steps on the plane
        margin = max(1.25 * (ss - 1) / ss * step, 1e-9)  # (the floor guards the rounding of r at the rim for ss = 1)
        dx, dy = centre[:, 0] - x, centre[:, 1] - y
        xb, yb = c * dx + s * dy, -s * dx + c * dy
        r = np.hypot(xb, yb)
        mixed = ~np.isfinite(r) | (np.abs(r - radius) <= margin)
        if texture is not None:
            mixed |= np.maximum(np.abs(xb), np.abs(yb)) <= card / 2 + margin
        inside = ~mixed & (r < radius)
    block = img[v0:v1 + 1, u0:u1 + 1].ravel()  # a copy (the box is not contiguous in img), written back
    block[inside] = ROBOT_GREY
    idx = np.flatnonzero(mixed)
    if len(idx) == 0:
        img[v0:v1 + 1, u0:u1 + 1] = block.reshape(nv, nu)
        return
    iv, iu = np.divmod(idx, nu)
    gv, gu = iv + v0, iu + u0  # row, column of pixel (iv, iu) in the padded map at offset 0 is (gv + 1, gu + 1)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    # the 3 × 3 map points around each pixel (every |offset| < 1/2 falls between them), gathered once
    near = gmap[gv[None, None] + np.arange(3)[:, None, None], gu[None, None] + np.arange(3)[None, :, None]]
    n = np.empty((ss, ss, len(idx), 2))
    for b, ov in enumerate(offs):
        jv, fv = (0, 1 + ov) if ov < 0 else (1, ov)
        rows = (1 - fv) * near[jv] + fv * near[jv + 1]  # along v first, then u, as normalised_block does
        for a, ou in enumerate(offs):
            ju, fu = (0, 1 + ou) if ou < 0 else (1, ou)
            n[b, a] = (1 - fu) * rows[ju] + fu * rows[ju + 1]
    q = _plane_points(camera, n.reshape(-1, 2), h)
    dx, dy = q[:, 0] - x, q[:, 1] - y
    xb, yb = c * dx + s * dy, -s * dx + c * dy
    background = np.broadcast_to(block[idx], (ss * ss, len(idx))).reshape(-1)
    with np.errstate(invalid="ignore"):
        val = np.where(xb * xb + yb * yb <= radius * radius, ROBOT_GREY, background)
        if texture is not None:
            k = texture.shape[0]
            on_card = (np.abs(xb) <= card / 2) & (np.abs(yb) <= card / 2)
            mx = ((xb / card + 0.5) * k - 0.5).astype(np.float32)
            my = ((0.5 - yb / card) * k - 0.5).astype(np.float32)
            val = np.where(on_card, _remap_flat(texture, mx, my), val)
    block[idx] = val.reshape(ss * ss, len(idx)).mean(axis=0)
    img[v0:v1 + 1, u0:u1 + 1] = block.reshape(nv, nu)


def _plane_points(camera: CameraModel, n: np.ndarray, z: float) -> np.ndarray:
    """Floor x, y (N, 2) (m) at height z of the rays with ideal normalised coordinates n (N, 2)."""
    return ray_plane_points(np.column_stack([n, np.ones(len(n))]) @ camera.rotation_cam_to_floor().T,
                            camera.center(), z)


def _remap_flat(texture: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """`cv2.remap` (bilinear, border replicated) of `texture` at the flat float32 coordinates mx, my (N,)."""
    n = len(mx)
    rows = -(-n // _REMAP_ROW)
    pad = rows * _REMAP_ROW - n
    mx = np.concatenate([mx, np.zeros(pad, np.float32)]).reshape(rows, _REMAP_ROW)
    my = np.concatenate([my, np.zeros(pad, np.float32)]).reshape(rows, _REMAP_ROW)
    out = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]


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
