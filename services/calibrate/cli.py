"""`cushion calibrate`: camera intrinsics from board images, the floor pose from floor markers, the file.

    cushion calibrate intrinsics --board chessboard|charuco [--cols N] [--rows N] [--square M] [--marker M]
                                 [--dictionary NAME] [--id NAME] [--fps HZ] [--out FILE] IMAGE...
    cushion calibrate floor --intrinsics FILE [--markers deploy/camera/floor_markers.toml] [--id NAME]
                            [--out FILE] IMAGE
    cushion calibrate demo [--out DIR] [--seed S] [--perturb] [--board chessboard|charuco] [--views N]
                           [--frames N]

`intrinsics` finds the board in every image (--cols × --rows squares of --square m; ChArUco markers of
--marker m from --dictionary), fits fx, fy, cx, cy and k1, k2, p1, p2, k3 and, with --out, writes an
intrinsics-only calibration file (no [mount]). `floor` reads such a file (or a full one), finds the layout's
floor markers in one image of the roof camera, solves the camera's pose over the floor and writes the full
calibration file the localiser reads (`cushion localiser --calibration FILE`). `demo` renders a board set
and a floor image with the twin's camera (--perturb: a random other camera drawn from --seed), writes them
as PNGs to --out (default runs/calibrate-demo), runs both steps on the files, writes
DIR/intrinsics.toml and DIR/roof_camera.toml, prints recovered against true parameters and checks the
localiser with the recovered calibration on rendered robot frames. Only `demo` needs the simulator: it
imports `twin` (the renderer) inside its function, so `intrinsics` and `floor` run without it.

Exit codes: 0 calibrated; 1 the images do not allow a calibration (too few views with the board, too few
floor markers); 2 bad arguments, unreadable images or files (one line).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np

from services.common.limits import MARKER_HEIGHT
from services.common.reference import wrap_angle
from services.runtime.config import DEPLOY_DIR, REPO_ROOT, _Parser
from services.runtime.errors import ConfigError
from services.vision.boards import BoardSpec
from services.vision.calibration import (
    CalibrationError,
    load_floor_layout,
    load_intrinsics,
    load_quality,
    save_calibration,
)
from services.vision.camera import CameraError, CameraModel

from . import core

DEFAULT_MARKERS = DEPLOY_DIR / "camera" / "floor_markers.toml"
DEFAULT_DEMO_DIR = REPO_ROOT / "runs" / "calibrate-demo"


def _parser() -> _Parser:
    p = _Parser(prog="cushion calibrate", description="Camera intrinsics from chessboard or ChArUco images, "
                "the roof camera's floor pose from markers at known floor positions -> calibration file.")
    sub = p.add_subparsers(dest="step", required=True, metavar="intrinsics|floor|demo")

    def board_args(q, demo=False):
        d = BoardSpec()
        q.add_argument("--board", choices=["chessboard", "charuco"], default="charuco" if demo else None,
                       required=not demo, help="board type" + (" (default charuco)" if demo else ""))
        q.add_argument("--cols", type=int, default=d.cols, metavar="N",
                       help=f"squares along the board (default {d.cols})")
        q.add_argument("--rows", type=int, default=d.rows, metavar="N",
                       help=f"squares across the board (default {d.rows})")
        q.add_argument("--square", type=float, default=d.square, metavar="M",
                       help=f"side of a square (m, default {d.square})")
        q.add_argument("--marker", type=float, default=d.marker, metavar="M",
                       help=f"ChArUco: side of a marker (m, default {d.marker})")
        q.add_argument("--dictionary", default=d.dictionary, metavar="NAME",
                       help=f"ChArUco: cv2.aruco dictionary (default {d.dictionary})")

    q = sub.add_parser("intrinsics", help="fx, fy, cx, cy and distortion from board images")
    board_args(q)
    q.add_argument("--id", default="calibrated", help="calibration_id written to the file (default calibrated)")
    q.add_argument("--fps", type=float, default=30.0, metavar="HZ",
                   help="the camera's frame rate, metadata (Hz, default 30)")
    q.add_argument("--out", metavar="FILE", help="write the intrinsics-only calibration file here")
    q.add_argument("images", nargs="+", metavar="IMAGE")

    q = sub.add_parser("floor", help="the camera's pose over the floor from floor markers")
    q.add_argument("--intrinsics", required=True, metavar="FILE", help="calibration file with the intrinsics")
    q.add_argument("--markers", default=str(DEFAULT_MARKERS), metavar="FILE",
                   help="floor-marker layout (TOML, default deploy/camera/floor_markers.toml)")
    q.add_argument("--id", help="calibration_id written to the file (default: the intrinsics file's)")
    q.add_argument("--out", metavar="FILE", help="write the full calibration file here")
    q.add_argument("image", metavar="IMAGE")

    q = sub.add_parser("demo", help="render boards and floor markers with a known camera and recover it")
    board_args(q, demo=True)
    q.add_argument("--out", default=str(DEFAULT_DEMO_DIR), metavar="DIR",
                   help="directory for the images and files (default runs/calibrate-demo)")
    q.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    q.add_argument("--perturb", action="store_true", help="a random camera near the twin's instead of its own")
    q.add_argument("--views", type=int, default=15, metavar="N", help="board images to render (default 15)")
    q.add_argument("--frames", type=int, default=20, metavar="N",
                   help="robot frames for the localiser check (default 20)")
    q.add_argument("--markers", default=str(DEFAULT_MARKERS), metavar="FILE", help="floor-marker layout (TOML)")
    return p


def _board(args) -> BoardSpec:
    try:
        return BoardSpec(kind=args.board, cols=args.cols, rows=args.rows, square=args.square, marker=args.marker,
                         dictionary=args.dictionary)
    except CameraError as exc:
        raise ConfigError(f"cushion calibrate: {exc}") from None


def _read_image(path) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"cushion calibrate: image not found: {p}")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise ConfigError(f"cushion calibrate: cannot read {p} as an image")
    return img


def _file_error(exc: CalibrationError) -> ConfigError:
    return ConfigError(f"cushion calibrate: {exc}")


def _save(model: CameraModel, out, **kw) -> None:
    try:
        save_calibration(model, out, **kw)
    except CalibrationError as exc:  # cannot write there: an argument error, exit 2
        raise _file_error(exc) from None


# ---------------------------------------------------------------------- the two steps


def run_intrinsics(paths, board: BoardSpec, *, calibration_id: str, fps: float, out=None, log=print):
    """The `intrinsics` step on image files: (IntrinsicsResult, CameraModel with the default mount)."""
    images = [_read_image(p) for p in paths]
    res = core.calibrate_intrinsics(images, board)  # CalibrationError: exit 1
    log(f"intrinsics from {len(res.used)} of {len(images)} images ({board.kind} {board.cols} × {board.rows} "
        f"squares of {board.square:g} m): rms {res.rms_px:.3f} px over {res.n_points} corners, "
        f"coverage {res.coverage:.2f}")
    s = res.std
    log(f"  fx {res.K[0, 0]:.3f} ± {s['fx']:.3f}  fy {res.K[1, 1]:.3f} ± {s['fy']:.3f}  "
        f"cx {res.K[0, 2]:.3f} ± {s['cx']:.3f}  cy {res.K[1, 2]:.3f} ± {s['cy']:.3f}  (px, ± 1σ from the fit)")
    log("  dist " + "  ".join(f"{k} {v:+.6f}" for k, v in zip(("k1", "k2", "p1", "p2", "k3"), res.dist, strict=True)))
    log("  per view rms (px): " + ", ".join(f"{Path(paths[i]).name} {e:.3f}"
                                            for i, e in zip(res.used, res.per_view_rms_px, strict=True)))
    for i, why in res.rejected:
        log(f"  not used: {paths[i]}: {why}")
    if res.coverage < 0.5:
        log(f"warning: the boards reached only {res.coverage:.0%} of the image; the distortion elsewhere is "
            "extrapolated: add views with the board near the image's edges and corners")
    if res.invertible < 1.0:
        log(f"warning: the fitted distortion folds over in {1 - res.invertible:.0%} of the image (no ray per "
            "pixel there, typically corners no board reached): add views there")
    try:
        model = CameraModel(**res.intrinsics(calibration_id=calibration_id, fps=fps))
    except CameraError as exc:
        raise CalibrationError(f"the fitted intrinsics are not a usable camera: {exc}") from None
    if out is not None:
        meta = {"step": "intrinsics", "board": f"{board.kind} {board.cols}x{board.rows} {board.square:g} m",
                **res.quality()}
        _save(model, out, meta=meta, mount=False)
        log(f"wrote {out} (intrinsics only; next: cushion calibrate floor --intrinsics {out} IMAGE)")
    return res, model


def run_floor(intrinsics_file, markers_file, image_path, *, calibration_id=None, out=None, log=print):
    """The `floor` step on files: the FloorResult (its camera is the full calibration)."""
    try:
        intr = load_intrinsics(intrinsics_file)
        quality = load_quality(intrinsics_file)
        layout = load_floor_layout(markers_file)
    except CalibrationError as exc:
        raise _file_error(exc) from None
    image = _read_image(image_path)
    if image.shape != (intr["height"], intr["width"]):
        raise ConfigError(f"cushion calibrate: {image_path} is {image.shape[1]}×{image.shape[0]}, the intrinsics "
                          f"are for {intr['width']}×{intr['height']}")
    K = np.array([[intr["fx"], 0.0, intr["cx"]], [0.0, intr["fy"], intr["cy"]], [0.0, 0.0, 1.0]])
    dist = np.array([intr[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    res = core.calibrate_floor(image, layout, K, dist, calibration_id=calibration_id or intr["calibration_id"],
                               fps=intr.get("fps", 30.0))
    c = res.camera
    log(f"floor pose from {len(res.marker_ids)} of {len(layout.markers)} markers {list(res.marker_ids)}: "
        f"rms {res.rms_px:.3f} px, max {res.max_px:.3f} px")
    log(f"  mount x {c.mount_x:.4f} m  y {c.mount_y:.4f} m  height {c.mount_height:.4f} m  "
        f"yaw {math.degrees(c.yaw):.3f}°  tilt {math.degrees(c.tilt):.3f}°  roll {math.degrees(c.roll):.3f}°")
    for i, why in res.rejected:
        log(f"  marker {i} not used: {why}")
    if res.missing_ids:
        log(f"  not seen: {list(res.missing_ids)}")
    if out is not None:
        meta = {**{k: v for k, v in quality.items() if k != "step"}, "step": "floor", **res.quality()}
        _save(c, out, meta=meta)
        log(f"wrote {out} (use it: cushion localiser --calibration {out})")
    return res


# ---------------------------------------------------------------------- demo


def _demo(args) -> int:
    """`cushion calibrate demo`: the images are rendered with the twin, imported here only (a robot install
    without the simulator runs the other steps)."""
    from services.localiser.core import Localiser
    from twin import boards
    from twin.camera import render_frame

    board = _board(args)
    if not 4 <= args.views <= 100 or not 0 <= args.frames <= 1000:
        raise ConfigError("cushion calibrate demo: --views must be 4–100 and --frames 0–1000")
    try:
        layout = load_floor_layout(args.markers)
    except CalibrationError as exc:
        raise _file_error(exc) from None
    rng = np.random.default_rng(args.seed)
    true = core.perturbed_camera(rng) if args.perturb else CameraModel()
    out = Path(args.out)
    try:
        (out / "boards").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cushion calibrate demo: cannot create {out}: {exc}") from None
    print(f"rendering {args.views} {board.kind} views and a floor image with the "
          f"{'perturbed' if args.perturb else 'twin default'} camera (seed {args.seed}) into {out}")
    paths = []
    for k, (R, t) in enumerate(boards.board_poses(true, board, args.views, rng)):
        paths.append(out / "boards" / f"board_{k:02d}.png")
        cv2.imwrite(str(paths[-1]), boards.render_board(true, board, R, t, rng))
    floor_png = out / "floor.png"
    cv2.imwrite(str(floor_png), boards.render_floor_markers(true, layout, rng))
    intr_file, cal_file = out / "intrinsics.toml", out / "roof_camera.toml"
    ir, _ = run_intrinsics([str(p) for p in paths], board, calibration_id=f"demo-seed{args.seed}", fps=true.fps,
                           out=intr_file)
    fr = run_floor(intr_file, args.markers, floor_png, out=cal_file)
    rec = fr.camera

    print("\nrecovered against true")
    print(f"  {'parameter':<12} {'true':>12} {'recovered':>12} {'error':>12}")
    for k in ("fx", "fy", "cx", "cy"):
        a, b = getattr(true, k), getattr(rec, k)
        rel = f" ({(b / a - 1) * 100:+.3f} %)" if k in ("fx", "fy") else ""
        print(f"  {k + ' (px)':<12} {a:12.3f} {b:12.3f} {b - a:+12.3f}{rel}")
    for k in ("k1", "k2", "p1", "p2", "k3"):
        a, b = getattr(true, k), getattr(rec, k)
        print(f"  {k:<12} {a:12.6f} {b:12.6f} {b - a:+12.6f}")
    for k, name in (("mount_x", "x (m)"), ("mount_y", "y (m)"), ("mount_height", "height (m)")):
        a, b = getattr(true, k), getattr(rec, k)
        print(f"  {name:<12} {a:12.4f} {b:12.4f} {(b - a) * 1e3:+10.2f} mm")
    for k in ("yaw", "tilt", "roll"):
        a, b = math.degrees(getattr(true, k)), math.degrees(getattr(rec, k))
        print(f"  {k + ' (°)':<12} {a:12.4f} {b:12.4f} {b - a:+12.4f}")
    room = np.array([[x, y, z] for x in np.linspace(0, 8, 33) for y in np.linspace(0, 6, 25) for z in (0.0, 0.6)])
    px = true.project(room)
    px = px[np.all((px >= 0) & (px <= [true.width - 1, true.height - 1]), axis=1)]  # the part in view
    e_room = core.intrinsics_difference_px(true.K(), true.dist(), rec.K(), rec.dist(), px)
    e_img = core.intrinsics_difference_px(true.K(), true.dist(), rec.K(), rec.dist(),
                                          core.image_grid(true.width, true.height))
    print(f"  intrinsics as a whole (one ray, its pixel in the recovered model against the true one): over the "
          f"room's floor and robot tops in view max {e_room.max():.3f} px, rms {math.sqrt(np.mean(e_room ** 2)):.3f} "
          f"px; over the whole image max {e_img.max():.3f} px, rms {math.sqrt(np.mean(e_img ** 2)):.3f} px")
    for z, what in ((0.0, "floor"), (0.6, "robot-top (z = 0.6 m)")):
        g = np.column_stack([room[room[:, 2] == z, :2], np.full(int(np.sum(room[:, 2] == z)), z)])
        px = true.project(g)
        seen = np.all((px >= 0) & (px <= [true.width - 1, true.height - 1]), axis=1)
        err = np.linalg.norm(rec.intersect_plane(px[seen], z) - g[seen, :2], axis=1)
        print(f"  {what} points in view, back through the recovered calibration: max {err.max() * 1e3:.2f} mm, "
              f"rms {math.sqrt(np.mean(err ** 2)) * 1e3:.2f} mm")
    if args.frames:
        loc = Localiser(rec, 0.20, MARKER_HEIGHT)
        errs = []
        for _ in range(args.frames):
            pose = (rng.uniform(1.0, 7.0), rng.uniform(1.0, 5.0), rng.uniform(-math.pi, math.pi))
            est = loc.locate(render_frame(true, None, pose, rng))
            if est is not None:
                errs.append((math.hypot(est.x - pose[0], est.y - pose[1]), abs(wrap_angle(est.theta - pose[2]))))
        e = np.array(errs).reshape(-1, 2)
        if len(e):
            print(f"  localiser with the recovered calibration on {args.frames} frames rendered with the true "
                  f"camera: located {len(e)}, position median {np.median(e[:, 0]) * 1e3:.2f} mm (max "
                  f"{e[:, 0].max() * 1e3:.2f}), heading median {math.degrees(np.median(e[:, 1])):.3f}° (max "
                  f"{math.degrees(e[:, 1].max()):.3f}°)")
        else:
            print(f"  localiser with the recovered calibration located none of {args.frames} frames")
    return 0


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.step == "intrinsics":
            if not (math.isfinite(args.fps) and args.fps > 0):
                raise ConfigError(f"cushion calibrate: --fps must be positive, got {args.fps:g}")
            run_intrinsics(args.images, _board(args), calibration_id=args.id, fps=args.fps, out=args.out)
        elif args.step == "floor":
            run_floor(args.intrinsics, args.markers, args.image, calibration_id=args.id, out=args.out)
        else:
            return _demo(args)
    except CalibrationError as exc:  # the images do not allow a calibration
        print(f"error: cushion calibrate {args.step}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
