"""Camera feedback's checks before a run: the roof camera must see wherever the scenario may take the robot.

`--camera-fit` mounts the twin's lens over the scenario's area instead, as low as it sees all of it, with a
marker sized for that height.
"""

from __future__ import annotations

import argparse

import numpy as np

from services.common.limits import MARKER_HEIGHT
from services.runtime.errors import ConfigError

CAMERA_MIN_MARKER_PX = 20  # px: the 4x4 ArUco marker's 6 cells need ~3 px each
CAMERA_VIEW_MARGIN_PX = 10  # px: most of the marker's black square (27 px wide at 3 m) inside the image


def camera_area(spec) -> tuple[np.ndarray, tuple[float, float, float, float], str]:
    """Where the scenario may take the robot: outline points (N, 2) (m), their box (x0, y0, x1, y1) (m) and a
    description. A world: the room, every pose 0.1 m clear of the walls (closer is a collision, which stops
    the run anyway); a fixed path: its points."""
    if spec.kind == "world":
        w, h, r = spec.source.room[0], spec.source.room[1], spec.source.robot_radius + 0.1
        from services.vision.camera import rect_outline

        return rect_outline(r, r, w - r, h - r), (r, r, w - r, h - r), f"room {w:g} × {h:g} m"
    ts = np.linspace(0.0, spec.source.duration, 401)
    pts = np.array([spec.source.sample(t)[0][:2] for t in ts])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return pts, (lo[0], lo[1], hi[0], hi[1]), f"path (x {lo[0]:.1f}–{hi[0]:.1f} m, y {lo[1]:.1f}–{hi[1]:.1f} m)"


def fit_camera(args: argparse.Namespace, spec):
    """`--camera-fit`: (the twin's lens mounted over the scenario's area as low as it sees all of it, the marker
    size in m that spans 27 px under it); refused when the marker would be too small to read."""
    from services.vision.camera import CameraError, camera_for_room, marker_size_for

    _, (x0, y0, x1, y1), what = camera_area(spec)
    pad = 0.0 if spec.kind == "world" else 0.45  # m; a path: its points are poses, keep the robot's top in view
    try:
        if spec.kind == "world":
            cam = camera_for_room(spec.source.room[0], spec.source.room[1], x0, MARKER_HEIGHT)
        else:
            cam = camera_for_room(x1 - x0 + 2 * pad, y1 - y0 + 2 * pad, pad, MARKER_HEIGHT,
                                  origin=(x0 - pad, y0 - pad))
    except CameraError as exc:
        raise ConfigError(f"--camera-fit: {exc}") from None
    size = marker_size_for(cam, MARKER_HEIGHT)
    px = size * cam.fx / (cam.mount_height - MARKER_HEIGHT)
    if px < CAMERA_MIN_MARKER_PX:
        raise ConfigError(f"--camera-fit: a camera that sees the whole {what} of scenario {args.scenario} hangs "
                          f"{cam.mount_height:.1f} m up, where a {size:g} m marker is {px:.0f} px wide (the localiser "
                          f"needs ≥ {CAMERA_MIN_MARKER_PX} px)")
    return cam, size


def check_camera_view(args: argparse.Namespace, spec) -> None:
    """Camera feedback needs the robot's marker in view wherever the scenario may take it (`camera_area`),
    inside the image with a margin. Otherwise the run would lose the camera mid-way: refuse it before
    anything starts. With `--camera-fit` sets `args.fitted_camera` and `args.marker_size` (m)."""
    from services.vision.calibration import load_calibration
    from services.vision.camera import CameraModel, in_view

    if args.camera_fit:
        cam, args.marker_size = fit_camera(args, spec)
        args.fitted_camera = cam
    else:
        try:
            cam = load_calibration(args.calibration) if args.calibration else CameraModel()
        except ValueError as exc:
            raise ConfigError(f"--calibration: {exc}") from None
    pts, _, what = camera_area(spec)
    if not in_view(cam, pts, MARKER_HEIGHT, CAMERA_VIEW_MARGIN_PX).all():
        raise ConfigError(f"--feedback camera: the roof camera ({cam.calibration_id}) does not see the whole "
                          f"{what} of scenario {args.scenario}; use a scenario inside its view (eq28-room, clutter), "
                          "--camera-fit, or --calibration for a camera that covers it")
