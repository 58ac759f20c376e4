"""The camera path over a real router: twin camera node -> sense/camera -> localiser node -> sense/pose."""

import math
import threading
import time

import cv2
import numpy as np
import pytest

from schemas import CameraFrame, PlantState, Pose2D, ServiceStatus
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.launch import Stack
from services.vision.camera import CameraModel
from twin.camera import render_frame

pytestmark = pytest.mark.integration

BASE_NS = 1_000_000_000
POSES = [(2.0, 2.0, 0.3), (4.0, 3.0, -1.2), (6.0, 4.5, 2.5), (1.5, 4.0, 3.1), (5.5, 1.5, -2.8)]


def grid_ns(k: int) -> int:
    return BASE_NS + round(k * 1e9 / 30)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class PoseInbox:
    def __init__(self):
        self.got: dict[int, tuple[Pose2D, float]] = {}
        self.all: list[Pose2D] = []
        self.cond = threading.Condition()

    def on_pose(self, msg: Pose2D) -> None:
        with self.cond:
            self.got[msg.stamp_ns] = (msg, time.monotonic())
            self.all.append(msg)
            self.cond.notify_all()

    def wait_stamp(self, stamp: int, timeout: float):
        with self.cond:
            self.cond.wait_for(lambda: stamp in self.got, timeout=timeout)
            return self.got.get(stamp)

    def wait_count(self, n: int, timeout: float) -> int:
        with self.cond:
            self.cond.wait_for(lambda: len(self.all) >= n, timeout=timeout)
            return len(self.all)


def test_twin_frames_give_poses_and_an_occluded_marker_is_counted(tmp_path):
    with Stack(tmp_path / "logs") as stack:
        stack.start_router()
        with Node("probe", "r1", build_config(connect=[stack.endpoint])) as probe:
            inbox = PoseInbox()
            probe.subscribe("sense/pose", inbox.on_pose)
            states = probe.publisher("state/plant")
            stack.start("camera", ["--scenario", "paper-sim", "--occlude-from", "1.0", "--occlude-for", "0.5"],
                        module="twin.camera_node")
            stack.start("localiser", ["--source", "topic"], module="services.localiser.node")
            missing = wait_alive(probe, ["camera", "localiser"], timeout=20)
            assert not missing, {n: p.tail() for n, p in stack.procs.items()}
            time.sleep(0.3)  # let the probe's publisher learn the camera's subscription

            errs, latencies = [], []
            for k, (x, y, th) in enumerate(POSES):
                stamp = grid_ns(k)
                t_pub = time.monotonic()
                states.put(PlantState(stamp_ns=stamp, X=(x, y, th), Xdot=(0.0, 0.0, 0.0)))
                hit = inbox.wait_stamp(stamp, timeout=5.0)
                assert hit is not None, f"no pose for state {k}: {stack.procs['localiser'].tail()}"
                pose, t_rx = hit
                latencies.append(t_rx - t_pub)
                errs.append((math.hypot(pose.x - x, pose.y - y), abs(wrap(pose.theta - th))))
                assert pose.source == "camera" and pose.marker_id == 7
            pos_err = max(e[0] for e in errs)
            ang_err = math.degrees(max(e[1] for e in errs))
            print(f"\ncamera pipeline: max position error {pos_err * 1e3:.2f} mm, max heading error {ang_err:.3f}°, "
                  f"state->pose latency median {np.median(latencies) * 1e3:.1f} ms, max {max(latencies) * 1e3:.1f} ms")
            assert pos_err < 0.01 and ang_err < 1.0, errs

            # 1.0 s <= t - t0 < 1.5 s: the marker is hidden, no pose comes back and the losses are counted.
            hidden = [31, 36, 41]
            for k in hidden:
                states.put(PlantState(stamp_ns=grid_ns(k), X=(3.0, 3.0, 0.5), Xdot=(0.0, 0.0, 0.0)))
                time.sleep(0.15)
            after = grid_ns(50)
            states.put(PlantState(stamp_ns=after, X=(3.0, 3.0, 0.5), Xdot=(0.0, 0.0, 0.0)))
            assert inbox.wait_stamp(after, timeout=5.0) is not None, "poses resume once the marker is visible"
            assert not any(grid_ns(k) in inbox.got for k in hidden)
            status = probe.get("diag/localiser", ServiceStatus, timeout=5.0, wait=True)[0]
            lost = sum(v for key, v in status.extra.items() if key.startswith("lost_"))
            assert lost == len(hidden), status.extra
            cam = probe.get("diag/camera", ServiceStatus, timeout=5.0, wait=True)[0]
            assert cam.extra["occluded_frames"] == len(hidden), cam.extra

            # Bad frames: a wrong size is rejected, bytes that are no JPEG are a lost frame; neither is fatal.
            frames = probe.publisher("sense/camera")
            frames.put(CameraFrame(stamp_ns=grid_ns(60), width=640, height=480, data=b"\xff\xd8"))
            frames.put(CameraFrame(stamp_ns=grid_ns(61), width=1280, height=720, data=b"not a jpeg"))
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                status = probe.get("diag/localiser", ServiceStatus, timeout=2.0, wait=True)[0]
                if status.extra.get("lost_undecodable") == 1 and status.rejected.get("sense/camera") == 1:
                    break
                time.sleep(0.05)
            assert status.extra["lost_undecodable"] == 1 and status.extra["rejected_size"] == 1, status
            assert status.rejected.get("sense/camera") == 1, status
            assert all(stack.procs[n].alive() for n in ("camera", "localiser"))


def test_capture_source_on_a_video_file_gives_poses(tmp_path):
    cam = CameraModel()
    rng = np.random.default_rng(3)
    video = tmp_path / "roof.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (cam.width, cam.height),
                             isColor=False)
    assert writer.isOpened()
    poses = POSES[:3]
    for pose in poses:
        for _ in range(3):
            writer.write(render_frame(cam, None, pose, rng, noise_std=2.0))
    writer.release()

    with Stack(tmp_path / "logs") as stack:
        stack.start_router()
        with Node("probe", "r1", build_config(connect=[stack.endpoint])) as probe:
            inbox = PoseInbox()
            probe.subscribe("sense/pose", inbox.on_pose)
            stack.start("localiser", ["--source", "capture", "--device", str(video), "--loop", "--fps", "60"],
                        module="services.localiser.node")
            assert not wait_alive(probe, ["localiser"], timeout=20), stack.procs["localiser"].tail()
            n = inbox.wait_count(12, timeout=10.0)
            assert n >= 12, f"only {n} poses: {stack.procs['localiser'].tail()}"
            with inbox.cond:
                got = list(inbox.all)
            for p in got:
                err = min(math.hypot(p.x - x, p.y - y) + abs(wrap(p.theta - th)) for x, y, th in poses)
                assert err < 0.01, p
            assert {min(range(3), key=lambda i: math.hypot(p.x - poses[i][0], p.y - poses[i][1])) for p in got} \
                == {0, 1, 2}
