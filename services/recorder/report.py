"""`cushion report RUN_DIR | FILE.mcap [--out DIR]`: the paper's figures from a recording alone.

Reads only the MCAP file (a finished one, or one cut off by a killed
recorder) and writes PNG figures in the manner of the paper's Section V,
plus `index.md` (a summary table computed from the recording and links to
the figures) and `report.json` (the same numbers):

| file | shows | paper |
|---|---|---|
| x_tracking.png | x and x_d vs t | Fig. 14 |
| y_tracking.png | y and y_d vs t | Fig. 15 |
| path.png | driven vs planned path in the plane, obstacles of a world scenario | Figs. 16, 20 (24, 25) |
| theta_dot.png | θ̇ vs t with the ±a lines, samples over a and e-stops marked | Figs. 17, 19, 21 (28, 29) |
| errors.png | e_x, e_y (m) and e_θ (rad) vs t, e = X − X_d | Fig. 18 |
| wheel_forces.png | f1, f2, f3 vs t (commanded; applied where they differ) | (Figs. 26, 27) |
| heading.png | θ and θ_d vs t | (Figs. 12, 23) |

Each plant state is paired with the newest reference stamped at or before
it, evaluated at the state's stamp as the controller does
(`services.sim.metrics.metrics_from`, the function the run summary uses), so the
numbers here are the ones `cushion run` reports for the same messages. The
scenario (for the obstacles and the path's end) is the one named in the
recording's `cushion.run` metadata; a is the one in the recorded gains
(else the monitor's, else π/6).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas import (
    EStop,
    Gains,
    Load,
    PlantState,
    Reference,
    SafetyStatus,
    SchemaError,
    SimTruth,
    WheelForces,
    codec,
)
from services.common.limits import A_SAFE
from services.sim.metrics import metrics_from

from .mcap_writer import MAGIC, RUN_METADATA, is_finished, read_mcap, read_metadata, split_key, type_of_key

FIGURES = {
    "x_tracking.png": "x tracking (Fig. 14)",
    "y_tracking.png": "y tracking (Fig. 15)",
    "path.png": "path in the plane (Figs. 16, 20)",
    "theta_dot.png": "θ̇ against ±a (Figs. 17, 19, 21)",
    "errors.png": "tracking errors (Fig. 18)",
    "wheel_forces.png": "wheel forces f1, f2, f3 (Figs. 26, 27)",
    "heading.png": "heading θ and θ_d (Figs. 12, 23)",
}


@dataclass
class Recording:
    """The decoded content of one MCAP file (stamps in ns on the run's clock)."""

    path: Path
    finished: bool
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int] = field(default_factory=dict)  # messages per relative key
    undecodable: dict[str, int] = field(default_factory=dict)
    robot: str = "r1"
    states: dict[int, PlantState] = field(default_factory=dict)
    truths: dict[int, SimTruth] = field(default_factory=dict)  # sim/truth: what only a simulator knows
    refs: dict[int, Reference] = field(default_factory=dict)
    cmds: dict[int, WheelForces] = field(default_factory=dict)
    gains: list[Gains] = field(default_factory=list)
    loads: list[Load] = field(default_factory=list)
    estops: list[EStop] = field(default_factory=list)
    statuses: list[SafetyStatus] = field(default_factory=list)
    state_messages: int = 0

    @property
    def run_meta(self) -> dict[str, str]:
        return self.metadata.get(RUN_METADATA, {})


def load_recording(path: Path) -> Recording:
    """Read and strictly decode every message of `path`; bad payloads are counted, not fatal."""
    rec = Recording(path, is_finished(path), read_metadata(path))
    robots: set[str] = set()
    for m in read_mcap(path):
        parts = split_key(m.topic)
        rel = parts[1] if parts else m.topic
        if parts:
            robots.add(parts[0])
        rec.counts[rel] = rec.counts.get(rel, 0) + 1
        tp = type_of_key(m.topic)
        if tp is None:
            continue
        try:
            msg = codec.decode(tp, m.data)
        except SchemaError:
            rec.undecodable[rel] = rec.undecodable.get(rel, 0) + 1
            continue
        if isinstance(msg, PlantState):
            if rel != "state/plant":  # the shadow's prediction (state/shadow) is a PlantState too, not the plant's
                continue
            rec.states[msg.stamp_ns] = msg  # a re-sent state has the same stamp: keep one
            rec.state_messages += 1
        elif isinstance(msg, SimTruth):
            rec.truths[msg.stamp_ns] = msg
        elif isinstance(msg, Reference):
            rec.refs[msg.stamp_ns] = msg
        elif isinstance(msg, WheelForces):
            rec.cmds[msg.stamp_ns] = msg
        elif isinstance(msg, Gains):
            rec.gains.append(msg)
        elif isinstance(msg, Load):
            rec.loads.append(msg)
        elif isinstance(msg, EStop):
            rec.estops.append(msg)
        elif isinstance(msg, SafetyStatus):
            rec.statuses.append(msg)
    rec.robot = rec.run_meta.get("robot") or (sorted(robots)[0] if robots else "r1")
    return rec


def _scenario(rec: Recording):
    """The scenario named in the metadata (a twin.catalog.ScenarioSpec), or None."""
    name = rec.run_meta.get("scenario")
    if not name:
        return None
    from twin.catalog import UnknownScenario, resolve

    try:
        return resolve(name)
    except UnknownScenario:
        return None


@dataclass
class Series:
    """Time series of a recording, t in s from the first state."""

    t: np.ndarray
    X: np.ndarray  # (n, 3) m, m, rad
    Xdot: np.ndarray  # (n, 3) m/s, m/s, rad/s
    Xd: np.ndarray  # (n, 3) the reference at each state (NaN before the first reference)
    e: np.ndarray  # (n, 3) X − X_d, θ wrapped
    u_applied: np.ndarray  # (n, 3) N
    t_cmd: np.ndarray
    f_cmd: np.ndarray  # (m, 3) N
    ref_xy: np.ndarray  # (k, 2) the reference samples' positions, in stamp order
    t0_ns: int


def series(rec: Recording) -> Series:
    from services.common.reference import RefSample, reference_at, wrap_angle

    stamps = sorted(rec.states)
    t0 = stamps[0] if stamps else (min(rec.cmds) if rec.cmds else 0)
    n = len(stamps)
    X = np.array([rec.states[s].X for s in stamps], float).reshape(n, 3)
    Xdot = np.array([rec.states[s].Xdot for s in stamps], float).reshape(n, 3)
    u = np.array([rec.states[s].u_applied for s in stamps], float).reshape(n, 3)
    Xd = np.full((n, 3), np.nan)
    ref_stamps = sorted(rec.refs)
    j, r = 0, None
    for i, s in enumerate(stamps):
        while j < len(ref_stamps) and ref_stamps[j] <= s:
            ref = rec.refs[ref_stamps[j]]
            r = RefSample(ref.stamp_ns, np.array(ref.Xd), np.array(ref.Xd_dot), np.array(ref.Xd_ddot),
                          ref.next_ns, ref.mode)
            j += 1
        if r is not None:
            Xd[i] = reference_at(r, s)[0]
    e = X - Xd
    e[:, 2] = wrap_angle(e[:, 2])
    cs = sorted(rec.cmds)
    f = np.array([(rec.cmds[s].f1, rec.cmds[s].f2, rec.cmds[s].f3) for s in cs], float).reshape(len(cs), 3)
    ref_xy = np.array([rec.refs[s].Xd[:2] for s in ref_stamps], float).reshape(len(ref_stamps), 2)
    return Series((np.array(stamps, float) - t0) / 1e9, X, Xdot, Xd, e, u, (np.array(cs, float) - t0) / 1e9, f,
                  ref_xy, t0)


def safe_a(rec: Recording) -> tuple[float, str]:
    """(a in rad/s, where it came from)."""
    if rec.gains:
        return rec.gains[0].a, "control/gains"
    if rec.statuses:
        return rec.statuses[0].a, "safety/status"
    return A_SAFE, "default π/6"


def summarize(rec: Recording, s: Series) -> dict:
    """The summary table, computed from the recording (JSON-ready)."""
    a, a_src = safe_a(rec)
    spec = _scenario(rec)
    world = spec.source if spec is not None and spec.kind == "world" else None
    # A recording without sim/truth is the real robot's (collisions not observed) or one made before the split
    # (the truth rode on the deprecated PlantState fields): both read from the states.
    met, nav = metrics_from(rec.states, rec.refs, a, world, rec.truths if "sim/truth" in rec.counts else None)
    wdot = s.Xdot[:, 2] if len(s.t) else np.zeros(0)
    over = np.abs(wdot) > a
    first_cross = float(s.t[np.argmax(over)]) if over.any() else None
    out = {
        "file": str(rec.path),
        "file_finished": rec.finished,
        "scenario": rec.run_meta.get("scenario") or None,
        "robot": rec.robot,
        "clock": "wall" if s.t0_ns >= 10**17 else "sim",
        "metadata": rec.run_meta,
        "a": a,
        "a_source": a_src,
        "states": len(rec.states),
        "state_messages": rec.state_messages,
        "duration_s": float(s.t[-1]) if len(s.t) else 0.0,
        "max_abs_theta_dot": met["max_abs_theta_dot"],
        "t_max_abs_theta_dot_s": met["t_max_abs_theta_dot_s"],
        "theta_dot_violations": met["theta_dot_violations"],
        "first_violation_t_s": first_cross,
        "rmse": met["rmse"],
        "final_tracking_error_m": met["final_error_m"],
        "max_abs_wheel_force": met["max_abs_wheel_force"],
        "saturated_steps": met["saturated_steps"],
        "stale_steps": met["stale_steps"],
        "estops_engaged": sum(e.engaged for e in rec.estops),
        "estop_events": [{"t_s": (e.stamp_ns - s.t0_ns) / 1e9, "engaged": e.engaged, "source": e.source,
                          "reason": e.reason} for e in rec.estops],
        "monitor_violations": rec.statuses[-1].violations if rec.statuses else None,
        "monitor_peak": rec.statuses[-1].peak if rec.statuses else None,
        "gains": ({"kp": list(rec.gains[0].kp), "kd": list(rec.gains[0].kd), "source": rec.gains[0].source,
                   "certified_bound": rec.gains[0].certified_bound} if rec.gains else rec.run_meta.get("gains")),
        "messages": dict(sorted(rec.counts.items())),
        "undecodable": dict(sorted(rec.undecodable.items())),
    }
    if spec is not None and spec.kind == "path" and rec.states:
        end = spec.source.sample(spec.source.duration)[0]
        final = rec.states[max(rec.states)].X
        out["final_error_m"] = float(math.hypot(final[0] - end[0], final[1] - end[1]))
    elif nav is not None:
        out["final_error_m"] = nav["final_goal_distance_m"]
        out["navigation"] = nav
    else:
        out["final_error_m"] = met["final_error_m"]
    return out


# -- figures ---------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _no_data(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in the recording", ha="center", va="center", transform=ax.transAxes)


def _title(rec: Recording, what: str) -> str:
    scen = rec.run_meta.get("scenario") or rec.path.stem
    g = rec.run_meta.get("gains") or (rec.gains[0].source if rec.gains else "")
    m = rec.run_meta.get("load_kg") or (f"{rec.loads[0].m:g}" if rec.loads else "")
    return f"{what} — {scen}" + (f", gains {g}" if g else "") + (f", m = {m} kg" if m else "")


def _tracking(plt, rec, s, i: int, name: str, unit: str, fname: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(s.t):
        ax.plot(s.t, s.X[:, i], label=f"{name} (driven)", color="tab:blue", lw=1.6)
        ax.plot(s.t, s.Xd[:, i], label=f"{name}_d (planned)", color="tab:orange", lw=1.2, ls="--")
        ax.legend()
    else:
        _no_data(ax, "plant states")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{name} ({unit})")
    ax.set_title(_title(rec, f"Trajectory tracking of {name}"))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def _path(plt, rec, s, fname: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 6))
    spec = _scenario(rec)
    if spec is not None and spec.kind == "world":
        from matplotlib.patches import Circle, Rectangle

        sc = spec.source
        w, h = sc.room
        ax.add_patch(Rectangle((0, 0), w, h, fill=False, ec="black", lw=1.5))
        for o in sc.obstacles:
            if hasattr(o, "size"):
                ax.add_patch(Rectangle(o.lo, o.size[0], o.size[1], fc="0.75", ec="0.4"))
            else:
                ax.add_patch(Circle(o.center, o.radius, fc="0.75", ec="0.4"))
        ax.add_patch(Circle(sc.goal, sc.goal_tolerance, fill=False, ec="tab:green", ls=":"))
        ax.plot(*sc.goal, marker="*", color="tab:green", ms=12, ls="none", label="goal")
    if len(s.t):
        ax.plot(s.X[:, 0], s.X[:, 1], color="tab:blue", lw=2.0, label="driven X")
        ax.plot(s.X[0, 0], s.X[0, 1], "o", color="tab:blue", label="start")
        ax.plot(s.X[-1, 0], s.X[-1, 1], "x", color="tab:blue", ms=9, label="end")
    if len(s.ref_xy):  # on top: where the two coincide the dashes still show
        ax.plot(s.ref_xy[:, 0], s.ref_xy[:, 1], color="tab:orange", ls="--", lw=1.2, label="planned X_d")
    if not len(s.t) and not len(s.ref_xy):
        _no_data(ax, "plant states or references")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(_title(rec, "Path tracking"))
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def _theta_dot(plt, rec, s, a: float, fname: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(s.t):
        w = s.Xdot[:, 2]
        ax.plot(s.t, w, color="tab:blue", lw=1.4, label="θ̇")
        ax.axhline(a, color="tab:red", ls="--", lw=1.0, label=f"±a = ±{a:.3f} rad/s")
        ax.axhline(-a, color="tab:red", ls="--", lw=1.0)
        over = np.abs(w) > a
        if over.any():
            ax.plot(s.t[over], w[over], ".", color="tab:red", ms=3, label=f"|θ̇| > a ({int(over.sum())} samples)")
            k = int(np.argmax(over))
            ax.annotate(f"first crossing t = {s.t[k]:.2f} s", (s.t[k], w[k]), textcoords="offset points",
                        xytext=(10, 10), fontsize=8, arrowprops={"arrowstyle": "->"})
        i = int(np.argmax(np.abs(w)))
        ax.plot(s.t[i], w[i], "v" if w[i] < 0 else "^", color="black", ms=6,
                label=f"peak |θ̇| = {abs(w[i]):.3f} rad/s")
        for j, e in enumerate(x for x in rec.estops if x.engaged):
            ax.axvline((e.stamp_ns - s.t0_ns) / 1e9, color="black", lw=1.0, ls=":",
                       label="e-stop engaged" if j == 0 else None)
        lim = max(1.25 * a, 1.1 * float(np.max(np.abs(w))))
        ax.set_ylim(-lim, lim)
        ax.legend(fontsize=8, loc="best", framealpha=0.85)
    else:
        _no_data(ax, "plant states")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("θ̇ (rad/s)")
    ax.set_title(_title(rec, "Motion angular velocity"))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def _errors(plt, rec, s, fname: Path) -> None:
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    if len(s.t) and np.isfinite(s.e).any():
        a1.plot(s.t, s.e[:, 0], label="e_x", color="tab:blue", lw=1.2)
        a1.plot(s.t, s.e[:, 1], label="e_y", color="tab:orange", lw=1.2)
        a1.legend()
        a2.plot(s.t, s.e[:, 2], label="e_θ", color="tab:green", lw=1.2)
        a2.legend()
    else:
        _no_data(a1, "paired states and references")
    a1.set_ylabel("position error (m)")
    a2.set_ylabel("heading error (rad)")
    a2.set_xlabel("t (s)")
    a1.set_title(_title(rec, "Tracking errors e = X − X_d"))
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def _forces(plt, rec, s, fname: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    colors = ("tab:blue", "tab:orange", "tab:green")
    if len(s.t_cmd):
        for i in range(3):
            ax.plot(s.t_cmd, s.f_cmd[:, i], color=colors[i], lw=1.2, label=f"f{i + 1}")
    if len(s.t):  # the applied force where saturation, watchdog or e-stop made it differ from the command
        differs = any(st.saturated or st.cmd_stale or st.estop for st in rec.states.values())
        if differs or not len(s.t_cmd):
            for i in range(3):
                ax.plot(s.t, s.u_applied[:, i], color=colors[i], lw=0.8, ls=":",
                        label=f"f{i + 1} applied" if len(s.t_cmd) else f"f{i + 1} (applied)")
    if not len(s.t_cmd) and not len(s.t):
        _no_data(ax, "wheel forces")
    else:
        ax.legend(fontsize=8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("force (N)")
    ax.set_title(_title(rec, "Control input forces"))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def _heading(plt, rec, s, fname: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(s.t):
        ax.plot(s.t, s.X[:, 2], label="θ (driven)", color="tab:blue", lw=1.5)
        ax.plot(s.t, s.Xd[:, 2], label="θ_d (planned)", color="tab:orange", lw=1.2, ls="--")
        ax.legend()
    else:
        _no_data(ax, "plant states")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("heading (rad)")
    ax.set_title(_title(rec, "Planned angle θ_d and heading θ"))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(fname, dpi=110)
    plt.close(fig)


def write_figures(rec: Recording, s: Series, out: Path) -> list[Path]:
    plt = _plt()
    a, _ = safe_a(rec)
    _tracking(plt, rec, s, 0, "x", "m", out / "x_tracking.png")
    _tracking(plt, rec, s, 1, "y", "m", out / "y_tracking.png")
    _path(plt, rec, s, out / "path.png")
    _theta_dot(plt, rec, s, a, out / "theta_dot.png")
    _errors(plt, rec, s, out / "errors.png")
    _forces(plt, rec, s, out / "wheel_forces.png")
    _heading(plt, rec, s, out / "heading.png")
    return [out / f for f in FIGURES]


# -- index.md -------------------------------------------------------------------------------

def _fmt(v, spec: str = ".4f", unit: str = "") -> str:
    if v is None:
        return "n/a"
    return f"{format(v, spec)}{(' ' + unit) if unit else ''}"


def index_md(summary: dict) -> str:
    s = summary
    r = s["rmse"]
    g = s["gains"]
    if isinstance(g, dict):
        gains = f"{g['source']}: Kp = diag({', '.join(f'{v:g}' for v in g['kp'])}), " \
                f"Kd = diag({', '.join(f'{v:g}' for v in g['kd'])})"
    else:
        gains = g or "not recorded"
    viol = f"{s['theta_dot_violations']} samples"
    if s["first_violation_t_s"] is not None:
        viol += f" (first at t = {s['first_violation_t_s']:.3f} s)"
    rows = [
        ("scenario", s["scenario"] or "not recorded"),
        ("clock", s["clock"]),
        ("gains", gains),
        ("a (bound on \\|θ̇\\|)", f"{s['a']:.4f} rad/s ({s['a_source']})"),
        ("plant states", f"{s['states']} over {s['duration_s']:.2f} s ({s['state_messages']} messages)"),
        ("max \\|θ̇\\|", f"{s['max_abs_theta_dot']:.4f} rad/s at t = {_fmt(s['t_max_abs_theta_dot_s'], '.3f')} s"),
        ("samples with \\|θ̇\\| > a", viol),
        ("monitor violations", _fmt(s["monitor_violations"], "d")),
        ("e-stops engaged", str(s["estops_engaged"])),
        ("RMSE x, y, θ", f"{_fmt(r['x'])} m, {_fmt(r['y'])} m, {_fmt(r['theta'])} rad"),
        ("final tracking error", _fmt(s["final_tracking_error_m"], ".4f", "m")),
        ("final error (path end / goal)", _fmt(s["final_error_m"], ".4f", "m")),
        ("peak wheel force", f"{s['max_abs_wheel_force']:.1f} N"),
        ("saturated / stale steps", f"{s['saturated_steps']} / {s['stale_steps']}"),
    ]
    nav = s.get("navigation")
    if nav:
        seen = (f"{nav['collisions']} collisions, min clearance {_fmt(nav['min_clearance_m'], '.3f')} m"
                if nav.get("collisions_observed", True) else "collisions not observed (no sim/truth)")
        rows.append(("navigation", f"path {nav['path_length_m']:.2f} m, {seen}, arrived {nav['arrived']}"))
    lines = [f"# Run report: {s['scenario'] or Path(s['file']).stem}", "",
             f"From `{s['file']}` alone"
             + ("." if s["file_finished"] else
                " — **the file was not finished** (recorder killed?): read up to its last complete chunk."),
             "", "| quantity | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    lines += ["", "## Figures", ""]
    lines += [f"### {title}\n\n![{title}]({name})\n" for name, title in FIGURES.items()]
    if s["estop_events"]:
        lines += ["## E-stop events", "", "| t (s) | engaged | source | reason |", "|---|---|---|---|"]
        lines += [f"| {e['t_s']:.3f} | {e['engaged']} | {e['source']} | {e['reason']} |" for e in s["estop_events"]]
        lines.append("")
    lines += ["## Messages per key", "", "| key | messages | undecodable |", "|---|---|---|"]
    lines += [f"| `{k}` | {n} | {s['undecodable'].get(k, 0)} |" for k, n in s["messages"].items()]
    return "\n".join(lines) + "\n"


# -- CLI ---------------------------------------------------------------------------------------

def resolve_input(target: str) -> Path:
    """RUN_DIR (its run.mcap, or its only .mcap) or a FILE.mcap; ConfigError when there is none."""
    from services.runtime.errors import ConfigError

    p = Path(target)
    if p.is_dir():
        if (p / "run.mcap").is_file():
            p = p / "run.mcap"
        else:
            found = sorted(p.glob("*.mcap"))
            if len(found) != 1:
                raise ConfigError(f"{p}: no run.mcap" + (f" and {len(found)} other .mcap files" if found else ""))
            p = found[0]
    elif not p.is_file():
        raise ConfigError(f"no such run directory or MCAP file: {p}")
    try:
        with open(p, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise ConfigError(f"cannot read {p}: {exc.strerror or exc}") from None
    if head != MAGIC:
        raise ConfigError(f"{p} is not an MCAP file")
    return p


def report(path: Path, out: Path) -> dict:
    """Write the figures, index.md and report.json for one MCAP file into `out`; return the summary."""
    out.mkdir(parents=True, exist_ok=True)
    rec = load_recording(path)
    s = series(rec)
    summary = summarize(rec, s)
    write_figures(rec, s, out)
    (out / "index.md").write_text(index_md(summary))
    (out / "report.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    summary["out"] = str(out)
    return summary


def main(argv: list[str]) -> int:
    from services.runtime.config import _Parser
    from services.runtime.errors import ConfigError

    p = _Parser(prog="cushion report", description="Paper-style figures and a summary table from a recorded run.")
    p.add_argument("target", help="a run directory (with run.mcap) or an .mcap file")
    p.add_argument("--out", help="output directory (default: RUN_DIR/report, or <file>-report next to the file)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)
    path = resolve_input(args.target)
    if args.out:
        out = Path(args.out)
    else:
        out = path.parent / ("report" if path.name == "run.mcap" else f"{path.stem}-report")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    summary = report(path, out)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(f"report of {path} ({summary['states']} states, max |θ̇| {summary['max_abs_theta_dot']:.4f} rad/s, "
              f"{summary['theta_dot_violations']} samples over a = {summary['a']:.4f}) written to {out}/index.md")
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
