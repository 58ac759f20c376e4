"""Benchmark: end-to-end camera latency, plant state → roof-camera frame → localiser pose, over a real zenoh router.

An embedded router and the `camera` (twin.camera_node) and `localiser` (services.localiser.node, `--source topic`)
services run as separate processes, both with `--clock wall` (one-slot mailboxes: the newest frame wins), as
`cushion run` and the integration tests start them (`services.runtime.launch.Stack`). A pose keeps its frame's stamp,
which is the state's. This process is a probe client: a thread publishes `state/plant` at 200 Hz on the wall clock
(stamps `time.time_ns()`, deadline-paced), the robot going round a circle in the room (heading along the
tangent), and it subscribes `sense/camera`, `sense/pose` (and `sense/pose_lost` where the schema has it) on raw
zenoh callbacks that take `perf_counter_ns()` before decoding. Frames and poses are matched to the state by their
stamp. Per frame:

- state → frame: the camera's pick of the grid state, mailbox wait, render, JPEG encode, message encode, transport;
- frame → pose: transport to the localiser, message decode, mailbox wait, JPEG decode, locate, pose transport;
- state → pose: the total.

Only frames of states published in the measured window count (after a warm-up that lasts until the first pose
arrives, plus `--warmup` s). Drops: the frames the camera published against the poses received, with the
services' own counters (camera and localiser mailbox drops, lost frames by reason) read from `diag/<service>`
at the start and the end of the window (±1 frame at the edges).

Baseline without the bus, in this process after the stack has stopped (so on otherwise idle cores): the same
camera model, world, noise and JPEG quality, render + encode, then decode + locate, at poses on the same circle.
The ratios are bus median / in-process median. The probe's own `sense/camera` subscription makes the router send
every frame twice (to the localiser and to the probe); that load is part of what is measured.

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_camera_latency [--seconds 10] [--rate 200] [--scenario paper-sim] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zenoh

from schemas import TOPICS, CameraFrame, PlantState, Pose2D, ServiceStatus, codec
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.launch import Stack

SERVICES = ("camera", "localiser")


def circle_state(t: float, center: tuple[float, float], radius: float, period: float) -> tuple[tuple, tuple]:
    """(X, Xdot) on the circle at t s: counter-clockwise, heading along the tangent."""
    w = 2 * math.pi / period
    a = w * t
    th = math.atan2(math.sin(a + math.pi / 2), math.cos(a + math.pi / 2))
    return ((center[0] + radius * math.cos(a), center[1] + radius * math.sin(a), th),
            (-radius * w * math.sin(a), radius * w * math.cos(a), w))


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def summary(ms) -> dict[str, float | int | None]:
    a = np.asarray(ms, dtype=float)
    if a.size == 0:
        return {"n": 0, "median": None, "p90": None, "p99": None, "max": None}
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class Probe:
    """Publishes states on a thread; records publish / frame / pose times by stamp (perf_counter_ns)."""

    def __init__(self, node: Node, rate: float, center, radius: float, period: float):
        self.node = node
        self.period_ns = round(1e9 / rate)
        self.center, self.radius, self.circle_period = center, radius, period
        self.pub = node.publisher("state/plant")
        self.cond = threading.Condition()
        self.t_pub: dict[int, int] = {}  # stamp -> perf ns at put
        self.truth: dict[int, tuple] = {}
        self.t_frame: dict[int, int] = {}
        self.t_pose: dict[int, tuple[int, Pose2D]] = {}
        self.t_lost: dict[int, int] = {}  # stamp -> perf ns of its `sense/pose_lost`
        self.frame_bytes: list[int] = []
        self.rejected = 0
        self.late_ticks = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="probe-states", daemon=True)
        s = node.session
        self._subs = [s.declare_subscriber(node.keys["sense/camera"], self._on_frame),
                      s.declare_subscriber(node.keys["sense/pose"], self._on_pose)]
        if "sense/pose_lost" in TOPICS:  # a localiser that reports every lost frame
            self._subs.append(s.declare_subscriber(node.keys["sense/pose_lost"], self._on_lost))

    def _on_frame(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            f = codec.decode(CameraFrame, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - count, never raise in a zenoh callback
            self.rejected += 1
            return
        with self.cond:
            self.t_frame[f.stamp_ns] = t
            self.frame_bytes.append(len(f.data))
            self.cond.notify_all()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            p = codec.decode(Pose2D, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            self.rejected += 1
            return
        with self.cond:
            self.t_pose[p.stamp_ns] = (t, p)
            self.cond.notify_all()

    def _on_lost(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter_ns()
        try:
            msg = codec.decode(TOPICS["sense/pose_lost"], sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            self.rejected += 1
            return
        with self.cond:
            self.t_lost[msg.stamp_ns] = t
            self.cond.notify_all()

    def _run(self) -> None:
        t0_wall = time.time_ns()
        next_t = time.perf_counter_ns()
        while not self.stop.is_set():
            stamp = time.time_ns()
            X, Xdot = circle_state((stamp - t0_wall) / 1e9, self.center, self.radius, self.circle_period)
            msg = PlantState(stamp_ns=stamp, X=X, Xdot=Xdot)
            with self.cond:
                self.truth[stamp] = X
                self.t_pub[stamp] = time.perf_counter_ns()
            self.pub.put(msg)
            next_t += self.period_ns
            now = time.perf_counter_ns()
            if now > next_t + self.period_ns:  # more than a tick behind (a stall): skip ahead, do not burst
                self.late_ticks += 1
                next_t = now
            elif next_t > now:
                time.sleep((next_t - now) / 1e9)

    def wait_first_pose(self, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: bool(self.t_pose), timeout=timeout)

    def wait_drained(self, lo: int, hi: int, timeout: float) -> None:
        """Until every frame of a state in [lo, hi) has its pose or its pose_lost, or `timeout` (a frame the
        localiser's mailbox dropped has neither)."""
        def done() -> bool:
            return all(s in self.t_pose or s in self.t_lost for s in self.t_frame if lo <= s < hi)
        with self.cond:
            self.cond.wait_for(done, timeout=timeout)


def diag(node: Node, service: str) -> dict[str, float]:
    got = node.get(f"diag/{service}", ServiceStatus, timeout=3.0, wait=True)
    return dict(got[0].extra) if got else {}


def baseline(scenario: str, poses, quality: int, noise: float) -> dict[str, list[float]]:
    """render + encode, decode + locate, in this process (ms per frame), plus the CameraFrame codec."""
    from services.localiser import Localiser, decode_jpeg
    from services.vision.camera import CameraModel
    from twin.camera import encode_jpeg, render_frame
    from twin.catalog import resolve

    spec = resolve(scenario)
    world, seed = (spec.source.world(), int(spec.source.seed)) if spec.kind == "world" else (None, 0)
    cam = CameraModel()
    loc = Localiser(CameraModel())
    rng = np.random.default_rng(seed)
    render_frame(cam, world, (cam.mount_x, cam.mount_y, 0.0), np.random.default_rng(0))  # caches, as the node does
    out: dict[str, list[float]] = {"render_encode": [], "decode_locate": [], "codec": [], "located": []}
    for pose in poses:
        t0 = time.perf_counter_ns()
        img = render_frame(cam, world, pose, rng, noise_std=noise)
        data = encode_jpeg(img, quality)
        t1 = time.perf_counter_ns()
        wire = codec.encode(CameraFrame(stamp_ns=1, width=cam.width, height=cam.height, data=data))
        codec.decode(CameraFrame, wire)
        t2 = time.perf_counter_ns()
        est = loc.locate(decode_jpeg(data))
        t3 = time.perf_counter_ns()
        out["render_encode"].append((t1 - t0) / 1e6)
        out["codec"].append((t2 - t1) / 1e6)
        out["decode_locate"].append((t3 - t2) / 1e6)
        out["located"].append(float(est is not None))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_camera_latency", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="measured window (s, default 10)")
    p.add_argument("--warmup", type=float, default=1.0, help="states after the first pose before measuring (s)")
    p.add_argument("--rate", type=float, default=200.0, help="state rate (Hz, default 200)")
    p.add_argument("--fps", type=float, default=30.0, help="camera frame rate (default 30)")
    p.add_argument("--scenario", default="paper-sim", help="the camera's world (default paper-sim)")
    p.add_argument("--radius", type=float, default=1.5, help="circle radius (m) about the camera's centre")
    p.add_argument("--period", type=float, default=12.0, help="one turn of the circle (s)")
    p.add_argument("--noise", type=float, default=2.0, help="camera noise std (grey levels)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality")
    p.add_argument("--baseline-frames", type=int, default=100, help="in-process frames (default 100)")
    p.add_argument("--logs", help="keep the services' logs in this folder (default: a temporary one)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if not (args.seconds > 0 and args.warmup >= 0 and 0 < args.rate <= 1000 and 0 < args.fps <= 240
            and args.radius > 0 and args.period > 0 and args.baseline_frames >= 1):
        print("error: bad arguments (see --help)", file=sys.stderr)
        return 2

    from services.vision.camera import CameraModel

    cam_model = CameraModel(fps=args.fps)
    center = (cam_model.mount_x, cam_model.mount_y)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-camera-") as tmp:
        log_dir = Path(args.logs) if args.logs else Path(tmp)
        res = run_stack(args, center, log_dir)
        if isinstance(res, str):
            print(f"error: {res}", file=sys.stderr)
            return 1
    n = args.baseline_frames
    poses = [circle_state(k * args.period / n, center, args.radius, args.period)[0] for k in range(n)]
    base = baseline(args.scenario, poses, args.quality, args.noise)
    base_total = np.add(base["render_encode"], base["decode_locate"])

    lat = res["latency_ms"]
    b = {"render_encode": summary(base["render_encode"]), "decode_locate": summary(base["decode_locate"]),
         "total": summary(base_total), "camera_frame_codec": summary(base["codec"]),
         "located": int(sum(base["located"])), "frames": n}

    def ratio(bus: dict, ref: dict) -> float | None:
        return bus["median"] / ref["median"] if bus["median"] is not None else None

    out = {
        **{k: v for k, v in res.items() if k != "latency_ms"},
        "latency_ms": lat,
        "in_process_ms": b,
        "ratio_bus_over_in_process": {"camera_leg": ratio(lat["state_to_frame"], b["render_encode"]),
                                      "localiser_leg": ratio(lat["frame_to_pose"], b["decode_locate"]),
                                      "total": ratio(lat["state_to_pose"], b["total"])},
        "loadavg_1min": {"before": load_before[0], "after": os.getloadavg()[0]},
        "args": {k: v for k, v in vars(args).items() if k not in ("json", "logs")},
        "cv2_threads": int(cv2.getNumThreads()),
        "opencv": cv2.__version__,
        "zenoh": getattr(zenoh, "__version__", "?"),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print_table(out)
    return 0


def run_stack(args, center, log_dir: Path) -> dict | str:
    """Start router, camera, localiser; measure; stop. A string is the reason it failed."""
    with Stack(log_dir) as stack:
        stack.start_router()
        with Node("probe", "r1", build_config(connect=[stack.endpoint])) as node:
            probe = Probe(node, args.rate, center, args.radius, args.period)
            stack.start("camera", ["--scenario", args.scenario, "--clock", "wall", "--fps", str(args.fps),
                                   "--noise", str(args.noise), "--quality", str(args.quality)])
            stack.start("localiser", ["--source", "topic", "--clock", "wall"])
            missing = wait_alive(node, SERVICES, timeout=30)
            if missing:
                return f"services not up: {sorted(missing)}: " + "; ".join(
                    f"{n}: {stack.procs[n].tail(3)}" for n in SERVICES)
            probe.thread.start()
            try:
                if not probe.wait_first_pose(timeout=30):
                    return "no pose within 30 s: " + "; ".join(f"{n}: {stack.procs[n].tail(3)}" for n in SERVICES)
                probe.stop.wait(args.warmup)  # keep publishing: the warm-up is part of the paced stream
                d0 = {s: diag(node, s) for s in SERVICES}
                lo = time.time_ns()
                t_lo = time.perf_counter()
                probe.stop.wait(args.seconds)  # the measured window, still publishing
                hi = time.time_ns()
                d1 = {s: diag(node, s) for s in SERVICES}
                window_s = time.perf_counter() - t_lo
            finally:
                probe.stop.set()
                probe.thread.join(timeout=5)
            probe.wait_drained(lo, hi, timeout=2.0)
            with probe.cond:
                states = [s for s in probe.t_pub if lo <= s < hi]
                frames = sorted(s for s in probe.t_frame if lo <= s < hi)
                t_pub, t_frame, t_pose = dict(probe.t_pub), dict(probe.t_frame), dict(probe.t_pose)
                truth = dict(probe.truth)
            alive = {n: stack.procs[n].alive() for n in SERVICES}
        codes = stack.stop_all()

    s2f = [(t_frame[s] - t_pub[s]) / 1e6 for s in frames]
    with_pose = [s for s in frames if s in t_pose]
    f2p = [(t_pose[s][0] - t_frame[s]) / 1e6 for s in with_pose]
    s2p = [(t_pose[s][0] - t_pub[s]) / 1e6 for s in with_pose]
    pos_err = [math.hypot(t_pose[s][1].x - truth[s][0], t_pose[s][1].y - truth[s][1]) * 1e3 for s in with_pose]
    head_err = [math.degrees(abs(wrap(t_pose[s][1].theta - truth[s][2]))) for s in with_pose]
    poses_no_frame = [s for s, _ in t_pose.items() if lo <= s < hi and s not in t_frame]

    def delta(service, key):
        return int(d1[service].get(key, 0) - d0[service].get(key, 0))

    lost = {k.removeprefix("lost_"): delta("localiser", k) for k in d1["localiser"] if k.startswith("lost_")}
    return {
        "window_s": window_s,
        "states": len(states),
        "state_hz": len(states) / window_s,
        "late_ticks": probe.late_ticks,
        "frames": len(frames),
        "frame_fps": len(frames) / window_s,
        "poses": len(with_pose),
        "pose_fps": len(with_pose) / window_s,
        "frames_without_pose": len(frames) - len(with_pose),
        "frames_reported_lost": sum(1 for s in frames if s in probe.t_lost),
        "poses_without_frame": len(poses_no_frame),
        "frame_kb_median": float(np.median(probe.frame_bytes) / 1e3) if probe.frame_bytes else None,
        "counters": {"camera_frames": delta("camera", "frames"), "camera_dropped": delta("camera", "dropped_frames"),
                     "localiser_frames": delta("localiser", "frames"),
                     "localiser_dropped": delta("localiser", "dropped_frames"), "localiser_lost": lost},
        "render_ms_last": d1["camera"].get("render_ms_last"),
        "locate_ms_last": d1["localiser"].get("locate_ms_last"),
        "latency_ms": {"state_to_frame": summary(s2f), "frame_to_pose": summary(f2p), "state_to_pose": summary(s2p)},
        "pose_error": {"position_mm_median": float(np.median(pos_err)) if pos_err else None,
                       "position_mm_max": float(max(pos_err)) if pos_err else None,
                       "heading_deg_max": float(max(head_err)) if head_err else None},
        "services_alive_at_end": alive,
        "exit_codes": codes,
        "probe_rejected": probe.rejected,
    }


def print_table(o: dict) -> None:
    a, lat, b, r = o["args"], o["latency_ms"], o["in_process_ms"], o["ratio_bus_over_in_process"]

    def row(label, s, ratio=None):
        if s["median"] is None:
            return f"  {label:<34} (none)"
        tail = f"  {ratio:5.2f}×" if ratio is not None else ""
        return (f"  {label:<34} {s['median']:7.2f} {s['p90']:7.2f} {s['p99']:7.2f} {s['max']:7.2f} {s['n']:6d}"
                + tail)

    print(f"camera latency over zenoh: router + camera + localiser processes, {a['rate']:g} Hz states on the wall "
          f"clock, {a['fps']:g} fps, {o['window_s']:.1f} s measured (opencv {o['opencv']}, "
          f"{o['cv2_threads']} cv2 threads)")
    print(f"  {'ms':<34} {'median':>7} {'p90':>7} {'p99':>7} {'max':>7} {'n':>6}  bus/in-process")
    print(row("state -> frame (bus)", lat["state_to_frame"], r["camera_leg"]))
    print(row("frame -> pose (bus)", lat["frame_to_pose"], r["localiser_leg"]))
    print(row("state -> pose (bus, total)", lat["state_to_pose"], r["total"]))
    print(row("render + encode (in-process)", b["render_encode"]))
    print(row("decode + locate (in-process)", b["decode_locate"]))
    print(row("total (in-process)", b["total"]))
    print(row("CameraFrame encode+decode (info)", b["camera_frame_codec"]))
    c = o["counters"]
    lost = sum(c["localiser_lost"].values())
    print(f"  states {o['states']} ({o['state_hz']:.1f} Hz; {o['late_ticks']} late ticks in the whole run), "
          f"frames {o['frames']} "
          f"({o['frame_fps']:.1f} fps, {o['frame_kb_median']:.0f} kB), poses {o['poses']} ({o['pose_fps']:.1f} fps); "
          f"frames without pose {o['frames_without_pose']} ({o['frames_reported_lost']} reported lost)")
    print(f"  service counters in the window: camera frames {c['camera_frames']}, dropped {c['camera_dropped']}; "
          f"localiser frames {c['localiser_frames']}, dropped {c['localiser_dropped']}, lost {lost} "
          f"{ {k: v for k, v in c['localiser_lost'].items() if v} or ''}")
    e = o["pose_error"]
    if e["position_mm_median"] is not None:
        print(f"  pose error vs the state: position median {e['position_mm_median']:.2f} mm, "
              f"max {e['position_mm_max']:.2f} mm; heading max {e['heading_deg_max']:.3f}°; "
              f"in-process located {b['located']}/{b['frames']}")
    print(f"  services alive at the end {o['services_alive_at_end']}, exit codes {o['exit_codes']}; "
          f"1-min load average {o['loadavg_1min']['before']:.2f} before, {o['loadavg_1min']['after']:.2f} after "
          f"(other work on the cores skews every number)")


if __name__ == "__main__":
    raise SystemExit(main())
