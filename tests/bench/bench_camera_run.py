"""Benchmark: the loop closed through the camera, before and after the fast camera chain, against the true state.

`cushion run --scenario eq28-room` three times per repeat, side by side in one invocation, all without the
recorder: with `--feedback state` (no camera), with `--feedback camera` on the reference chain (the twin
camera's `--renderer reference`, every pixel of the robot's box supersampled, and the localiser's
`--no-track`, the whole frame searched: the chain as it was) and on the default chain (the fast renderer,
the tracking localiser). Every frame is rendered on the sim clock. Reported per run: wall time, real-time
factor, the CPU seconds of each process (sampled from /proc while it runs), the camera's and localiser's
own time per frame, tracking RMSE and the estimate's error (a fast wrong run shows); and the ratios
reference / fast.

The limit the goal (≥ 4× real time) is measured against: render + encode + decode + locate per frame
in-process (CPU time, the same frames along eq28-room's path, both chains), and the real-time factor it
allows at the camera's 30 fps run serially (1 frame every 1/30 s of sim time).

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_camera_run [--repeat 1] [--duration 68] [--frames 120] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

CHAINS = ("reference", "fast")


class CpuSampler:
    """CPU seconds (user + system) of this process's children, by module, sampled from /proc every `period` s."""

    def __init__(self, period: float = 0.2):
        self.period, self.stop_ev = period, threading.Event()
        self.cpu: dict[int, tuple[str, float]] = {}
        self.tick = os.sysconf("SC_CLK_TCK")
        from services.common.registry import SERVICES

        self.names = {e.module: n for n, e in SERVICES.items() if e.module}  # module -> service
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> CpuSampler:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_ev.set()
        self.thread.join()

    def _loop(self) -> None:
        me = os.getpid()
        while not self.stop_ev.is_set():
            for d in Path("/proc").iterdir():
                if not d.name.isdigit():
                    continue
                try:
                    stat = (d / "stat").read_text()
                    fields = stat[stat.rindex(")") + 2:].split()
                    if int(fields[1]) != me:  # ppid
                        continue
                    pid = int(d.name)
                    name = self.cpu[pid][0] if pid in self.cpu else None
                    if name not in self.names.values():  # before its exec a child shows our cmdline, a zombie none
                        argv = (d / "cmdline").read_bytes().split(b"\0")
                        module = argv[argv.index(b"-m") + 1].decode() if b"-m" in argv else d.name
                        name = self.names.get(module, module)
                    self.cpu[pid] = (name, (int(fields[11]) + int(fields[12])) / self.tick)
                except (OSError, ValueError, IndexError):
                    continue
            self.stop_ev.wait(self.period)

    def by_name(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name, s in self.cpu.values():
            out[name] = out.get(name, 0.0) + s
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def reference_stack(d: Path) -> Path:
    """A copy of deploy/stacks/twin.toml in `d` whose camera renders with the reference renderer and whose
    localiser searches every frame whole: the camera chain as it was before the fast one."""
    from services.runtime.config import DEPLOY_DIR

    text = (DEPLOY_DIR / "stacks" / "twin.toml").read_text()
    clock = '"--clock", "{clock}",'
    for name, old, new in (("camera", clock, clock + ' "--renderer", "reference",'),
                           ("localiser", "args = [" + clock, "args = [" + clock + ' "--no-track",')):
        head, sep, tail = text.partition(f'name = "{name}"')
        assert sep and old in tail.split("[[service]]")[0], f"the {name} service's args changed in twin.toml"
        text = head + sep + tail.replace(old, new, 1)
    text = text.replace('"../params/', f'"{DEPLOY_DIR / "params"}/')
    path = d / "stack-reference.toml"
    path.write_text(text)
    return path


def in_process(frames: int) -> dict[str, dict[str, float]]:
    """Median CPU ms per frame of render, encode, decode and locate on both chains, the same frames along the
    eq28-room path (the batch run's poses, 30 fps)."""
    import numpy as np

    from services.localiser import Localiser, decode_jpeg
    from services.sim.batch import simulate
    from services.vision.camera import CameraModel
    from twin.camera import encode_jpeg, render_frame

    sim = simulate("eq28-room", "paper-safe", t_end=frames / 30.0 + 0.1)
    poses = sim.X[np.round(np.arange(frames) * 200 / 30).astype(int)]  # the 30 fps grid on the 200 Hz ticks
    cam = CameraModel()
    locs = {chain: Localiser(cam, track=chain == "fast") for chain in CHAINS}
    rngs = {chain: np.random.default_rng(0) for chain in CHAINS}
    t = {chain: {k: [] for k in ("render", "encode", "decode", "locate")} for chain in CHAINS}
    for chain in CHAINS:  # the caches (floor image, pixel rays) are built once, before timing
        render_frame(cam, None, tuple(poses[0]), np.random.default_rng(1), method=chain)
    rounds = 4  # the chains alternate in blocks of frames, so a change of the machine's load hits both alike
    # (blocks, not frame by frame: each chain keeps its own working set warm, as in its own process)
    for r in range(rounds):
        for chain in CHAINS:
            for p in poses[r * len(poses) // rounds:(r + 1) * len(poses) // rounds]:
                c0 = time.process_time()
                img = render_frame(cam, None, tuple(p), rngs[chain], method=chain)
                c1 = time.process_time()
                data = encode_jpeg(img, 90)
                c2 = time.process_time()
                gray = decode_jpeg(data)
                c3 = time.process_time()
                locs[chain].locate(gray)
                c4 = time.process_time()
                for k, a, b in (("render", c0, c1), ("encode", c1, c2), ("decode", c2, c3), ("locate", c3, c4)):
                    t[chain][k].append((b - a) * 1e3)
    out = {}
    for chain in CHAINS:
        med = {f"{k}_ms": float(np.median(v)) for k, v in t[chain].items()}
        med["total_ms"] = float(np.median(np.sum([t[chain][k] for k in t[chain]], axis=0)))
        med["real_time_limit"] = (1e3 / 30.0) / med["total_ms"]  # sim s per wall s if the chain ran alone, serially
        med["located"] = int(locs[chain].counts["located"])
        out[chain] = med
    return out


def one_run(fb: str, chain: str | None, duration: float | None, d: Path, attempts: int = 2) -> dict:
    """One run and its figures; a failed run (exit 1: on a loaded machine, e.g. the router stalled) is tried once
    more, and the failures of the earlier attempt are kept in "retried"."""
    retried = []
    for attempt in range(attempts):
        try:
            out = _one_run(fb, chain, duration, d / f"attempt{attempt}")
        except RuntimeError as exc:
            if attempt + 1 == attempts:
                raise
            retried.append(str(exc))
            continue
        out["retried"] = retried
        return out
    raise AssertionError("unreachable")


def _one_run(fb: str, chain: str | None, duration: float | None, d: Path) -> dict:
    from services.run.cli import parser, run

    d.mkdir(parents=True, exist_ok=True)

    argv = ["--scenario", "eq28-room", "--feedback", fb, "--no-record", "--out", str(d / f"{fb}-{chain}")]
    if duration is not None:
        argv += ["--duration", str(duration)]
    if chain == "reference":
        argv += ["--stack", str(reference_stack(d))]
    seen = {}
    with CpuSampler() as cpu:
        code, s = run(parser().parse_args(argv), on_started=lambda stack, watch: seen.setdefault("watch", watch))
    if code == 1:  # an e-stop (3) is reported: a chain too slow for its lockstep waits coasts and may be stopped
        raise RuntimeError(f"{fb} {chain or ''} run failed: {s['failures']}")
    diags = seen["watch"].diags if "watch" in seen else {}
    cam_x = diags["camera"].extra if "camera" in diags else {}
    loc_x = diags["localiser"].extra if "localiser" in diags else {}
    est_x = diags["estimator"].extra if "estimator" in diags else {}
    frames = max(1.0, float(cam_x.get("frames", 0)))
    located = max(1.0, float(loc_x.get("frames", 0)))
    return {"summary": s, "exit": code, "wall_s": s["wall_time_s"], "cpu_s": cpu.by_name(),
            "camera_ms_per_frame": cam_x.get("render_ms_total", 0.0) / frames if cam_x else None,
            "camera_cpu_ms_per_frame": cam_x.get("render_cpu_ms_total", 0.0) / frames if cam_x else None,
            "localiser_cpu_ms_per_frame": loc_x.get("locate_cpu_ms_total", 0.0) / located if loc_x else None,
            "localiser_ms_per_frame": loc_x.get("locate_ms_total", 0.0) / located if loc_x else None,
            "window_searches": loc_x.get("window_searches"), "full_searches": loc_x.get("full_searches"),
            "estimator_frame_wait_s": est_x.get("frame_wait_s")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_camera_run", description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--duration", type=float, default=None, help="run length (s of sim time), default the scenario's")
    p.add_argument("--frames", type=int, default=120, help="frames of the in-process figure (default 120)")
    p.add_argument("--no-reference", action="store_true", help="skip the reference chain's run (the slow one)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.repeat < 1 or args.frames < 1:
        print("error: --repeat and --frames must be at least 1", file=sys.stderr)
        return 2
    kinds = [("state", None)] + [("camera", c) for c in CHAINS if not (args.no_reference and c == "reference")]
    runs: dict[str, list[dict]] = {}
    for _ in range(args.repeat):
        for fb, chain in kinds:
            with tempfile.TemporaryDirectory() as d:
                runs.setdefault(chain or fb, []).append(one_run(fb, chain, args.duration, Path(d)))
    chain_cost = in_process(args.frames)
    out: dict = {"scenario": "eq28-room", "repeat": args.repeat, "in_process": chain_cost, "runs": {}}
    for key, rs in runs.items():
        wall = statistics.median(r["wall_s"] for r in rs)
        s = rs[-1]["summary"]
        est = s.get("estimator", {})
        out["runs"][key] = {
            "wall_s": [r["wall_s"] for r in rs], "sim_time_s": s["sim_time_s"],
            "real_time_factor": s["sim_time_s"] / wall,
            "cpu_s": rs[-1]["cpu_s"], "camera_ms_per_frame": rs[-1]["camera_ms_per_frame"],
            "localiser_ms_per_frame": rs[-1]["localiser_ms_per_frame"],
            "camera_cpu_ms_per_frame": rs[-1]["camera_cpu_ms_per_frame"],
            "localiser_cpu_ms_per_frame": rs[-1]["localiser_cpu_ms_per_frame"],
            "window_searches": rs[-1]["window_searches"], "full_searches": rs[-1]["full_searches"],
            "estimator_frame_wait_s": rs[-1]["estimator_frame_wait_s"],
            "exit": [r["exit"] for r in rs], "retried": [f for r in rs for f in r["retried"]],
            "frame_waits_timed_out": est.get("frame_waits_timed_out"),
            "frames": s["messages"].get("sense/camera"), "rmse": s["rmse"], "max_abs_theta_dot": s["max_abs_theta_dot"],
            "estimate_rmse_position_m": est.get("rmse_position_m"), "estimate_max_position_error_m":
                est.get("max_position_error_m"), "estimate_rmse_theta_rad": est.get("rmse_theta_rad"),
        }
    r = out["runs"]
    ratios = {"in_process_total_reference_over_fast":
                  chain_cost["reference"]["total_ms"] / chain_cost["fast"]["total_ms"],
              "in_process_render_reference_over_fast":
                  chain_cost["reference"]["render_ms"] / chain_cost["fast"]["render_ms"],
              "in_process_locate_reference_over_fast":
                  chain_cost["reference"]["locate_ms"] / chain_cost["fast"]["locate_ms"]}
    if "reference" in r:
        ratios["wall_reference_over_fast"] = statistics.median(r["reference"]["wall_s"]) / statistics.median(
            r["fast"]["wall_s"])
    ratios["wall_fast_over_state"] = statistics.median(r["fast"]["wall_s"]) / statistics.median(r["state"]["wall_s"])
    out["ratios"] = ratios
    out["goal_real_time_factor"] = 4.0
    out["meets_goal"] = bool(r["fast"]["real_time_factor"] >= 4.0)
    if args.json:
        print(json.dumps(out))
        return 0
    cols = [k for k in ("state", "reference", "fast") if k in r]
    print(f"eq28-room, {r['fast']['sim_time_s']:.1f} s of sim time, median of {args.repeat}; camera chains: "
          "reference (reference renderer, whole-frame search) and fast")
    print(f"{'':28}" + "".join(f"{c:>14}" for c in cols))

    def row(label, fmt, get):
        vals = []
        for c in cols:
            v = get(r[c])
            vals.append(f"{'-':>14}" if v is None else f"{fmt.format(v):>14}")
        print(f"  {label:26}" + "".join(vals))

    row("wall (s)", "{:.2f}", lambda x: statistics.median(x["wall_s"]))
    row("real-time factor", "{:.2f}x", lambda x: x["real_time_factor"])
    row("camera ms/frame (in run)", "{:.2f}", lambda x: x["camera_ms_per_frame"])
    row("  of it CPU (worker thread)", "{:.2f}", lambda x: x["camera_cpu_ms_per_frame"])
    row("localiser ms/frame (in run)", "{:.2f}", lambda x: x["localiser_ms_per_frame"])
    row("  of it CPU (worker thread)", "{:.2f}", lambda x: x["localiser_cpu_ms_per_frame"])
    row("frames", "{}", lambda x: x["frames"])
    row("frame waits timed out", "{:.0f}", lambda x: x["frame_waits_timed_out"])
    row("estimator waiting (s wall)", "{:.2f}", lambda x: x["estimator_frame_wait_s"])
    row("exit code (last)", "{}", lambda x: x["exit"][-1])
    row("runs retried", "{}", lambda x: len(x["retried"]))
    row("RMSE x (m)", "{:.3e}", lambda x: x["rmse"]["x"])
    row("RMSE y (m)", "{:.3e}", lambda x: x["rmse"]["y"])
    row("max |θ̇| (rad/s)", "{:.4f}", lambda x: x["max_abs_theta_dot"])
    row("estimate rms (mm)", "{:.4f}", lambda x: None if x["estimate_rmse_position_m"] is None
        else x["estimate_rmse_position_m"] * 1e3)
    row("estimate max (mm)", "{:.4f}", lambda x: None if x["estimate_max_position_error_m"] is None
        else x["estimate_max_position_error_m"] * 1e3)
    names = sorted({n for c in cols for n in r[c]["cpu_s"]}, key=lambda n: -max(r[c]["cpu_s"].get(n, 0) for c in cols))
    for n in names:
        row(f"cpu {n} (s)", "{:.2f}", lambda x, n=n: x["cpu_s"].get(n))
    print("in-process, CPU ms per frame (median), along the path:")
    print(f"{'':28}" + "".join(f"{c:>14}" for c in CHAINS) + f"{'×faster':>10}")
    for k in ("render_ms", "encode_ms", "decode_ms", "locate_ms", "total_ms", "real_time_limit"):
        a, b = chain_cost["reference"][k], chain_cost["fast"][k]
        ratio = b / a if k == "real_time_limit" else a / b  # how many times faster the fast chain is
        print(f"  {k:26}{a:14.2f}{b:14.2f}{ratio:10.2f}")
    for k, v in ratios.items():
        print(f"  {k} {v:.2f}")
    print(f"  goal ≥ 4x real time: fast {r['fast']['real_time_factor']:.2f}x "
          f"({'met' if out['meets_goal'] else 'not met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
