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
    met, nav = metrics_from(watch.states, watch.refs, A_SAFE, spec.source if spec.kind == "world" else None)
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
    }
    st = watch.safety
    summary["safety"] = {
        "monitor": args.monitor,
        "estop_engaged": any(e.engaged for e in watch.estops),
        "estops": [{"engaged": e.engaged, "source": e.source, "reason": e.reason, "stamp_s": e.stamp_ns / 1e9}
                   for e in watch.estops],
        "monitor_peak": st.peak if st else None,
        "monitor_violations": st.violations if st else None,
    }
    if nav is not None:
        summary["planner"] = args.planner
        summary["navigation"] = nav
    if args.feedback == "camera":
        summary["estimator"] = estimator_summary(watch, args)
        extra = watch.diags["camera"].extra if "camera" in watch.diags else {}
        summary["camera"] = {k: int(extra[k]) if k in extra else None
                             for k in ("frames", "dropped_frames", "occluded_frames")}
    return summary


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
        f"scenario {s['scenario']}{planner}  clock {s['clock']}  true load {s['load_kg']:g} kg{change}  "
        f"gains {g['source']}",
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
    for f in s["failures"]:
        lines.append(f"  FAILURE: {f}")
    return "\n".join(lines)
