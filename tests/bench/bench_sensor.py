"""Benchmark: the roof camera's sensor tail (exposure + noise + rounding + clipping), old numpy vs `twin.sensor`.

The old tail is the one `render_frame` ends with (a fresh `standard_normal` frame, then rint/clip/astype);
the new one is `twin.sensor.shared_sensor(shape).apply(img, exposure, noise_std=..., rng=rng)` (one
`cv2.addWeighted` over a precomputed bank). Both run on the same float32 1280 × 720 frame (a render of the
default room), timed one call at a time with perf_counter_ns, the variants interleaved call by call (a change of
load on the machine then hits them alike; it also means the new tail reads its inputs from memory, not from a
cache the previous call warmed). Reported are medians and p90 (ms) side by side and their ratio (old / new), with
OpenCV's default thread count and with one thread (the camera runs beside a whole stack on 2 cores). Also
reported: `twin.camera.render_frame` as it is now with noise and without, and an estimate of render with the new tail
(render without noise − the old noiseless tail + the new tail).

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_sensor [--frames 200] [--noise 2] [--exposure 1] [--seed 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import cv2
import numpy as np

from services.vision.camera import CameraModel
from twin.camera import render_frame
from twin.sensor import shared_sensor
from twin.world import Box, Circle, World


def old_tail(img: np.ndarray, exposure: float, noise_std: float, rng: np.random.Generator) -> np.ndarray:
    """Verbatim the end of the camera's render (now `render_frame`) before twin.sensor."""
    img = img * exposure
    if noise_std > 0:
        img = img + np.float32(noise_std) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def timed(fns, n: int) -> list[np.ndarray]:
    """ms per call of each function, called in turn n times (interleaved, so a load change hits all alike)."""
    out = np.empty((len(fns), n))
    for i in range(n):
        for j, fn in enumerate(fns):
            t0 = time.perf_counter_ns()
            fn()
            out[j, i] = time.perf_counter_ns() - t0
    return list(out / 1e6)


def stats(ms: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_sensor", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200, help="timed calls per variant (default 200)")
    p.add_argument("--noise", type=float, default=2.0, help="noise std, grey levels (default 2)")
    p.add_argument("--exposure", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.frames < 1 or args.noise <= 0 or args.exposure <= 0:
        print("error: --frames ≥ 1, --noise > 0 and --exposure > 0 are needed", file=sys.stderr)
        return 2

    cam = CameraModel()
    world = World(8.0, 6.0, (Box((2.0, 4.5), (1.2, 0.6)), Circle((5.0, 4.0), 0.4)))
    rng = np.random.default_rng(args.seed)
    pose = (3.0, 2.5, 0.4)
    img = render_frame(cam, world, pose, rng, noise_std=0.0).astype(np.float32)  # also warms the renderer's caches
    t0 = time.perf_counter_ns()
    sensor = shared_sensor(img.shape)
    bank_ms = (time.perf_counter_ns() - t0) / 1e6
    u8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    threads0 = cv2.getNumThreads()
    e, s = args.exposure, args.noise
    n = args.frames

    rows: dict[str, dict] = {}
    try:
        for label, nthreads in (("default", threads0), ("1", 1)):
            cv2.setNumThreads(nthreads)
            old, new, new_u8 = map(stats, timed([lambda: old_tail(img, e, s, rng),
                                                 lambda: sensor.apply(img, e, noise_std=s, rng=rng),
                                                 lambda: sensor.apply(u8, e, noise_std=s, rng=rng)], n))
            rows[label] = {"cv2_threads": int(cv2.getNumThreads()), "old_ms": old, "new_ms": new,
                           "new_uint8_input_ms": new_u8, "ratio_old_over_new": old["median"] / new["median"]}
        cv2.setNumThreads(threads0)
        poses = [(rng.uniform(0.5, 7.5), rng.uniform(0.5, 5.5), rng.uniform(-np.pi, np.pi)) for _ in range(32)]
        it = iter(range(10**9))
        render_noise, render_clean, old_clean = map(stats, timed(
            [lambda: render_frame(cam, world, poses[next(it) % 32], rng, noise_std=s),
             lambda: render_frame(cam, world, poses[next(it) % 32], rng, noise_std=0.0),
             lambda: old_tail(img, e, 0.0, rng)], max(10, n // 4)))
    finally:
        cv2.setNumThreads(threads0)
    est = render_clean["median"] - old_clean["median"] + rows["default"]["new_ms"]["median"]
    # the two tails agree up to ±1 at float ties
    a, b = old_tail(img, e, 0.0, rng), sensor.apply(img, e, noise_std=0.0)
    out = {
        "image": [cam.width, cam.height],
        "frames": n,
        "noise_std": s,
        "exposure": e,
        "bank_frames": sensor.bank_frames,
        "bank_mb": sensor.bank.nbytes / 2**20,
        "bank_build_ms": bank_ms,
        "tail": rows,
        "render_now_ms": render_noise,
        "render_now_no_noise_ms": render_clean,
        "render_with_new_tail_ms_estimate": est,
        "render_ratio_now_over_estimate": render_noise["median"] / est,
        "noiseless_tail_identical": bool(np.array_equal(a, b)),
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"sensor tail on {cam.width}x{cam.height} float32, noise std {s:g}, exposure {e:g}, {n} calls each "
          f"(opencv {cv2.__version__}, numpy {np.__version__})")
    print(f"  bank: {sensor.bank_frames} frames, {out['bank_mb']:.1f} MB, built once in {bank_ms:.1f} ms")
    print(f"  {'cv2 threads':<12} {'old median':>11} {'old p90':>8} {'new median':>11} {'new p90':>8} "
          f"{'uint8 in':>9} {'old/new':>8}")
    for r in rows.values():
        print(f"  {r['cv2_threads']:<12} {r['old_ms']['median']:>8.3f} ms {r['old_ms']['p90']:>5.3f} ms "
              f"{r['new_ms']['median']:>8.3f} ms {r['new_ms']['p90']:>5.3f} ms "
              f"{r['new_uint8_input_ms']['median']:>6.3f} ms {r['ratio_old_over_new']:>7.1f}×")
    print(f"  render now: {render_noise['median']:.2f} ms (noise {s:g}), {render_clean['median']:.2f} ms (no noise); "
          f"with the new tail ≈ {est:.2f} ms ({out['render_ratio_now_over_estimate']:.2f}× faster)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
