"""One `cushion run` on the twin (wall clock) or through the motor bridge and the simulated ODrive, and the figures
that compare them: max |θ̇|, RMSE, arrival and min clearance (from `sim/truth`), message rates, CAN frame rates.

Shared by tests/integration/test_bridge_world.py (a short world) and tests/bench/bench_bridge_world.py (eq28 and
paper-sim, full length). Rates are measured over one window of wall time while the robot drives (from `DELAY_S`
after the first plant state, `window_s` long), so start-up, arming and the run's end do not dilute them: the
supervisor's message counts per key, and the CAN frame counters in the bridge's and the simulated ODrive's
diagnostics, each read at both ends of the window.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from schemas import ServiceStatus

DELAY_S = 1.0  # wall s after the first plant state before the window opens (the axes are armed by then)
KEYS = ("state/plant", "cmd/wheels", "sim/truth", "sense/ranges")


def _sampler(stack, watch, robot: str, can: bool, window_s: float, got: dict) -> None:
    """Read the message counts (and, `can`, diag/bridge and diag/odrive) at both ends of the window; rates (Hz)
    into `got`."""
    from services.runtime.bus import Node

    # The operator's credentials: it may read everything (its own diag/probe put is dropped by the ACL).
    with Node("probe", robot, stack.client_config("operator")) as probe:
        if not watch.wait_state(0, timeout=120):
            return
        time.sleep(DELAY_S)
        marks = []
        for _ in range(2):
            ex = {}
            for svc in ("bridge", "odrive") if can else ():
                st = probe.get(f"diag/{svc}", ServiceStatus, timeout=2.0, wait=True)
                ex[svc] = dict(st[0].extra) if st else {}
            with watch.lock:
                ex["bus"] = {k: float(watch.counts.get(k, 0)) for k in KEYS}
            marks.append((time.monotonic(), ex))
            if len(marks) < 2:
                time.sleep(window_s)
    (t1, a), (t2, b) = marks
    dt = t2 - t1

    def rate(svc, *keys):
        if not all(k in a.get(svc, {}) and k in b.get(svc, {}) for k in keys):
            return None
        return sum(b[svc][k] - a[svc][k] for k in keys) / dt

    got.update({f"{k.replace('/', '_')}_hz": rate("bus", k) for k in KEYS})
    got.update({"bridge_rx_hz": rate("bridge", "heartbeats", "encoder_frames"),
                "odrive_rx_hz": rate("odrive", "frames_in"), "odrive_tx_hz": rate("odrive", "frames_out"),
                "window_s": dt})


#: The bridge's CAN timeouts for runs on a loaded shared machine (s): the defaults (encoder estimates 50 ms,
#: heartbeats 300 ms) are the robot's; here six agents share two cores and the simulated ODrive's process is
#: starved for longer than 50 ms now and then (seen: "axis 1 (node 0): encoder estimates missing (for 0.055 s)",
#: load average 11). The comparison is about the world run, not about those faults (tests/integration/test_bridge.py).
LOADED_TIMEOUTS = {"encoder_timeout_s": 0.25, "heartbeat_timeout_s": 0.6, "watchdog_timeout_s": 0.5}


def loaded_stack(d) -> str:
    """A copy of deploy/stacks/twin.toml in directory `d` whose bridge takes LOADED_TIMEOUTS; its path."""
    import re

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


def side_run(run_args, argv: list[str], name: str, duration: float | None = None, window_s: float = 4.0) -> dict:
    """Run `cushion run ARGV` (run_args: the integration fixture, or a stand-in that builds the Namespace) and
    return its figures: code, summary, and the row of the comparison table (rates over `window_s` of wall time,
    which must end before the run does)."""
    from services.run.cli import run

    args = run_args(*argv, name=name)
    if duration is not None:
        args.duration = duration
    rates: dict = {}
    threads = []
    seen = {}

    def hook(stack, watch):
        seen["watch"] = watch
        th = threading.Thread(target=_sampler, args=(stack, watch, args.robot, args.plant == "robot", window_s, rates),
                              daemon=True)
        th.start()
        threads.append(th)

    code, s = run(args, on_started=hook)
    for th in threads:
        th.join(timeout=10)
    nav = s.get("navigation") or {}
    watch = seen.get("watch")
    truths = sorted(watch.truths.items()) if watch is not None else []
    states = sorted(watch.states.items()) if watch is not None else []
    t0 = states[0][0] if states else 0
    peak = max(truths, key=lambda tm: abs(tm[1].Xdot[2]), default=None)
    speak = max(states, key=lambda tm: abs(tm[1].Xdot[2]), default=None)
    row = {
        "scenario": args.scenario, "plant": args.plant, "code": code, "reached": s["reached_goal"],
        "max_abs_theta_dot": s["max_abs_theta_dot"],
        "t_max_abs_theta_dot_s": None if speak is None else (speak[0] - t0) / 1e9,
        "true_max_abs_theta_dot": None if peak is None else abs(peak[1].Xdot[2]),
        "t_true_max_abs_theta_dot_s": None if peak is None else (peak[0] - t0) / 1e9,
        "rmse_x": s["rmse"]["x"], "rmse_y": s["rmse"]["y"],
        "arrival_s": nav.get("arrival_t_s"), "min_clearance_m": nav.get("min_clearance_m"),
        "collisions": nav.get("collisions"), "collisions_observed": nav.get("collisions_observed"),
        "monitor_collisions": s["safety"]["collisions"]["monitor"],
        "truth_samples": s["safety"]["collisions"]["truth_samples"],
        "wall_s": s["wall_time_s"], "states": s["observed"]["states"],
        # control periods the bridge skipped because it fell behind real time (a starved process)
        "skipped_periods": (watch.diags["bridge"].extra.get("skipped_periods", 0.0)
                            if watch is not None and "bridge" in watch.diags else None),
        **{k: rates.get(k) for k in ("state_plant_hz", "cmd_wheels_hz", "sim_truth_hz", "sense_ranges_hz",
                                     "bridge_rx_hz", "odrive_rx_hz", "odrive_tx_hz", "window_s")},
    }
    return {"code": code, "summary": s, "row": row}


def _f(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    """The side-by-side table, one line per run."""
    head = (f"{'scenario':<14} {'plant':<6} {'ok':<3} {'max|θ̇|':>8} {'true':>7} {'rmse x/y mm':>12} {'arrive s':>8} "
            f"{'clear m':>7} {'coll':>4} {'plant Hz':>8} {'cmd Hz':>7} {'truth Hz':>8} {'rng Hz':>6} "
            f"{'CAN rx/tx (odrive) Hz':>22} {'bridge rx Hz':>12} {'wall s':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        rm = (f"{r['rmse_x'] * 1e3:.2f}/{r['rmse_y'] * 1e3:.2f}" if r["arrival_s"] is None and r["rmse_x"] is not None
              else "-")
        can = (f"{_f(r['odrive_rx_hz'], '.0f')}/{_f(r['odrive_tx_hz'], '.0f')}")
        lines.append(
            f"{Path(r['scenario']).stem:<14} {r['plant']:<6} {'yes' if r['reached'] else 'NO':<3} "
            f"{r['max_abs_theta_dot']:>8.4f} {_f(r['true_max_abs_theta_dot'], '.4f'):>7} "
            f"{rm:>12} {_f(r['arrival_s'], '.2f'):>8} {_f(r['min_clearance_m'], '.3f'):>7} "
            f"{_f(r['collisions'], 'd'):>4} {_f(r['state_plant_hz'], '.1f'):>8} {_f(r['cmd_wheels_hz'], '.1f'):>7} "
            f"{_f(r['sim_truth_hz'], '.1f'):>8} {_f(r['sense_ranges_hz'], '.1f'):>6} {can:>22} "
            f"{_f(r['bridge_rx_hz'], '.0f'):>12} {r['wall_s']:>7.1f}")
    return "\n".join(lines)
