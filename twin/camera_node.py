"""Twin camera node: publishes `sense/camera` (JPEG CameraFrame) rendered at the plant's true pose (issue 6).

Timing
------
Frames follow the plant's clock, not the wall: the grid is t0 + round(k · 1e9 / fps) ns, with t0 the
stamp of the first `state/plant` seen. A state is rendered when it is the first one at or after the
next grid point (so at 200 Hz control rate and 30 fps every 6th or 7th state); the grid then moves
past that state's stamp. The frame carries the state's stamp. A re-sent or older state is ignored.

That is the tick-grid rule of `services.common.ticks.TickGrid`; the estimator runs the same grid in
sim lockstep to know which frames exist, so it can wait for each frame's outcome (a pose or a
`sense/pose_lost`).

Threads
-------
The zenoh callback only picks the grid states and hands them to one worker thread; rendering and
encoding happen on the worker. Wall clock: a one-slot mailbox, so if a new grid state arrives
before the worker took the previous one, the previous one is dropped and counted in the
diagnostics (`extra["dropped_frames"]`). Sim clock: a FIFO that drops nothing (the estimator's
lockstep wait for each frame paces the twin).

Faults for tests: `--occlude-from T --occlude-for D` renders the robot without its marker for grid
states with T ≤ (stamp − t0) / 1e9 < T + D (seconds after the first state), counted in
`extra["occluded_frames"]`. Noise is drawn from one generator seeded by the scenario's seed (0 for a
path scenario), in frame order.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace

import numpy as np

from schemas import CameraFrame, PlantState
from services.common.ticks import TickGrid
from services.runtime.bus import LatestMailbox
from twin.camera import encode_jpeg, render_frame

SERVICE = "camera"


class TwinCamera:
    """Grid picking in the callback, render + encode + publish on a worker thread."""

    def __init__(self, node, camera, world, seed: int, noise: float,
                 occlude: tuple[float, float] | None = None, quality: int = 90, keep_all: bool = False,
                 marker_size: float = 0.20, renderer: str = "fast"):
        self.node, self.camera, self.world = node, camera, world
        self.marker_size = marker_size
        self.rng = np.random.default_rng(seed)
        self.noise, self.quality, self.renderer = noise, quality, renderer
        self.occlude = occlude
        self.grid = TickGrid.per_second(camera.fps)
        self.lock = threading.Lock()
        self.pub = node.publisher("sense/camera")
        node.extra.update(frames=0, dropped_frames=0, occluded_frames=0, render_ms_last=0.0, render_ms_total=0.0,
                          render_cpu_ms_total=0.0)
        self.mailbox = LatestMailbox(self._render, "camera-render", keep_all=keep_all)
        node.subscribe("state/plant", self.on_state)

    @property
    def t0(self) -> int | None:
        return self.grid.t0

    def on_state(self, st: PlantState) -> None:
        """Zenoh callback: keep a state that reaches the next grid point, never render here."""
        with self.lock:
            if not self.grid.offer(st.stamp_ns):
                return
        if self.mailbox.put(st):
            self.node.extra["dropped_frames"] += 1

    def stop(self) -> None:
        self.mailbox.stop()

    def _render(self, st: PlantState) -> None:
        """Worker thread: render at the state's pose, encode, publish."""
        x, y, th = st.X
        show = True
        if self.occlude is not None:
            rel = (st.stamp_ns - self.t0) / 1e9
            show = not (self.occlude[0] <= rel < self.occlude[0] + self.occlude[1])
        t_start, cpu_start = time.perf_counter(), time.thread_time()
        try:
            img = render_frame(self.camera, self.world, (x, y, th), self.rng, noise_std=self.noise,
                               show_marker=show, marker_size=self.marker_size, method=self.renderer)
            data = encode_jpeg(img, self.quality)
        except ValueError as exc:  # CameraError: e.g. a non-finite pose, counted not fatal
            self.node.reject("state/plant", f"cannot render: {exc}")
            return
        self.pub.put(CameraFrame(stamp_ns=st.stamp_ns, width=self.camera.width, height=self.camera.height,
                                 encoding="jpeg", frame_id="roof_camera",
                                 calibration_id=self.camera.calibration_id, data=data))
        self.node.extra["frames"] += 1
        self.node.extra["render_ms_last"] = ms = (time.perf_counter() - t_start) * 1e3  # render + encode + publish
        self.node.extra["render_ms_total"] += ms
        self.node.extra["render_cpu_ms_total"] += (time.thread_time() - cpu_start) * 1e3  # this thread's CPU only
        if not show:
            self.node.extra["occluded_frames"] += 1


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError
    from services.vision.camera import CameraModel
    from twin.catalog import UnknownScenario, resolve

    p = service_parser("cushion camera", "Synthetic roof camera: renders the robot at the plant's pose.")
    p.add_argument("--scenario", default="paper-sim", help="the world to render (a path scenario: no obstacles)")
    p.add_argument("--clock", choices=["sim", "wall"], default="sim",
                   help="the camera follows the plant's stamps; sim renders every frame, wall drops late ones")
    p.add_argument("--camera", metavar="FILE", help="the camera's model: a calibration file (TOML, as the localiser "
                   "reads); default the twin's built-in roof camera (deploy/camera/roof_camera.toml)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second on the plant's clock (default 30)")
    p.add_argument("--marker-size", type=float, default=0.20, help="side of the robot's marker (m, default 0.20)")
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise std (grey levels, default 2)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality 1-100 (default 90)")
    p.add_argument("--renderer", choices=["fast", "reference"], default="fast",
                   help="fast (default) or the reference renderer (the same frames, slower: the benchmarks' "
                        "baseline, twin.camera.render_frame's method)")
    p.add_argument("--occlude-from", type=float, default=None, metavar="T",
                   help="hide the marker from T s after the first state (fault tests)")
    p.add_argument("--occlude-for", type=float, default=1.0, metavar="D", help="for D s (default 1)")
    args = p.parse_args(argv)
    if not (0 < args.fps <= 240) or not math.isfinite(args.fps):
        raise ConfigError(f"--fps must be in (0, 240], got {args.fps:g}")
    if not (0 <= args.noise <= 100):
        raise ConfigError(f"--noise must be in [0, 100] grey levels, got {args.noise:g}")
    if not (0.02 <= args.marker_size <= 0.6):
        raise ConfigError(f"--marker-size must be in [0.02, 0.6] m, got {args.marker_size:g}")
    if not (1 <= args.quality <= 100):
        raise ConfigError(f"--quality must be 1-100, got {args.quality}")
    if args.occlude_from is not None and (args.occlude_from < 0 or args.occlude_for <= 0):
        raise ConfigError("--occlude-from must be >= 0 and --occlude-for > 0")
    try:
        spec = resolve(args.scenario)
    except UnknownScenario as exc:
        raise ConfigError(str(exc)) from None
    world, seed = None, 0
    if spec.kind == "world":
        world, seed = spec.source.world(), int(spec.source.seed)
    occlude = (args.occlude_from, args.occlude_for) if args.occlude_from is not None else None
    try:
        if args.camera:
            from services.vision.calibration import load_calibration

            camera = load_calibration(args.camera)
        else:
            camera = CameraModel()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
        camera = replace(camera, fps=args.fps)
        # Warm the renderer's caches (undistortion map, floor image: ~1 s) before declaring ready, with its own
        # generator so the frames' noise sequence does not depend on it.
        render_frame(camera, world, (camera.mount_x, camera.mount_y, 0.0), np.random.default_rng(0),
                     method=args.renderer)
        cam = TwinCamera(node, camera, world, seed, args.noise, occlude, args.quality,
                         keep_all=args.clock == "sim", marker_size=args.marker_size, renderer=args.renderer)
        node.ready()
        stop.wait()
        cam.stop()
        return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
