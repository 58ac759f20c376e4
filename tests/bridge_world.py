"""One `cushion run` on the twin (wall clock) or through the motor bridge and the simulated ODrive, and the figures
that compare them: max |θ̇|, RMSE, arrival and min clearance (from `sim/truth`), message rates, CAN frame rates.

Shared by tests/integration/test_bridge_world.py (a short world) and tests/bench/bench_bridge_world.py (eq28 and
paper-sim, full length). Rates are messages per second of the run's wall clock (the span of the plant's states);
CAN frame rates are the bridge's and the simulated ODrive's diagnostic counters, queried twice while the robot
drives (`CAN_WINDOW_S` apart), so arming and the run's end do not dilute them.
"""

from __future__ import annotations

import threading
import time

from schemas import ServiceStatus

CAN_WINDOW_S = 2.0  # wall s between the two diagnostics queries (CAN frame rates)
CAN_DELAY_S = 1.0  # wall s after the first plant state before the first query (the axes are armed by then)


def _can_sampler(stack, watch, robot: str, got: dict) -> None:
    """Query diag/bridge and diag/odrive twice, CAN_WINDOW_S apart, once the plant runs; frame rates into `got`."""
    from services.runtime.bus import Node, build_config

    with Node("probe", robot, build_config(connect=[stack.endpoint])) as probe:
        if not watch.wait_state(0, timeout=120):
            return
        time.sleep(CAN_DELAY_S)
        marks = []
        for _ in range(2):
            t = time.monotonic()
            ex = {}
            for svc in ("bridge", "odrive"):
                st = probe.get(f"diag/{svc}", ServiceStatus, timeout=2.0, wait=True)
                ex[svc] = dict(st[0].extra) if st else {}
            marks.append((t, ex))
            if len(marks) < 2:
                time.sleep(CAN_WINDOW_S)
    (t1, a), (t2, b) = marks
    dt = t2 - t1

    def rate(svc, *keys):
        if not all(k in a.get(svc, {}) and k in b.get(svc, {}) for k in keys):
            return None
        return sum(b[svc][k] - a[svc][k] for k in keys) / dt

    got.update({"bridge_rx_hz": rate("bridge", "heartbeats", "encoder_frames"),
                "odrive_rx_hz": rate("odrive", "frames_in"), "odrive_tx_hz": rate("odrive", "frames_out")})


#: The bridge's CAN timeouts for runs on a loaded shared machine (s): the defaults (encoder estimates 50 ms,
#: heartbeats 300 ms) are the robot's; here six agents share two cores and the simulated ODrive's process is
#: starved for longer than 50 ms now and then (seen: "axis 1 (node 0): encoder estimates missing (for 0.055 s)",
#: load average 11). The comparison is about the world run, not about those faults (tests/integration/test_bridge.py).
LOADED_TIMEOUTS = {"encoder_timeout_s": 0.25, "heartbeat_timeout_s": 0.6, "watchdog_timeout_s": 0.5}


def loaded_stack(d) -> str:
    """A copy of deploy/stacks/twin.toml in directory `d` whose bridge takes LOADED_TIMEOUTS; its path."""
    import re
    from pathlib import Path

    from services.runtime.config import DEPLOY_DIR

    params = (DEPLOY_DIR / "params" / "bridge.toml").read_text()
    for k, v in LOADED_TIMEOUTS.items():
        params, n = re.subn(rf"^{k} = [0-9.]+", f"{k} = {v}", params, flags=re.M)
        assert n == 1, k
    d = Path(d)
    (d / "bridge.toml").write_text(params)
    stack = (DEPLOY_DIR / "stacks" / "twin.toml").read_text()
    odrive = 'args = ["--can", "{can}", "--scenario", "{scenario}", "--load-kg", "{load_kg}"]'
    assert 'params = "../params/bridge.toml"' in stack and odrive in stack
    stack = stack.replace('params = "../params/bridge.toml"', f'params = "{d / "bridge.toml"}"')
    stack = stack.replace(odrive, odrive[:-1] + f', "--watchdog-timeout", "{LOADED_TIMEOUTS["watchdog_timeout_s"]}"]')
    (d / "stack.toml").write_text(stack)
    return str(d / "stack.toml")


def side_run(run_args, argv: list[str], name: str, duration: float | None = None) -> dict:
    """Run `cushion run ARGV` (run_args: the integration fixture, or a stand-in that builds the Namespace) and
    return its figures: code, summary, and the row of the comparison table."""
    from services.run.cli import run

    args = run_args(*argv, name=name)
    if duration is not None:
        args.duration = duration
    can: dict = {}
    threads = []

    def hook(stack, watch):
        if args.plant == "robot":
            th = threading.Thread(target=_can_sampler, args=(stack, watch, args.robot, can), daemon=True)
            th.start()
            threads.append(th)

    code, s = run(args, on_started=hook)
    for th in threads:
        th.join(timeout=10)
    obs = s["observed"]
    span = (obs["last_s"] or 0.0) or float("nan")
    msgs = s["messages"]
    nav = s.get("navigation") or {}
    row = {
        "scenario": args.scenario, "plant": args.plant, "code": code, "reached": s["reached_goal"],
        "max_abs_theta_dot": s["max_abs_theta_dot"], "rmse_x": s["rmse"]["x"], "rmse_y": s["rmse"]["y"],
        "arrival_s": nav.get("arrival_t_s"), "min_clearance_m": nav.get("min_clearance_m"),
        "collisions": nav.get("collisions"), "collisions_observed": nav.get("collisions_observed"),
        "monitor_collisions": s["safety"]["collisions"]["monitor"],
        "truth_samples": s["safety"]["collisions"]["truth_samples"],
        "wall_s": s["wall_time_s"],
        **{f"{k.replace('/', '_')}_hz": msgs.get(k, 0) / span for k in ("state/plant", "cmd/wheels", "sim/truth",
                                                                          "sense/ranges")},
        "bridge_rx_hz": can.get("bridge_rx_hz"), "odrive_rx_hz": can.get("odrive_rx_hz"),
        "odrive_tx_hz": can.get("odrive_tx_hz"),
    }
    return {"code": code, "summary": s, "row": row}


def _f(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    """The side-by-side table, one line per run."""
    head = (f"{'scenario':<14} {'plant':<6} {'ok':<3} {'max|θ̇|':>8} {'rmse x/y mm':>12} {'arrive s':>8} "
            f"{'clear m':>7} {'coll':>4} {'plant Hz':>8} {'cmd Hz':>7} {'truth Hz':>8} {'rng Hz':>6} "
            f"{'CAN rx/tx (odrive) Hz':>22} {'bridge rx Hz':>12} {'wall s':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        rm = (f"{r['rmse_x'] * 1e3:.2f}/{r['rmse_y'] * 1e3:.2f}" if r["arrival_s"] is None and r["rmse_x"] is not None
              else "-")
        can = (f"{_f(r['odrive_rx_hz'], '.0f')}/{_f(r['odrive_tx_hz'], '.0f')}")
        lines.append(
            f"{r['scenario']:<14} {r['plant']:<6} {'yes' if r['reached'] else 'NO':<3} {r['max_abs_theta_dot']:>8.4f} "
            f"{rm:>12} {_f(r['arrival_s'], '.2f'):>8} {_f(r['min_clearance_m'], '.3f'):>7} "
            f"{_f(r['collisions'], 'd'):>4} {r['state_plant_hz']:>8.1f} {r['cmd_wheels_hz']:>7.1f} "
            f"{r['sim_truth_hz']:>8.1f} {r['sense_ranges_hz']:>6.1f} {can:>22} {_f(r['bridge_rx_hz'], '.0f'):>12} "
            f"{r['wall_s']:>7.1f}")
    return "\n".join(lines)
