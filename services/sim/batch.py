"""In-process batch simulator for a fixed reference path: the distributed loop minus the bus.

Per tick k (t_k = k / control_hz, integer ns), in the order the sim-lockstep stack runs:
1. the plant state X(t_k), Ẋ(t_k) is "published";
2. the reference source publishes a sample if one is due at t_k (20 Hz grid, with
   next_ns), exactly as the reference node answers for its tick;
3. the controller state machine (`services.controller.core.step`) computes u_k from the
   newest sample evaluated at t_k by `reference_at`;
4. the plant's gate (`services.common.gate.PlantGate`, the twin's, through
   `services.sim.plant.plant_step`) saturates u_k per wheel (the command is fresh and there
   is no e-stop here) and eq. (1) is integrated over [t_k, t_k+1) with
   physics_hz / control_hz RK4 sub-steps, u held.
The final tick t_n = t_end is recorded and its command computed (what the stack would
publish at that tick) but not integrated. Metrics use the same `RunMetrics` as the run
summary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.gains import GAIN_PRESETS, Gains
from services.common.gate import Command, GateParams, PlantGate
from services.common.limits import A_SAFE
from services.common.model import CONTROL_HZ, DEFAULT_F_MAX, PHYSICS_HZ, PlantParams
from services.common.paths import PiecewisePath, get_path, initial_state
from services.common.reference import reference_at
from services.controller.core import ControllerParams, ControllerState, step
from services.reference.core import REF_PERIOD_S, ReferenceSource
from services.sim.metrics import RunMetrics
from services.sim.plant import plant_step


@dataclass(frozen=True, eq=False)
class SimResult:
    """Arrays over ticks k = 0..n: t (s), X, Xdot, Xd (reference the controller tracked),
    u (wheel forces applied from t_k, N, after saturation), saturated (bool), modes
    (controller mode per tick); metrics = RunMetrics.result()."""

    path: str
    gains: str
    true_load_kg: float
    nominal_load_kg: float
    t: np.ndarray
    X: np.ndarray
    Xdot: np.ndarray
    Xd: np.ndarray
    u: np.ndarray
    saturated: np.ndarray
    modes: tuple[str, ...]
    metrics: dict


def _resolve_gains(gains: Gains | str) -> tuple[Gains, str]:
    if isinstance(gains, Gains):
        return gains.validate(), gains.source or "custom"
    try:
        return GAIN_PRESETS[gains], gains
    except KeyError:
        known = ", ".join(sorted(GAIN_PRESETS))
        raise ValueError(f"unknown gain preset {gains!r}; known: {known}.") from None


def simulate(
    path: PiecewisePath | str,
    gains: Gains | str = "paper-safe",
    true_load_kg: float = 60.0,
    nominal_load_kg: float = 60.0,
    control_hz: int = CONTROL_HZ,
    physics_hz: int = PHYSICS_HZ,
    f_max: float | None = None,
    t_end: float | None = None,
    a: float = A_SAFE,
    ref_period_s: float = REF_PERIOD_S,
    X0: np.ndarray | None = None,
    Xdot0: np.ndarray | None = None,
) -> SimResult:
    """Simulate tracking of `path` (object or PATHS name) with the controller core.

    gains: Gains or preset name; true_load_kg: the plant's load; nominal_load_kg: the load
    the controller assumes; f_max: per-wheel limit (N), None = DEFAULT_F_MAX, math.inf =
    none; t_end: s, None = path duration; a: safe |θ̇| (rad/s) for the metrics; X0, Xdot0:
    initial state, default on the path (`initial_state`). ValueError for inconsistent rates.
    """
    p = get_path(path) if isinstance(path, str) else path
    g, gname = _resolve_gains(gains)
    if control_hz <= 0 or physics_hz % control_hz != 0:
        raise ValueError(f"physics_hz ({physics_hz}) must be a whole multiple of control_hz ({control_hz}).")
    if 1_000_000_000 % control_hz != 0:
        raise ValueError(f"control_hz ({control_hz}) must divide 1e9 so ticks are whole nanoseconds.")
    dt_ns = 1_000_000_000 // control_hz
    source = ReferenceSource(p, period_s=ref_period_s)
    if source.period_ns % dt_ns != 0:
        raise ValueError(f"reference period {ref_period_s} s must be a multiple of the control period.")
    f_lim = DEFAULT_F_MAX if f_max is None else float(f_max)
    plant = PlantParams(m=float(true_load_kg), f_max=f_lim).validate()
    gate = PlantGate(GateParams(f_max=f_lim))
    cparams = ControllerParams(gains=g, m_nom=float(nominal_load_kg)).validate()
    if cparams.stop.tau_s < 2.0 / control_hz:
        raise ValueError("stop time constant must exceed twice the control period (monotone braking).")

    t_end = p.duration if t_end is None else float(t_end)
    n = int(round(t_end * control_hz))
    dt = dt_ns / 1e9
    substeps = physics_hz // control_hz

    X, Xdot = initial_state(p)
    if X0 is not None:
        X = np.array(X0, dtype=float)
    if Xdot0 is not None:
        Xdot = np.array(Xdot0, dtype=float)
    cstate = ControllerState()
    metrics = RunMetrics(a=a)
    ref = None
    T = np.empty(n + 1)
    XS, VS, XDS, US = (np.empty((n + 1, 3)) for _ in range(4))
    SAT = np.zeros(n + 1, dtype=bool)
    modes: list[str] = []
    for k in range(n + 1):
        t_ns = k * dt_ns
        new_ref = source.tick(t_ns)
        if new_ref is not None:
            ref = new_ref
        cstate, u, mode = step(cstate, t_ns, X, Xdot, ref, False, cparams)
        rep, X_next, Xdot_next = plant_step(gate, plant, t_ns, X, Xdot, Command(t_ns, u, mode), dt, substeps,
                                            advance=k < n)
        u_sat, sat = rep.u_applied, rep.saturated
        Xd = reference_at(ref, t_ns)[0] if ref is not None else np.full(3, np.nan)
        metrics.add(t_ns / 1e9, X, Xdot, Xd if ref is not None else None, saturated=sat, u=u_sat)
        T[k], XS[k], VS[k], XDS[k], US[k], SAT[k] = t_ns / 1e9, X, Xdot, Xd, u_sat, sat
        modes.append(mode)
        X, Xdot = X_next, Xdot_next
    return SimResult(
        path=p.name or "custom",
        gains=gname,
        true_load_kg=float(true_load_kg),
        nominal_load_kg=float(nominal_load_kg),
        t=T,
        X=XS,
        Xdot=VS,
        Xd=XDS,
        u=US,
        saturated=SAT,
        modes=tuple(modes),
        metrics=metrics.result(),
    )
