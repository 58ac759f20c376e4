"""Benchmark: the loop closed through the camera against the same run on the twin's true state.

`cushion run --scenario eq28-room` twice per repeat, side by side in one invocation: with
`--feedback state` (the baseline) and with `--feedback camera` (roof camera, localiser and estimator
as three more processes, every frame rendered on the sim clock), both without the recorder. The
report gives each wall time, the ratio camera / state (what the sensing chain costs), the
real-time factor of the camera run, and the tracking RMSE and estimate error of both, so a fast
wrong run shows.

Run by hand or by `make bench` (`python -m tests.bench`); not collected by pytest.

    python -m tests.bench.bench_camera_run [--repeat 1] [--duration 68] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile


def main(argv: list[str] | None = None) -> int:
    from services.run.cli import parser, run

    p = argparse.ArgumentParser(prog="bench_camera_run", description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--duration", type=float, default=None, help="run length (s of sim time), default the scenario's")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.repeat < 1:
        print("error: --repeat must be at least 1", file=sys.stderr)
        return 2
    walls: dict[str, list[float]] = {"state": [], "camera": []}
    last: dict[str, dict] = {}
    for i in range(args.repeat):
        for fb in ("state", "camera"):
            argv_run = ["--scenario", "eq28-room", "--feedback", fb, "--no-record"]
            if args.duration is not None:
                argv_run += ["--duration", str(args.duration)]
            with tempfile.TemporaryDirectory() as d:
                code, s = run(parser().parse_args([*argv_run, "--out", f"{d}/{fb}{i}"]))
            if code != 0:
                raise RuntimeError(f"{fb} run failed: {s['failures']}")
            walls[fb].append(s["wall_time_s"])
            last[fb] = s
    state_wall, cam_wall = statistics.median(walls["state"]), statistics.median(walls["camera"])
    est = last["camera"]["estimator"]
    out = {
        "scenario": "eq28-room",
        "sim_time_s": last["camera"]["sim_time_s"],
        "wall_state_s": walls["state"],
        "wall_camera_s": walls["camera"],
        "ratio_camera_over_state": cam_wall / state_wall,
        "camera_real_time_factor": last["camera"]["sim_time_s"] / cam_wall,
        "rmse_state": last["state"]["rmse"],
        "rmse_camera": last["camera"]["rmse"],
        "max_abs_theta_dot": {fb: last[fb]["max_abs_theta_dot"] for fb in last},
        "estimate_rmse_position_m": est.get("rmse_position_m"),
        "estimate_rmse_theta_rad": est.get("rmse_theta_rad"),
        "frames": last["camera"]["messages"].get("sense/camera"),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"eq28-room, {out['sim_time_s']:.1f} s of sim time, median of {args.repeat}")
        print(f"  true state  {state_wall:7.2f} s wall")
        print(f"  camera      {cam_wall:7.2f} s wall  ({out['frames']} frames; "
              f"{out['camera_real_time_factor']:.2f}x real time)")
        print(f"  ratio camera / state {out['ratio_camera_over_state']:.2f}")
        r1, r2 = out["rmse_state"], out["rmse_camera"]
        print(f"  RMSE x/y    state {r1['x']:.2e}/{r1['y']:.2e} m, camera {r2['x']:.2e}/{r2['y']:.2e} m; "
              f"estimate error {out['estimate_rmse_position_m'] * 1e3:.3f} mm rms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
