"""In-process closed loop for a world scenario: the distributed stack's cores minus the bus.

The same cores as the services, in the order the sim-lockstep stack runs them. Per tick k
(t_k = k · dt, dt = 1/control_hz = 5 ms by default; every grid is on integer ns):

1. the plant state (X, Ẋ) at t_k is "published"; the world (`World.clearance`) gives the
   footprint clearance at (x, y) and whether the footprint is in collision (clearance ≤ 0).
   Clearance does not feed back (no contact model), so it is evaluated for all ticks in one
   vectorised call after the loop: the same numbers, a third of the run time saved;
2. on the ranger grid (every 1/ranger_hz = 50 ms): reading = RangerArray.measure(world, x, y,
   θ, rng), with ``rng = np.random.default_rng(scenario.seed)`` created once per run and
   drawn only by these calls, in order (the ultrasonics node does the same);
3. on the planner grid (every planner_period_s = 0.2 s, a multiple of the ranger period):
   the planner core ("fuzzy": services/planner/core.py, "apf": services/planner/apf.py,
   through the planner node's adapter `services.planner.select.Planner`) steps with the
   TRUE pose (x, y, θ), the reading taken at this same tick and the goal (x, y, tolerance);
   its output becomes RefSample(stamp_ns=t_k, next_ns=t_k + period,
   mode=the planner's mode);
4. the controller core (`services.controller.core.step`; paper-safe gains, nominal 60 kg by
   default) computes u_k from the newest sample; the plant's gate saturates it per wheel (the
   twin's gate, `services.common.gate.PlantGate`, through `services.sim.plant.plant_step_f` on a float state; the
   command is fresh and there is no e-stop here) and eq. (1) is integrated over [t_k, t_k+1)
   with the scenario's TRUE load (physics_hz / control_hz RK4 sub-steps, u held).

The run ends at the first tick at which the planner's latest mode is "arrived", the robot is
within the goal tolerance and nearly at rest (linear speed < `REST_SPEED`), or at
scenario.time_limit. That final tick is recorded and its command computed (what the stack
would publish) but not integrated, as in `services.sim.batch`. Collisions are counted, not
simulated: the footprint passes through obstacles (no contact model), so a run with a
collision continues and reports it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.common.gate import Command, GateParams, PlantGate
from services.common.limits import A_SAFE, REST_SPEED
from services.common.model import CONTROL_HZ, DEFAULT_F_MAX, PHYSICS_HZ, PlantParams
from services.common.reference import RefSample
from services.controller.core import ControllerParams, ControllerState, step
from services.sim.batch import _resolve_gains
from services.sim.metrics import RunMetrics, WorldMetrics
from services.sim.plant import plant_step_f
from twin.scenario import Scenario
from twin.ultrasonic import RangerArray, Reading

__all__ = [
    "PLANNERS", "WorldResult", "WorldSimError",
    "check_settings", "default_planner_params", "make_planner", "simulate_world",
]

PLANNERS = ("fuzzy", "apf")


class WorldSimError(ValueError):
    """Inconsistent world-simulation settings (unknown planner, rates off the nanosecond grid)."""


@dataclass(frozen=True, eq=False)
class WorldResult:
    """One closed-loop run of a world scenario.

    Per tick k = 0..n (None when record=False): t (s), X [m, m, rad], Xdot [m/s, m/s, rad/s],
    Xd (the reference the controller tracked, evaluated at t_k), u (N, applied from t_k, after
    saturation), clearance (m, footprint edge to the nearest surface).
    Per ranger reading: range_t (s), range_pose (pose it was measured at), ranges (D_L, D_F, D_R, m).
    Per planner step: plan_t (s), plan_pose (pose given to the planner), plan_ranges (the
    ranges it used, m), plan_Xd, plan_Xd_dot (the reference it returned), plan_modes.
    metrics: see `simulate_world`.
    """

    scenario: str
    planner: str
    gains: str
    metrics: dict
    t: np.ndarray | None = None
    X: np.ndarray | None = None
    Xdot: np.ndarray | None = None
    Xd: np.ndarray | None = None
    u: np.ndarray | None = None
    clearance: np.ndarray | None = None
    range_t: np.ndarray | None = None
    range_pose: np.ndarray | None = None
    ranges: np.ndarray | None = None
    plan_t: np.ndarray | None = None
    plan_pose: np.ndarray | None = None
    plan_ranges: np.ndarray | None = None
    plan_Xd: np.ndarray | None = None
    plan_Xd_dot: np.ndarray | None = None
    plan_modes: tuple[str, ...] | None = None


def default_planner_params(name: str, scenario: Scenario, decision_period_s: float = 0.2) -> Any:
    """The planner core's parameters for `scenario`: its speed (m/s), footprint radius (m).

    fuzzy: `PlannerParams(speed=scenario.speed, period_s=decision_period_s)` (the period T of
    eq. 10: the fuzzy decision runs once per T whatever the call rate); apf:
    `ApfParams(v_max=scenario.speed, robot_radius=scenario.robot_radius)` (the APF core has no
    period: it integrates whatever interval it is called at). Raises WorldSimError for an unknown name.
    """
    if name == "fuzzy":
        from services.planner.core import PlannerParams

        return PlannerParams(speed=scenario.speed, period_s=decision_period_s)
    if name == "apf":
        from services.planner.apf import ApfParams

        return ApfParams(v_max=scenario.speed, robot_radius=scenario.robot_radius)
    raise WorldSimError(f"unknown planner {name!r}; known: {', '.join(PLANNERS)}.")


def make_planner(
    name: str, scenario: Scenario, decision_period_s: float = 0.2, params: Any | None = None, max_range: float = 4.0
):
    """The planner node's adapter (`services.planner.select.Planner`) for `scenario`.

    `.step(t_s, pose, (D_L, D_F, D_R), (gx, gy, tolerance)) -> RefOut`; params default to
    `default_planner_params(name, scenario, decision_period_s)`; max_range (m) is the sonars'
    "no echo" value.
    """
    from services.planner.select import Planner

    if params is None:
        params = default_planner_params(name, scenario, decision_period_s)
    return Planner(name, params, max_range=max_range)


def _grid_ns(period_s: float, what: str) -> int:
    if not (isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0):
        raise WorldSimError(f"{what} period must be a positive number of seconds, got {period_s!r}.")
    ns = round(period_s * 1e9)
    if abs(ns - period_s * 1e9) > 1e-3:
        raise WorldSimError(f"{what} period {period_s!r} s must be a whole number of ns.")
    return int(ns)


def check_settings(
    control_hz: int = CONTROL_HZ, ranger_hz: float = 20, planner_period_s: float = 0.2, physics_hz: int = PHYSICS_HZ
) -> tuple[int, int, int]:
    """Check the rates of `simulate_world`; return (control, ranger, planner) periods in ns.

    control_hz must divide 1e9 and physics_hz (Hz); the ranger period 1/ranger_hz (s) must be
    a multiple of the control period, and planner_period_s (s) a multiple of the ranger
    period. Raises WorldSimError otherwise.
    """
    if not (isinstance(control_hz, int) and control_hz > 0 and 1_000_000_000 % control_hz == 0):
        raise WorldSimError(f"control_hz ({control_hz!r}) must be a positive integer dividing 1e9.")
    if not (isinstance(physics_hz, int) and physics_hz > 0 and physics_hz % control_hz == 0):
        raise WorldSimError(f"physics_hz ({physics_hz!r}) must be a whole multiple of control_hz ({control_hz}).")
    dt_ns = 1_000_000_000 // control_hz
    if not (isinstance(ranger_hz, int | float) and math.isfinite(ranger_hz) and ranger_hz > 0):
        raise WorldSimError(f"ranger_hz must be a positive number of Hz, got {ranger_hz!r}.")
    ranger_ns = _grid_ns(1.0 / ranger_hz, "ranger")
    plan_ns = _grid_ns(planner_period_s, "planner")
    if ranger_ns % dt_ns:
        raise WorldSimError(f"ranger period {ranger_ns} ns must be a multiple of the control period {dt_ns} ns.")
    if plan_ns % ranger_ns:
        raise WorldSimError(f"planner period {planner_period_s} s must be a multiple of the ranger period "
                            f"{ranger_ns / 1e9} s.")
    return dt_ns, ranger_ns, plan_ns


def simulate_world(
    scenario: Scenario,
    planner: str = "fuzzy",
    gains: Any = "paper-safe",
    nominal_load_kg: float = 60.0,
    control_hz: int = CONTROL_HZ,
    ranger_hz: float = 20,
    planner_period_s: float = 0.2,
    record: bool = True,
    a: float = A_SAFE,
    *,
    physics_hz: int = PHYSICS_HZ,
    f_max: float | None = None,
    rangers: RangerArray | None = None,
    planner_params: Any | None = None,
    decision_period_s: float = 0.2,
    time_limit: float | None = None,
) -> WorldResult:
    """Run `scenario` in closed loop with planner "fuzzy" | "apf" (see the module docstring).

    gains: preset name or `Gains`; nominal_load_kg: the load (kg) the controller assumes (the
    plant carries scenario.load_kg); control_hz (Hz, divides 1e9); ranger_hz (Hz): sensing
    rate, its period a multiple of the control period; planner_period_s (s): a multiple of the
    ranger period; record: keep the per-tick arrays; a: safe |θ̇| (rad/s) for the metrics.
    Keyword-only: physics_hz (RK4 rate, a multiple of control_hz), f_max (N, per wheel; None =
    DEFAULT_F_MAX), rangers (default: the paper's three sonars with the scenario's noise std),
    planner_params (the core's own parameters; default `default_planner_params`),
    decision_period_s (s: the fuzzy decision period T of eq. 10, PlannerParams.period_s; the
    planner is CALLED every planner_period_s and decides once per T), time_limit (s, default
    scenario.time_limit). The planner node calls the core every 50 ms with T = 0.2 s: pass
    planner_period_s=0.05 to run that schedule.

    metrics (plain JSON-ready values): everything `RunMetrics.result()` gives (|θ̇| peak and
    violations of |θ̇| ≤ a, tracking RMSE, wheel forces, saturation), everything
    `WorldMetrics.result()` gives (the distributed run summary's definitions: reached_goal =
    arrived with no collision, arrived, arrival_t_s, final_goal_distance_m, path_length_m
    (driven), collisions (distinct events), collision_ticks, min_clearance_m,
    max_abs_theta_d_dot (rad/s, over the planner's samples, Xd_dot[2])), plus scenario,
    planner, gains, load_kg, stop_reason ("arrived" | "time_limit"), time_s (arrival time, else
    the time limit), max_abs_theta_d_dot_tracked (rad/s, the reference as the controller
    evaluated it at every tick), planner_modes (planner steps per mode), controller_stop_ticks
    (ticks the controller was not tracking), readings, planner_steps.
    """
    if planner not in PLANNERS:
        raise WorldSimError(f"unknown planner {planner!r}; known: {', '.join(PLANNERS)}.")
    dt_ns, ranger_ns, plan_ns = check_settings(control_hz, ranger_hz, planner_period_s, physics_hz)
    g, gname = _resolve_gains(gains)
    cparams = ControllerParams(gains=g, m_nom=float(nominal_load_kg)).validate()
    plant = PlantParams(m=float(scenario.load_kg), f_max=DEFAULT_F_MAX if f_max is None else float(f_max))
    plant.validate()
    gate = PlantGate(GateParams(f_max=plant.f_max))
    world = scenario.world()
    sensors = rangers if rangers is not None else RangerArray.default(noise_std=scenario.sensor_noise)
    plan = make_planner(planner, scenario, decision_period_s, planner_params, max_range=sensors.max_range)
    goal = (float(scenario.goal[0]), float(scenario.goal[1]), float(scenario.goal_tolerance))
    rng = np.random.default_rng(scenario.seed)
    metrics = RunMetrics(a=a)

    limit = float(scenario.time_limit if time_limit is None else time_limit)
    n = int(round(limit * 1e9)) // dt_ns
    dt = dt_ns / 1e9
    substeps = physics_hz // control_hz
    gx, gy, tol = float(scenario.goal[0]), float(scenario.goal[1]), float(scenario.goal_tolerance)

    # The plant state [x, y, θ, ẋ, ẏ, θ̇] as Python floats: the cores take it as sequences, and
    # floats spare the loop the arrays `integrate` would build and it would turn back into floats.
    S = [*np.array(scenario.start, dtype=float).tolist()[:3], 0.0, 0.0, 0.0]
    cstate = ControllerState()
    ref: RefSample | None = None
    arrived_seen = False  # the planner said "arrived" (WorldMetrics' rule: latched)
    reading: Reading | None = None

    if record:
        T = np.empty(n + 1)
        XS, VS, XDS, US = (np.empty((n + 1, 3)) for _ in range(4))
    range_log: list[tuple] = []
    plan_log: list[tuple] = []
    plan_modes: Counter[str] = Counter()
    xy_log: list[tuple[float, float]] = []  # positions and linear velocities per tick, for the world
    vxy_log: list[tuple[float, float]] = []  # metrics after the loop (lists: cheaper than array stores)
    ref_f: tuple | None = None  # the reference sample's components as Python floats (see step 4)
    plan_ticks: list[tuple[int, float, str]] = []  # (tick, θ̇_d, mode) per planner step
    max_thd_tracked = 0.0
    stop_ticks = 0
    stop_reason = "time_limit"
    k_end = n
    for k in range(n + 1):
        t_ns = k * dt_ns
        t_s = t_ns / 1e9
        x, y, th, vx, vy, _ = S
        X, Xdot = S[:3], S[3:]
        # 1. state; its clearance is evaluated for all ticks at once after the loop (it does not
        # feed back: there is no contact model), with the same World.clearance.
        xy_log.append((x, y))
        vxy_log.append((vx, vy))
        # 2. sensing on the ranger grid
        if t_ns % ranger_ns == 0:
            reading = sensors.measure(world, x, y, th, rng)
            if record:
                range_log.append((t_s, x, y, th, reading.d_left, reading.d_front, reading.d_right))
        # 3. planning on the planner grid, with the reading of this tick
        if t_ns % plan_ns == 0:
            out = plan.step(t_s, (x, y, th), (reading.d_left, reading.d_front, reading.d_right), goal)
            arrived_seen = arrived_seen or out.mode == "arrived"
            plan_modes[out.mode] += 1
            plan_ticks.append((k, float(out.Xd_dot[2]), out.mode))
            ref = RefSample(stamp_ns=t_ns, Xd=out.Xd, Xd_dot=out.Xd_dot, Xd_ddot=out.Xd_ddot,
                            next_ns=t_ns + plan_ns, mode=out.mode)
            ref_f = (ref.stamp_ns, *ref.Xd.tolist(), *ref.Xd_dot.tolist(), *ref.Xd_ddot.tolist())
            if record:
                plan_log.append((t_s, x, y, th, reading.d_left, reading.d_front, reading.d_right,
                                 *out.Xd, *out.Xd_dot, out.mode))
        # 4. control, saturation, integration
        cstate, u, cmode = step(cstate, t_ns, X, Xdot, ref, False, cparams)
        if cmode != "track":
            stop_ticks += 1
        rep, S_next = plant_step_f(gate, plant, t_ns, S, Command(t_ns, u, cmode), dt, substeps, advance=k < n)
        u_sat, sat = rep.u_applied, rep.saturated
        if ref_f is not None:
            # `reference_at(ref, t_ns)` on Python floats: the same operations in the same order
            # (Xd + Ẋd Δt + (½ Ẍd) Δt², Ẋd + Ẍd Δt), so the same bits, without five small arrays.
            stamp, xd0, xd1, xd2, xv0, xv1, xv2, xa0, xa1, xa2 = ref_f
            d = (t_ns - stamp) / 1e9
            dd = d * d
            Xd = (xd0 + xv0 * d + 0.5 * xa0 * dd, xd1 + xv1 * d + 0.5 * xa1 * dd, xd2 + xv2 * d + 0.5 * xa2 * dd)
            w = abs(xv2 + xa2 * d)
            if w > max_thd_tracked:
                max_thd_tracked = w
        else:
            Xd = None
        metrics.add(t_s, X, Xdot, Xd, saturated=sat, u=u_sat)
        if record:
            T[k], XS[k], VS[k], US[k] = t_s, X, Xdot, u_sat
            XDS[k] = Xd if Xd is not None else np.nan
        if arrived_seen and math.hypot(gx - x, gy - y) <= tol and math.hypot(vx, vy) < REST_SPEED:
            stop_reason, k_end = "arrived", k
            break
        S = S_next

    xy = np.array(xy_log[: k_end + 1], dtype=float).reshape(-1, 2)
    clear = np.asarray(world.clearance(xy[:, 0], xy[:, 1]), dtype=float)
    # Replay the run through the run summary's WorldMetrics (same definitions as the distributed
    # run): per tick, this tick's reference (if any) first, as the loop above ran them, then the state.
    wm = WorldMetrics((gx, gy), tol, rest_speed=REST_SPEED)
    plans = iter(plan_ticks)
    nxt = next(plans, None)
    clear_f = clear.tolist()  # Python floats: the same values as float(clear[k]), without a numpy scalar a tick
    for k in range(k_end + 1):
        while nxt is not None and nxt[0] == k:
            wm.add_reference(nxt[1], nxt[2])
            nxt = next(plans, None)
        c = clear_f[k]
        wm.add_state(k * dt_ns / 1e9, xy_log[k], vxy_log[k], c, c <= 0.0)
    m = metrics.result()
    m.update(wm.result())
    if stop_reason == "arrived" and m.get("arrival_t_s") != k_end * dt_ns / 1e9:
        raise AssertionError(f"arrival rule disagrees with WorldMetrics: {m.get('arrival_t_s')} s")
    m.update(
        scenario=scenario.name,
        planner=planner,
        gains=gname,
        load_kg=float(scenario.load_kg),
        stop_reason=stop_reason,
        time_s=k_end * dt_ns / 1e9,
        max_abs_theta_d_dot_tracked=max_thd_tracked,
        planner_modes=dict(sorted(plan_modes.items())),
        controller_stop_ticks=stop_ticks,
        readings=k_end * dt_ns // ranger_ns + 1,
        planner_steps=sum(plan_modes.values()),
    )
    if not record:
        return WorldResult(scenario.name, planner, gname, m)
    s = slice(0, k_end + 1)
    rl = np.array(range_log, dtype=float).reshape(-1, 7)
    pl_modes = tuple(str(r[-1]) for r in plan_log)
    pl = np.array([r[:-1] for r in plan_log], dtype=float).reshape(-1, 13)
    return WorldResult(
        scenario=scenario.name,
        planner=planner,
        gains=gname,
        metrics=m,
        t=T[s].copy(),
        X=XS[s].copy(),
        Xdot=VS[s].copy(),
        Xd=XDS[s].copy(),
        u=US[s].copy(),
        clearance=clear,
        range_t=rl[:, 0].copy(),
        range_pose=rl[:, 1:4].copy(),
        ranges=rl[:, 4:7].copy(),
        plan_t=pl[:, 0].copy(),
        plan_pose=pl[:, 1:4].copy(),
        plan_ranges=pl[:, 4:7].copy(),
        plan_Xd=pl[:, 7:10].copy(),
        plan_Xd_dot=pl[:, 10:13].copy(),
        plan_modes=pl_modes,
    )
