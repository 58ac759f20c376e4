"""Localiser node: camera frames → `sense/pose` (Pose2D from the robot's ArUco marker, issue 6).

The same core (`services.localiser.core.Localiser`) behind two frame sources, chosen by `--source`:

- `topic`: subscribes `sense/camera` (the twin's camera, or any JPEG publisher). The zenoh callback
  only checks the frame's size against the calibration and puts it in a one-slot mailbox; a worker
  thread decodes and locates it. A frame replaced before the worker took it is dropped and counted
  (`extra["dropped_frames"]`). The pose keeps the frame's stamp.
- `capture`: `cv2.VideoCapture` on a device index, a video file or a stream URL, converted to grey,
  stamped on the wall clock at read time. A file is paced at `--fps`; `--loop` rewinds it at its end
  (replaying a recording as a camera), otherwise the node stays up and reports the end of the stream.

Every frame gives exactly one message: a located frame one Pose2D on `sense/pose` (x, y, theta,
std = (std_x, std_y, std_theta), source "camera", marker_id), a lost frame one PoseLost on
`sense/pose_lost` with its reason (not_found, wrong_id, partial, implausible, undecodable), also
counted in the diagnostics as `extra["lost_<reason>"]`. So a consumer in sim lockstep (the
estimator) can wait for each frame's outcome instead of a timeout. With `--clock sim` the topic
source keeps every frame in order (FIFO); with `--clock wall` only the newest.

Calibration: `--calibration FILE` (the TOML `cushion calibrate` writes, e.g.
`deploy/camera/roof_camera.toml`); without it the twin camera's default model. A frame whose
width/height do not match the calibration is rejected (`rejected["sense/camera"]`,
`extra["rejected_size"]`), never fatal.
"""

from __future__ import annotations

import threading
import time

from schemas import CameraFrame, Pose2D, PoseLost
from services.common.limits import MARKER_HEIGHT
from services.runtime.bus import LatestMailbox

SERVICE = "localiser"


class PoseWorker:
    """Runs the core on frames and publishes poses; counts every outcome in the node's diagnostics."""

    def __init__(self, node, localiser):
        self.node, self.loc = node, localiser
        self.pub = node.publisher("sense/pose")
        self.pub_lost = node.publisher("sense/pose_lost")
        self.lock = threading.Lock()
        node.extra.update(frames=0, dropped_frames=0, rejected_size=0, locate_ms_last=0.0, locate_ms_total=0.0,
                          locate_cpu_ms_total=0.0, window_searches=0, full_searches=0)
        node.extra.update({f"lost_{s}": 0 for s in localiser.counts if s != "located"})

    def process(self, stamp_ns: int, *, jpeg: bytes | None = None, image=None) -> Pose2D | None:
        from .core import LocaliserError

        t0, c0 = time.perf_counter(), time.thread_time()
        with self.lock:
            try:
                est = self.loc.locate_jpeg(jpeg) if jpeg is not None else self.loc.locate(image)
            except LocaliserError as exc:  # decoded size differs from the calibration
                self.reject_size(str(exc))
                return None
            status = self.loc.last_status
        self.node.extra["frames"] += 1
        self.node.extra["locate_ms_last"] = ms = (time.perf_counter() - t0) * 1e3  # decode + locate
        self.node.extra["locate_ms_total"] += ms
        self.node.extra["locate_cpu_ms_total"] += (time.thread_time() - c0) * 1e3  # this thread's CPU only
        self.node.extra["window_searches"] = self.loc.searches["window"]
        self.node.extra["full_searches"] = self.loc.searches["full"]
        if est is None:
            self.node.extra[f"lost_{status}"] = self.node.extra.get(f"lost_{status}", 0) + 1
            self.pub_lost.put(PoseLost(stamp_ns=stamp_ns, reason=status, marker_id=self.loc.marker_id))
            return None
        return self.pub.put(Pose2D(stamp_ns=stamp_ns, x=est.x, y=est.y, theta=est.theta,
                                   std=(est.std_x, est.std_y, est.std_theta), source="camera",
                                   marker_id=est.marker_id))

    def reject_size(self, reason: str) -> None:
        self.node.extra["rejected_size"] += 1
        self.node.reject("sense/camera", reason)


class TopicSource:
    """`sense/camera` frames: checked in the callback, located on a worker thread."""

    def __init__(self, node, worker: PoseWorker, keep_all: bool = False):
        self.node, self.worker = node, worker
        self.cam = worker.loc.camera
        self.mailbox = LatestMailbox(lambda f: self.worker.process(f.stamp_ns, jpeg=f.data), "localiser",
                                     keep_all=keep_all)
        node.subscribe("sense/camera", self.on_frame)

    def on_frame(self, f: CameraFrame) -> None:
        if (f.width, f.height) != (self.cam.width, self.cam.height):
            self.worker.reject_size(f"frame {f.width}×{f.height} does not match the calibration's "
                                    f"{self.cam.width}×{self.cam.height}")
            return
        if self.mailbox.put(f):
            self.node.extra["dropped_frames"] += 1

    def stop(self) -> None:
        self.mailbox.stop()


def capture_loop(node, worker: PoseWorker, device: str, fps: float, loop: bool, stop: threading.Event) -> int:
    """Read frames from cv2.VideoCapture until stopped; a device that does not open is a fault (exit 1)."""
    import cv2

    src: int | str = int(device) if device.isdigit() else device
    is_file = isinstance(src, str) and "://" not in src
    cap = cv2.VideoCapture(src)
    if not cap.isOpened():
        node.state = "fault"
        node.event(f"cannot open video source {device!r}")
        return 1
    node.ready()
    period = 1.0 / fps
    next_t = time.monotonic()
    try:
        while not stop.is_set():
            ok, frame = cap.read()
            stamp = time.time_ns()
            if not ok:
                if is_file and loop and cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
                    continue
                node.event(f"end of video source {device!r}", level=20)
                stop.wait()
                break
            grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
            h, w = grey.shape[:2]
            cam = worker.loc.camera
            if (w, h) != (cam.width, cam.height):
                worker.reject_size(f"frame {w}×{h} does not match the calibration's {cam.width}×{cam.height}")
            else:
                worker.process(stamp, image=grey)
            if is_file:
                next_t += period
                stop.wait(max(0.0, next_t - time.monotonic()))
    finally:
        cap.release()
    return 0


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from services.vision.camera import CameraModel

    from .core import Localiser

    p = service_parser("cushion localiser", "Camera localiser: ArUco marker on the robot -> sense/pose.")
    p.add_argument("--source", choices=["topic", "capture"], default="topic")
    p.add_argument("--clock", choices=["sim", "wall"], default="wall",
                   help="topic source: sim keeps every frame in order, wall only the newest (default)")
    p.add_argument("--calibration", help="camera calibration file (TOML from `cushion calibrate`); "
                   "default: the twin camera's model")
    p.add_argument("--device", help="capture source: device index, video file or stream URL")
    p.add_argument("--fps", type=float, default=30.0, help="capture source: pace for a video file (default 30)")
    p.add_argument("--loop", action="store_true", help="capture source: rewind a video file at its end")
    p.add_argument("--marker-id", type=int, default=7)
    p.add_argument("--marker-size", type=float, default=0.20, help="marker side (m)")
    p.add_argument("--marker-height", type=float, default=MARKER_HEIGHT, help="marker above the floor (m)")
    p.add_argument("--no-track", dest="track", action="store_false",
                   help="search every frame whole, not a window around the last marker first (the benchmarks' "
                        "baseline; see services.localiser.core)")
    args = p.parse_args(argv)
    if args.source == "capture" and not args.device:
        raise ConfigError("--source capture needs --device (index, file or URL)")
    if not (0 < args.fps <= 1000):
        raise ConfigError(f"--fps must be in (0, 1000], got {args.fps:g}")
    try:
        if args.calibration:
            from services.vision.calibration import load_calibration

            camera = load_calibration(args.calibration)
        else:
            camera = CameraModel()
        loc = Localiser(camera, args.marker_size, args.marker_height, marker_id=args.marker_id, track=args.track)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        worker = PoseWorker(node, loc)
        if args.source == "capture":
            return capture_loop(node, worker, args.device, args.fps, args.loop, stop)
        src = TopicSource(node, worker, keep_all=args.clock == "sim")
        node.ready()
        stop.wait()
        src.stop()
        return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
