"""Benchmark: camera localiser throughput on 1280 × 720 rendered frames, against the camera's 30 fps.

Frames of the twin's roof camera (`twin.camera.render_frame`, default calibration) are rendered at random
poses across an 8 × 6 m room (each also with the reference renderer, timed side by side and compared pixel
for pixel), JPEG-encoded (quality 90), then each is decoded and located
(`services.localiser.core.Localiser.locate_jpeg`), timed on its own with perf_counter_ns. Reported: the
median render time per frame (ms), the median decode and locate times (ms), the localiser's frames per
second (1 / median(decode + locate); goal ≥ 100 fps, the camera gives 30), and the accuracy on the same
frames so a fast wrong answer shows. Then frames along a path, located by a tracking localiser (the default)
and by one searching every frame whole: locate time and accuracy side by side.

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_localiser [--frames 100] [--seed 0] [--quality 90] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time

import cv2
import numpy as np

from services.localiser import Localiser, decode_jpeg
from services.vision.camera import CameraModel
from twin.camera import encode_jpeg, render_frame
from twin.world import Box, Circle, World

GOAL_FPS = 100.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_localiser", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100, help="frames to render and locate (default 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quality", type=int, default=90, help="JPEG quality (default 90)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.frames < 1:
        print("error: --frames must be at least 1", file=sys.stderr)
        return 2

    cam = CameraModel()
    world = World(8.0, 6.0, (Box((2.0, 4.5), (1.2, 0.6)), Circle((5.0, 4.0), 0.4)))
    loc = Localiser(cam)
    rng = np.random.default_rng(args.seed)
    render_frame(cam, world, (4.0, 3.0, 0.0), rng)  # builds the cached floor image and pixel-ray map
    render_frame(cam, world, (4.0, 3.0, 0.0), np.random.default_rng(0), method="reference")
    render_ns, decode_ns, locate_ns, pos_err, head_err = [], [], [], [], []
    ref_ns, same = [], 0
    for _ in range(args.frames):
        pose = (rng.uniform(0.5, 7.5), rng.uniform(0.5, 5.5), rng.uniform(-math.pi, math.pi))
        twin = np.random.default_rng()
        twin.bit_generator.state = rng.bit_generator.state  # the reference renders the same noise, off the sequence
        t0 = time.perf_counter_ns()
        img = render_frame(cam, world, pose, rng)
        render_ns.append(time.perf_counter_ns() - t0)
        t0 = time.perf_counter_ns()
        ref = render_frame(cam, world, pose, twin, method="reference")
        ref_ns.append(time.perf_counter_ns() - t0)
        same += bool(np.array_equal(img, ref))
        data = encode_jpeg(img, args.quality)
        t0 = time.perf_counter_ns()
        gray = decode_jpeg(data)
        t1 = time.perf_counter_ns()
        est = loc.locate(gray)
        t2 = time.perf_counter_ns()
        decode_ns.append(t1 - t0)
        locate_ns.append(t2 - t1)
        if est is not None:
            pos_err.append(math.hypot(est.x - pose[0], est.y - pose[1]))
            head_err.append(abs((est.theta - pose[2] + math.pi) % (2 * math.pi) - math.pi))
    per_frame = np.median(np.add(decode_ns, locate_ns)) / 1e6
    path = along_path(cam, world, args.quality, min(args.frames, 90))
    out = {
        "frames": args.frames,
        "image": [cam.width, cam.height],
        "jpeg_quality": args.quality,
        "render_ms_median": float(np.median(render_ns) / 1e6),
        "render_reference_ms_median": float(np.median(ref_ns) / 1e6),
        "render_reference_over_fast": float(np.median(ref_ns) / np.median(render_ns)),
        "frames_identical_to_reference": same,
        "decode_ms_median": float(np.median(decode_ns) / 1e6),
        "locate_ms_median": float(np.median(locate_ns) / 1e6),
        "localiser_fps": float(1e3 / per_frame),
        "camera_fps": cam.fps,
        "goal_fps": GOAL_FPS,
        "meets_goal": bool(1e3 / per_frame >= GOAL_FPS),
        "located": int(loc.counts["located"]),
        "position_err_mm_median": float(np.median(pos_err) * 1e3) if pos_err else None,
        "position_err_mm_p99": float(np.percentile(pos_err, 99) * 1e3) if pos_err else None,
        "heading_err_deg_median": float(np.degrees(np.median(head_err))) if head_err else None,
        "heading_err_deg_p99": float(np.degrees(np.percentile(head_err, 99))) if head_err else None,
        "path": path,
        "opencv": cv2.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"localiser on {cam.width}x{cam.height} JPEG q{args.quality}, {args.frames} frames "
              f"(opencv {cv2.__version__})")
        print(f"  render  {out['render_ms_median']:.2f} ms/frame (twin side; reference renderer "
              f"{out['render_reference_ms_median']:.2f} ms, ×{out['render_reference_over_fast']:.1f}; "
              f"{same}/{args.frames} frames identical)")
        print(f"  decode  {out['decode_ms_median']:.2f} ms + locate {out['locate_ms_median']:.2f} ms "
              f"= {out['localiser_fps']:.0f} fps (camera {cam.fps:.0f} fps, goal ≥ {GOAL_FPS:.0f}: "
              f"{'met' if out['meets_goal'] else 'NOT met'})")
        print(f"  located {out['located']}/{args.frames}; position median {out['position_err_mm_median']:.3f} mm, "
              f"p99 {out['position_err_mm_p99']:.3f} mm; heading median {out['heading_err_deg_median']:.3f}°, "
              f"p99 {out['heading_err_deg_p99']:.3f}°")
        print(f"  along a path ({path['frames']} frames, 30 fps):{'':8}tracking   whole frame")
        for k in ("locate_ms_median", "position_err_mm_rms", "position_err_mm_max", "heading_err_deg_rms"):
            print(f"    {k:28}{path['track'][k]:10.4f}{path['whole'][k]:14.4f}")
    return 0


def along_path(cam, world, quality: int, frames: int) -> dict:
    """The same frames along a circle of 2 m round the room's centre at 0.6 m/s (heading along the tangent, 30 fps)
    located by a tracking localiser and one that searches every frame whole: time and accuracy side by side."""
    rng = np.random.default_rng(1)
    poses = [(4.0 + 2.0 * math.cos(a), 3.0 + 2.0 * math.sin(a), a + math.pi / 2)
             for a in 0.01 * np.arange(frames)]  # 0.02 m per frame
    data = [encode_jpeg(render_frame(cam, world, p, rng), quality) for p in poses]
    out: dict = {"frames": frames}
    for key, track in (("track", True), ("whole", False)):
        loc = Localiser(cam, track=track)
        ms, pe, he = [], [], []
        for pose, d in zip(poses, data, strict=True):
            gray = decode_jpeg(d)
            t0 = time.perf_counter_ns()
            est = loc.locate(gray)
            ms.append((time.perf_counter_ns() - t0) / 1e6)
            if est is not None:
                pe.append(math.hypot(est.x - pose[0], est.y - pose[1]))
                he.append(abs((est.theta - pose[2] + math.pi) % (2 * math.pi) - math.pi))
        out[key] = {"locate_ms_median": float(np.median(ms)), "located": len(pe),
                    "position_err_mm_rms": float(np.sqrt(np.mean(np.square(pe))) * 1e3),
                    "position_err_mm_max": float(np.max(pe) * 1e3),
                    "heading_err_deg_rms": float(np.degrees(np.sqrt(np.mean(np.square(he))))),
                    "searches": dict(loc.searches)}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
