"""Synthetic calibration images for `cushion calibrate` (issue 6): a chessboard or ChArUco board held in
front of the roof camera, and the roof camera's view of ArUco markers lying at known places on the floor.
The boards and layouts themselves (`BoardSpec`, `FloorLayout`; the board frame and the floor markers'
corner order) are `services.vision.boards`.

Both are rendered the way `twin.camera` renders the room, so the images obey the camera model exactly:
every (sub-)pixel is ray cast through its ideal normalised coordinates (the cached per-pixel map of
`cv2.undistortPoints`, iterated to 1e-12, interpolated bilinearly between pixel centres), the ray is
intersected with the board's or the floor's plane and the texture is sampled there. A board point X (camera
frame) therefore appears at `cv2.projectPoints(X, K, dist)`, distortion included, and a floor point at
`camera.project(X)`. Pixels are supersampled (`supersample`² samples, default 4 × 4) so that edges are
anti-aliased, then Gaussian noise (grey levels) drawn from a passed `np.random.Generator` is added.

The board is printed on white paper with a quiet zone of `margin` squares around it; the top-left square
is black. Each floor marker is printed on a white card with a one-cell quiet zone.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from services.vision.boards import BoardSpec, FloorLayout
from services.vision.camera import CameraError, CameraModel, marker_corners_body
from twin.camera import (
    OUTSIDE_GREY,
    _floor_image,
    _marker_texture,
    normalised_block,
    plane_from_block,
)
from twin.world import World

__all__ = [
    "board_poses",
    "render_board",
    "render_floor_markers",
]

_TEXELS_PER_SQUARE = 64  # board texture resolution
_BOARD_BACKGROUND = OUTSIDE_GREY  # what the camera sees around the board


@functools.lru_cache(maxsize=8)
def _board_texture(board: BoardSpec) -> np.ndarray:
    """float32 texture of the paper: `_TEXELS_PER_SQUARE` texels per square, the margin white."""
    T = _TEXELS_PER_SQUARE
    if board.kind == "charuco":
        sq = board.cv_board().generateImage((board.cols * T, board.rows * T), marginSize=0, borderBits=1)
    else:
        i, j = np.meshgrid(np.arange(board.rows), np.arange(board.cols), indexing="ij")
        cells = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
        sq = np.kron(cells, np.ones((T, T), np.uint8))
    pad = int(round(board.margin * T))
    return cv2.copyMakeBorder(sq, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255).astype(np.float32)


# ---------------------------------------------------------------------- ray casting


def _offsets(supersample: int) -> np.ndarray:
    if int(supersample) < 1:
        raise CameraError(f"supersample must be ≥ 1, got {supersample!r}")
    ss = int(supersample)
    return (np.arange(ss) + 0.5) / ss - 0.5


def _bounds(camera: CameraModel, px: np.ndarray, pad: int = 3) -> tuple[int, int, int, int] | None:
    """Pixel box [u0, u1] × [v0, v1] around projected points (N, 2), clipped to the image; None if empty."""
    px = px[np.all(np.isfinite(px), axis=1)]
    if len(px) == 0:
        return None
    u0, v0 = np.floor(px.min(axis=0)).astype(int) - pad
    u1, v1 = np.ceil(px.max(axis=0)).astype(int) + pad
    u0, v0 = max(int(u0), 0), max(int(v0), 0)
    u1, v1 = min(int(u1), camera.width - 1), min(int(v1), camera.height - 1)
    return None if u1 < u0 or v1 < v0 else (u0, u1, v0, v1)


def _edge_points(outline: np.ndarray, per_edge: int = 32) -> np.ndarray:
    """Points along the closed polygon `outline` (4, 3): a projected straight edge is curved by distortion."""
    s = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    return np.vstack([outline[k] + s * (outline[(k + 1) % 4] - outline[k]) for k in range(4)])


def _finish(img: np.ndarray, rng: np.random.Generator, noise_std: float) -> np.ndarray:
    if noise_std > 0:
        img = img + np.float32(noise_std) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _project_cam(camera: CameraModel, pts_cam: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3) (m); points behind the camera give NaN."""
    px, _ = cv2.projectPoints(pts_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K(), camera.dist())
    px = px.reshape(-1, 2)
    px[pts_cam[:, 2] <= 1e-9] = np.nan
    return px


def _check_pose(pose_R, pose_t) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(pose_R, dtype=float)
    t = np.asarray(pose_t, dtype=float).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise CameraError("a board pose is a finite 3 × 3 rotation and a 3-vector (m)")
    if np.max(np.abs(R @ R.T - np.eye(3))) > 1e-9 or np.linalg.det(R) < 0:
        raise CameraError("pose_R is not a rotation matrix")
    return R, t


# ---------------------------------------------------------------------- boards


def render_board(camera: CameraModel, board: BoardSpec, pose_R, pose_t, rng: np.random.Generator, *,
                 noise_std: float = 2.0, supersample: int = 4, background: float = _BOARD_BACKGROUND) -> np.ndarray:
    """A grey frame (height, width) uint8 of `board` at the pose p_cam = pose_R @ p_board + pose_t (m).

    noise_std : Gaussian sensor noise (grey levels), drawn from `rng`.
    supersample : samples per pixel side on the board's region (≥ 1).
    background : grey level around the board's paper.
    """
    R, t = _check_pose(pose_R, pose_t)
    if noise_std < 0:
        raise CameraError(f"noise_std must be non-negative, got {noise_std!r}")
    offs = _offsets(supersample)
    ss = len(offs)
    img = np.full((camera.height, camera.width), background, dtype=np.float32)
    outline_cam = _edge_points(board.outline()) @ R.T + t
    if np.all(outline_cam[:, 2] > 0):
        box = _bounds(camera, _project_cam(camera, outline_cam))
    else:  # the board crosses the camera's plane: cast every pixel
        box = (0, camera.width - 1, 0, camera.height - 1)
    if box is None:
        return _finish(img, rng, noise_std)
    u0, u1, v0, v1 = box
    n = normalised_block(camera, u0, u1, v0, v1, offs)
    nx, ny = n[..., 0], n[..., 1]  # the ray through a sample is d = (nx, ny, 1) (camera frame)
    # the board plane R[:, 2] · (p - t) = 0 meets the ray at p = s d, s = (R[:, 2] · t) / (R[:, 2] · d);
    # board coordinates b = Rᵀ (p - t), so b_k = s (R[:, k] · d) - R[:, k] · t
    with np.errstate(divide="ignore", invalid="ignore"):
        s = float(R[:, 2] @ t) / (R[0, 2] * nx + R[1, 2] * ny + R[2, 2])
    s[~(s > 0)] = np.nan
    T, pad = _TEXELS_PER_SQUARE / board.square, board.margin * _TEXELS_PER_SQUARE - 0.5
    mx = ((s * (R[0, 0] * nx + R[1, 0] * ny + R[2, 0]) - R[:, 0] @ t) * T + pad).astype(np.float32)
    my = ((s * (R[0, 1] * nx + R[1, 1] * ny + R[2, 1]) - R[:, 1] @ t) * T + pad).astype(np.float32)
    mx[~np.isfinite(mx)] = -1e6
    my[~np.isfinite(my)] = -1e6
    val = cv2.remap(_board_texture(board), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float(background))
    nv, nu = v1 - v0 + 1, u1 - u0 + 1
    img[v0:v1 + 1, u0:u1 + 1] = val.reshape(nv, ss, nu, ss).mean(axis=(1, 3))
    return _finish(img, rng, noise_std)


def _look_rotation(ray: np.ndarray) -> np.ndarray:
    """Board orientation facing the camera along `ray` (camera frame): board z along the ray, x near camera x."""
    z = ray / np.linalg.norm(ray)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, dtype=float) * angle)
    return R


def board_poses(camera: CameraModel, board: BoardSpec, n: int, rng: np.random.Generator, *,
                tilt_deg: tuple[float, float] = (15.0, 40.0), roll_deg: float = 20.0,
                fill: tuple[float, float] = (0.35, 0.65), border_px: float = 8.0,
                max_incidence_deg: float = 65.0, min_square_px: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` well-spread board poses (R, t) (p_cam = R @ p_board + t, m) that keep the whole paper in view.

    The image is split into a grid of cells (3 × 3 for n ≤ 9, else 4 × 3, visited in turn, corners first),
    so the boards reach the image corners where distortion is strongest. For each pose the board's centre is
    put on the ray through a random pixel of the cell, at a distance where its diagonal spans `fill` of the
    image width (pinhole estimate at the image centre; 15 % less after every 50 rejected draws); it first
    faces the camera, then is tilted by `tilt_deg` (°, random axis in the board's plane) and turned in its
    plane by up to ±`roll_deg` (°).
    A candidate is accepted if the paper's outline projects at least `border_px` inside the image, every
    corner is seen at less than `max_incidence_deg` from the board's normal, and adjacent inner corners are
    at least `min_square_px` apart. CameraError if a cell cannot be filled in 500 draws.
    """
    if int(n) < 1:
        raise CameraError(f"need at least one board pose, got n={n!r}")
    gx, gy = (3, 3) if n <= 9 else (4, 3)
    cells = [(i, j) for j in range(gy) for i in range(gx)]
    corner_cells = [(0, 0), (gx - 1, 0), (0, gy - 1), (gx - 1, gy - 1)]
    cells = corner_cells + [c for c in cells if c not in corner_cells]
    diag = math.hypot(board.cols, board.rows) * board.square
    centre = np.array([board.cols * board.square / 2, board.rows * board.square / 2, 0.0])
    outline = _edge_points(board.outline(), 8)
    inner = board.object_points()
    cos_max = math.cos(math.radians(max_incidence_deg))
    K, dist = camera.K(), camera.dist()
    out = []
    for k in range(int(n)):
        ci, cj = cells[k % len(cells)]
        for attempt in range(500):
            shrink = 0.85 ** (attempt // 50)  # a board that does not fit is drawn smaller
            u = (ci + rng.uniform()) * camera.width / gx
            v = (cj + rng.uniform()) * camera.height / gy
            ray = cv2.undistortPoints(np.array([[[u, v]]]), K, dist).reshape(2)
            ray = np.array([ray[0], ray[1], 1.0])
            dist_m = camera.fx * diag / (shrink * rng.uniform(*fill) * camera.width) * np.linalg.norm(ray)
            phi = rng.uniform(0, 2 * math.pi)
            tilt = math.radians(rng.uniform(*tilt_deg))
            R = (_look_rotation(ray) @ _axis_angle([math.cos(phi), math.sin(phi), 0.0], tilt)
                 @ _axis_angle([0.0, 0.0, 1.0], math.radians(rng.uniform(-roll_deg, roll_deg))))
            t = dist_m * ray / np.linalg.norm(ray) - R @ centre
            p_out = outline @ R.T + t
            if np.any(p_out[:, 2] <= 0.05):
                continue
            px = _project_cam(camera, p_out)
            if not (np.all(np.isfinite(px)) and px[:, 0].min() >= border_px and px[:, 1].min() >= border_px
                    and px[:, 0].max() <= camera.width - 1 - border_px
                    and px[:, 1].max() <= camera.height - 1 - border_px):
                continue
            p_in = inner @ R.T + t
            if np.min((p_in @ R[:, 2]) / np.linalg.norm(p_in, axis=1)) < cos_max:
                continue
            q = _project_cam(camera, p_in).reshape(board.rows - 1, board.cols - 1, 2)
            step = min(np.linalg.norm(np.diff(q, axis=0), axis=2).min(),
                       np.linalg.norm(np.diff(q, axis=1), axis=2).min())
            if step < min_square_px:
                continue
            out.append((R, t))
            break
        else:
            raise CameraError(f"could not place a board in image cell {ci, cj} in 500 draws; a smaller board "
                              "or a lower fill may fit")
    return out


# ---------------------------------------------------------------------- floor markers


def render_floor_markers(camera: CameraModel, layout: FloorLayout, rng: np.random.Generator,
                         world: World | None = None, *, noise_std: float = 2.0, supersample: int = 4) -> np.ndarray:
    """The roof camera's grey frame (height, width) uint8 of the floor (and `world`'s obstacles, drawn as in
    `twin.camera.render_frame`) with `layout`'s markers lying flat on it (z = 0), each on a white card with a
    one-cell quiet zone."""
    if noise_std < 0:
        raise CameraError(f"noise_std must be non-negative, got {noise_std!r}")
    offs = _offsets(supersample)
    ss = len(offs)
    img = _floor_image(camera, world).copy()
    cells = cv2.aruco.getPredefinedDictionary(layout.dictionary_id).markerSize + 2
    card = layout.size * (cells + 2) / cells
    for m in layout.markers:
        c, s = math.cos(m.theta), math.sin(m.theta)
        corners = marker_corners_body(card) @ np.array([[c, s], [-s, c]]) + [m.x, m.y]
        box = _bounds(camera, camera.project(_edge_points(np.column_stack([corners, np.zeros(4)]))))
        if box is None:
            continue
        u0, u1, v0, v1 = box
        p = plane_from_block(camera, u0, u1, v0, v1, offs, 0.0)
        dx, dy = p[:, 0] - m.x, p[:, 1] - m.y
        xb, yb = c * dx + s * dy, -s * dx + c * dy
        texture = _marker_texture(layout.dictionary_id, m.id)
        nt = texture.shape[0]
        nv, nu = (v1 - v0 + 1) * ss, (u1 - u0 + 1) * ss
        background = np.repeat(np.repeat(img[v0:v1 + 1, u0:u1 + 1], ss, axis=0), ss, axis=1).ravel()
        with np.errstate(invalid="ignore"):
            on_card = (np.abs(xb) <= card / 2) & (np.abs(yb) <= card / 2)
            mx = np.nan_to_num((xb / card + 0.5) * nt - 0.5, nan=-1e6).astype(np.float32).reshape(nv, nu)
            my = np.nan_to_num((0.5 - yb / card) * nt - 0.5, nan=-1e6).astype(np.float32).reshape(nv, nu)
        tex = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()
        val = np.where(on_card, tex, background)
        img[v0:v1 + 1, u0:u1 + 1] = val.reshape(nv // ss, ss, nu // ss, ss).mean(axis=(1, 3))
    return _finish(img, rng, noise_std)
