"""The summary of a run, from what the bus carried (and the recording): `summary.json` and its text form.

Metrics come from `services.sim.metrics.metrics_from`, the function `cushion report` uses on the recording,
so both report the same numbers for the same messages. Units: m, rad, s, kg, N.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from schemas import relative
from services.common.limits import A_SAFE
from services.sim.metrics import metrics_from

from .supervise import BusWatch


def summarize(args: argparse.Namespace, spec, gains, watch: BusWatch, wall_s: float, codes: dict[str, int | None],
              failures: list[str], out_dir: Path) -> dict:
    """The run's summary (JSON-ready): what it ran, its metrics, message counts, safety, failures.

    `gains` is the preset the run used (None: lmi); `wall_s` the run's wall time (s).
    """
    met, nav = metrics_from(watch.states, watch.refs, A_SAFE, spec.source if spec.kind == "world" else None,
                            watch.truths)
    planned_s = args.duration if args.duration is not None else spec.duration_s
    arrival_s = nav["arrival_t_s"] if nav is not None else None
    obs = observed(watch, planned_s, arrival_s, codes, WALL_GAP_S if args.clock == "wall" else 0.0)
    failures = failures + observed_failures(obs)
    twin_diag = watch.diags.get("twin")
    rejected = {svc: sum(d.rejected.values()) for svc, d in sorted(watch.diags.items())}
    if spec.kind == "path":
        final_err = None
        if watch.states:
            path_end = spec.source.sample(spec.source.duration)[0]
            final = watch.states[max(watch.states)].X
            final_err = float(math.hypot(final[0] - path_end[0], final[1] - path_end[1]))
        reached = final_err is not None and final_err <= 0.3
        sim_time = met["t_last_s"] or 0.0
    else:
        final_err = nav["final_goal_distance_m"]
        reached = nav["reached_goal"]
        sim_time = nav["arrival_t_s"] if nav["arrival_t_s"] is not None else (met["t_last_s"] or 0.0)
    summary = {
        "scenario": args.scenario,
        "kind": spec.kind,
        "run_dir": str(out_dir),
        "clock": args.clock,
        "feedback": args.feedback,
        "load_kg": args.load_kg,
        "load_change": args.load_change,
        "a": A_SAFE,
        "gains": gains_summary(args, gains, watch),
        "reached_goal": bool(reached and not failures),
        "sim_time_s": sim_time,
        "wall_time_s": round(wall_s, 3),
        "max_abs_theta_dot": met["max_abs_theta_dot"],
        "theta_dot_violations": met["theta_dot_violations"],
        "rmse": met["rmse"],
        "final_error_m": final_err,
        "saturated_steps": met["saturated_steps"],
        "max_abs_wheel_force": met["max_abs_wheel_force"],
        "cmd_stale": {
            "stale_steps": met.get("stale_steps", 0),
            "first_stale_t_s": met.get("first_stale_t_s"),
            "lockstep_timeouts": int(twin_diag.extra.get("lockstep_timeouts", 0)) if twin_diag else None,
            "events": list(twin_diag.events) if twin_diag else [],
        },
        "messages": dict(sorted(watch.counts.items())),
        "rejected_messages": sum(rejected.values()) + sum(watch.bad.values()),
        "rejected_by_service": rejected,
        "events": {svc: list(d.events) for svc, d in sorted(watch.diags.items()) if d.events},
        "exit_codes": codes,
        "failures": failures,
        "observed": obs,
    }
    st = watch.safety
    summary["safety"] = {
        "monitor": args.monitor,
        "estop_engaged": any(e.engaged for e in watch.estops),
        "estops": [{"engaged": e.engaged, "source": e.source, "reason": e.reason, "stamp_s": e.stamp_ns / 1e9}
                   for e in watch.estops],
        "monitor_peak": st.peak if st else None,
        "monitor_violations": st.violations if st else None,
        "collisions": collisions_summary(watch),
    }
    first = next((e for e in watch.estops if e.engaged), None)
    summary["stopped_by"] = None if first is None else {
        "source": first.source, "reason": first.reason, "stamp_s": first.stamp_ns / 1e9,
        "latched_at_end": bool(watch.estops[-1].engaged)}
    if nav is not None:
        summary["planner"] = args.planner
        summary["navigation"] = nav
    if args.feedback == "camera":
        summary["estimator"] = estimator_summary(watch, args)
        extra = watch.diags["camera"].extra if "camera" in watch.diags else {}
        summary["camera"] = {k: int(extra[k]) if k in extra else None
                             for k in ("frames", "dropped_frames", "occluded_frames")}
        if args.clock == "sim":  # every frame of the run, and its outcome (the end of the run waits for them)
            from .supervise import run_frames

            m = watch.counts
            summary["camera"]["frames_expected"] = run_frames(watch)
            summary["camera"]["frames_unanswered"] = (m.get("sense/camera", 0) - m.get("sense/pose", 0)
                                                      - m.get("sense/pose_lost", 0))
    return summary


#: Wall clock: a silence in the plant's states shorter than this (s) is not a gap. A loaded machine may miss a
#: control period or two, and the motor bridge skips a period it fell behind on rather than bunch its stamps; a
#: silence the plant's command watchdog (50 ms) and the monitor's deadlines (`cmd/wheels` 0.1 s) act on is one.
WALL_GAP_S = 0.1


def observed(watch: BusWatch, planned_s: float, arrival_s: float | None, codes: dict[str, int | None],
             min_gap_s: float = 0.0) -> dict:
    """How much of the run the supervisor saw: the run clock's span covered by plant states against what was
    planned (the duration, or a world run's arrival), the gaps in the state stream, and per service its last
    reported state, whether it answered at the end, its exit code and how often its token vanished.

    `covered` is the fraction (1.0 = the whole run); the tick period (s) is the median step between states, a
    gap any step over 1.5 ticks and over min_gap_s (ticks_missing counts the states it lacks). Times in s from
    the first state. The sim clock skips no tick (min_gap_s 0); on the wall clock see `WALL_GAP_S`.
    """
    stamps = sorted(watch.states)
    out: dict = {"planned_s": planned_s, "end_s": arrival_s if arrival_s is not None else planned_s,
                 "states": len(stamps), "first_s": None, "last_s": None, "covered": 0.0, "tick_s": None,
                 "gaps": [], "ticks_missing": 0}
    if len(stamps) >= 2:
        t0 = stamps[0]
        steps = np.diff(np.array(stamps, dtype=np.int64))
        tick = int(np.median(steps))
        gaps = [(stamps[i] - t0, stamps[i + 1] - t0)
                for i in np.flatnonzero((steps > 1.5 * tick) & (steps > min_gap_s * 1e9))]
        last_s = (stamps[-1] - t0) / 1e9
        out.update(first_s=0.0, last_s=last_s, tick_s=tick / 1e9,
                   gaps=[{"from_s": a / 1e9, "to_s": b / 1e9} for a, b in gaps[:20]],
                   ticks_missing=int(sum(round((b - a) / tick) - 1 for a, b in gaps)))
        gap_s = sum(b - a - tick for a, b in gaps) / 1e9
        out["covered"] = min(1.0, max(0.0, (last_s - gap_s) / out["end_s"])) if out["end_s"] > 0 else 1.0
        if last_s + 0.5 * tick / 1e9 >= out["end_s"] and not gaps:
            out["covered"] = 1.0  # the last tick lands on the end (rounding of the span)
    with watch.lock:
        lost: dict[str, int] = {}
        for _, svc, alive in watch.tokens:
            if not alive:
                lost[svc] = lost.get(svc, 0) + 1
    names = sorted(set(codes) | set(watch.diags))
    out["services"] = {n: {"state": watch.diags[n].state if n in watch.diags else None, "exit": codes.get(n),
                           "answered_at_end": n in watch.answered, "tokens_lost": lost.get(n, 0)}
                       for n in names if n != "router"}
    return out


def observed_failures(obs: dict) -> list[str]:
    """A run that did not cover what it planned, or whose state stream has gaps, has failed: whatever its
    processes' exit codes say, nobody saw the plant in between (the supervisor, the recorder, the monitor)."""
    out = []
    if obs["gaps"]:
        g = obs["gaps"][0]
        out.append(f"the state stream has {len(obs['gaps'])} gap(s), {obs['ticks_missing']} ticks missing "
                   f"(first from t = {g['from_s']:.3f} s to {g['to_s']:.3f} s): the bus was lost meanwhile")
    if obs["covered"] < 1.0:
        last = "no plant state" if obs["last_s"] is None else f"plant states to t = {obs['last_s']:.3f} s"
        out.append(f"the run covered {obs['covered']:.1%} of its {obs['end_s']:.3f} s ({last})")
    return out


def collisions_summary(watch: BusWatch) -> dict:
    """Whether collisions were observed: the `sim/truth` samples seen (only a simulator knows the pose and the
    obstacles) and what the monitor's last status said (`SafetyStatus.collisions`)."""
    st = watch.safety
    return {"truth_samples": len(watch.truths), "monitor": st.collisions if st else None}


def collisions_line(s: dict) -> str:
    """One line: where collisions were seen, or that they were not (no sim/truth: the real robot)."""
    c = s.get("safety", {}).get("collisions") or {}
    n, mon = c.get("truth_samples", 0), c.get("monitor")
    if c.get("mode") == "none":
        return (f"  collisions        NOT OBSERVED: --can {s.get('can')}: no simulator, nothing on the bus knows the "
                "obstacles (the monitor runs --collisions none)")
    if n and mon != "lost":
        return f"  collisions        observed on sim/truth ({n} samples; monitor: {mon})"
    if mon == "lost":
        return f"  collisions        LOST: sim/truth stopped during the run ({n} samples): not observed since"
    return ("  collisions        NOT OBSERVED: no sim/truth (a fixed path has no world; on the robot the encoders "
            "know no obstacle)")


def gains_summary(args: argparse.Namespace, preset, watch: BusWatch) -> dict:
    """The gains a run used: the preset, or (lmi) every set the gain manager published, in order."""
    if preset is not None:
        return {"kp": list(preset.kp), "kd": list(preset.kd), "source": args.gains, "note": preset.source,
                "certified_bound": None}
    sets = [g for _, g in sorted(watch.gains)]
    if not sets:
        return {"kp": None, "kd": None, "source": "lmi", "certified_bound": None, "published": []}
    first = sets[0]
    return {"kp": list(first.kp), "kd": list(first.kd), "source": "lmi", "note": first.source,
            "certified_bound": first.certified_bound, "a_plan": first.a_plan, "alpha_plan": first.alpha_plan,
            "published": [{"kp": list(g.kp), "kd": list(g.kd), "source": g.source, "status": g.status,
                           "certified_bound": g.certified_bound} for g in sets]}


def estimator_summary(watch: BusWatch, args: argparse.Namespace) -> dict:
    """How well the estimate (what the controller saw) matched the twin's true state, per stamp."""
    from services.common.reference import wrap_angle

    common = sorted(set(watch.states) & set(watch.estimates))
    out: dict = {"estimates": len(watch.estimates), "paired": len(common), "occlude": args.occlude,
                 "odometry": args.odometry, "load_estimated": args.estimate_load}
    d = watch.diags.get("estimator")
    if d is not None:
        out.update({k: d.extra.get(k) for k in ("poses_fused", "poses_rejected", "frames_lost", "degraded_episodes",
                                               "degraded_ticks", "pose_age_max_s", "frame_waits_timed_out",
                                               "load_kg", "load_std_kg")})
    if common:
        X = np.array([watch.states[t].X for t in common])
        Xe = np.array([watch.estimates[t].X for t in common])
        V = np.array([watch.states[t].Xdot for t in common])
        Ve = np.array([watch.estimates[t].Xdot for t in common])
        e = Xe - X
        e[:, 2] = wrap_angle(e[:, 2])
        pos = np.hypot(e[:, 0], e[:, 1])
        out.update({
            "rmse_position_m": float(np.sqrt(np.mean(pos**2))),
            "max_position_error_m": float(pos.max()),
            "rmse_theta_rad": float(np.sqrt(np.mean(e[:, 2] ** 2))),
            "max_theta_error_rad": float(np.abs(e[:, 2]).max()),
            "rmse_theta_dot": float(np.sqrt(np.mean((Ve[:, 2] - V[:, 2]) ** 2))),
            "rmse_speed_m_s": float(np.sqrt(np.mean(np.sum((Ve[:, :2] - V[:, :2]) ** 2, axis=1)))),
            "degraded_estimates": int(sum(watch.estimates[t].degraded for t in common)),
        })
    return out


def recording_summary(out: Path, robot: str) -> dict:
    """Per-channel counts of the run's MCAP file (read back after the recorder finished it)."""
    from services.recorder.mcap_writer import is_finished, mcap_counts

    mcap = out / "run.mcap"
    if not mcap.exists():
        return {"mcap": None, "rrd": None, "messages": {}}
    counts = {relative(robot, k) if k.startswith(f"cushion/{robot}/") else k: v
              for k, v in sorted(mcap_counts(mcap).items())}
    return {"mcap": str(mcap), "finished": is_finished(mcap), "rrd": str(out / "run.rrd") if (out / "run.rrd").exists()
            else None, "messages": counts}


def _f(v, fmt: str = ".4f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _v(values) -> str:
    return ", ".join(f"{v:.4g}" for v in values or ())


def format_summary(s: dict) -> str:
    """The summary as the lines `cushion run` prints."""
    g = s["gains"]
    planner = f"  planner {s['planner']}" if "planner" in s else ""
    change = f" -> {s['load_change']}" if s.get("load_change") else ""
    lines = [
        f"scenario {s['scenario']}{planner}  clock {s['clock']}  "
        + (f"true load {s['load_kg']:g} kg{change}  " if s["load_kg"] is not None else "load the user's (--can)  ")
        + f"gains {g['source']}",
        f"  Kp = diag({_v(g['kp'])})  Kd = diag({_v(g['kd'])})"
        + (f"  (certified |θ̇| ≤ {g['certified_bound']:.4f} rad/s)" if g.get("certified_bound") else ""),
        f"  reached goal      {'yes' if s['reached_goal'] else 'NO'}  (final error {_f(s['final_error_m'], '.3f')} m)",
        f"  sim time          {s['sim_time_s']:.2f} s in {s['wall_time_s']:.2f} s wall",
        f"  max |θ̇|           {s['max_abs_theta_dot']:.4f} rad/s  (a = {s['a']:.4f}; "
        f"{s['theta_dot_violations']} samples over a)",
        f"  RMSE              x {_f(s['rmse']['x'])} m  y {_f(s['rmse']['y'])} m  θ {_f(s['rmse']['theta'])} rad",
        f"  saturated steps   {s['saturated_steps']}  (peak wheel force {s['max_abs_wheel_force']:.1f} N)",
        f"  command stale     {s['cmd_stale']['stale_steps']} steps"
        + (f" (first at t = {s['cmd_stale']['first_stale_t_s']:.3f} s)" if s["cmd_stale"]["stale_steps"] else ""),
        f"  rejected messages {s['rejected_messages']}",
        observed_line(s["observed"]),
        "  messages          " + ", ".join(f"{k} {v}" for k, v in s["messages"].items()),
    ]
    nav = s.get("navigation")
    if nav:
        lines[3:3] = [
            f"  navigation        path {nav['path_length_m']:.2f} m, {nav['collisions']} collisions, "
            f"min clearance {_f(nav['min_clearance_m'], '.3f')} m, max |θ̇_d| {nav['max_abs_theta_d_dot']:.4f} rad/s",
        ]
    saf = s.get("safety")
    if saf:
        lines.append(collisions_line(s))
        first = next((e for e in saf["estops"] if e["engaged"]), None)
        lines.append(f"  safety monitor    {saf['monitor']}: " + (
            f"E-STOP at t = {first['stamp_s']:.3f} s by {first['source']}: {first['reason']}" if first
            else "no e-stop"))
    est = s.get("estimator")
    if est and est.get("paired"):
        lines.append(f"  estimator         |X̂ − X| rms {est['rmse_position_m'] * 1e3:.2f} mm (max "
                     f"{est['max_position_error_m'] * 1e3:.2f}), θ rms {math.degrees(est['rmse_theta_rad']):.3f}° (max "
                     f"{math.degrees(est['max_theta_error_rad']):.3f}°); {_f(est.get('poses_fused'), '.0f')} poses, "
                     f"{_f(est.get('frames_lost'), '.0f')} frames lost, {est['degraded_estimates']} degraded ticks")
    cam = s.get("camera")
    if cam and cam.get("frames") is not None:
        lines.append(f"  camera            {cam['frames']} frames rendered, {cam['dropped_frames']} dropped (late), "
                     f"{cam['occluded_frames']} with the marker hidden")
    rec = s.get("recording")
    if rec and rec.get("mcap"):
        lines.append(f"  recorded          {sum(rec['messages'].values())} messages to {rec['mcap']}"
                     + (f" and {rec['rrd']}" if rec.get("rrd") else ""))
    sec = s.get("security")
    if sec:
        lines.append("  security          " + (
            "INSECURE (--insecure): no zenoh credentials, no access control" if sec["mode"] == "insecure" else
            f"{sec['mode']} + access control ({len(sec['principals'])} principals; credentials in "
            f"{sec['credentials']})"))
    for f in s["failures"]:
        lines.append(f"  FAILURE: {f}")
    if s.get("stopped_by"):
        e = s["stopped_by"]
        lines.append(f"  STOPPED BY E-STOP at t = {e['stamp_s']:.3f} s from {e['source']}: {e['reason']}"
                     + ("" if e["latched_at_end"] else " (reset later)"))
    return "\n".join(lines)


def observed_line(obs: dict) -> str:
    """One line: how much of the planned run the plant's states covered, and the gaps."""
    gaps = f", {len(obs['gaps'])} gap(s), {obs['ticks_missing']} ticks missing" if obs["gaps"] else ", no gaps"
    return (f"  observed          {obs['covered']:.1%} of {obs['end_s']:.2f} s ({obs['states']} plant states"
            f"{gaps})")
