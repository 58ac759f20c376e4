"""The plant as the in-process simulators step it: the plant's gate, then eq. (1).

`services.sim.batch` and `services.sim.worldsim` call `plant_step` every tick, as the twin's
`PlantCore.step` does: the gate (`services.common.gate.PlantGate`) decides the force from the
command, the e-stop latch and the true wheel rim speeds B(θ)ᵀ Ẋ, and eq. (1) is integrated with
that force held. In those loops the command is the one computed for this very tick and there is
no e-stop, so the gate only saturates (its cheap path); the other inputs are here so that the
same function can be held to the gate's contract (tests/unit/test_plant_gate.py).
"""

from __future__ import annotations

import numpy as np

from services.common.gate import Command, GateReport, PlantGate
from services.common.model import PlantParams, _floats3, integrate_f, wheel_speeds


def plant_step(
    gate: PlantGate,
    plant: PlantParams,
    t_ns: int,
    X: np.ndarray,
    Xdot: np.ndarray,
    cmd: Command | None,
    dt: float,
    substeps: int,
    *,
    advance: bool = True,
    estop_since_ns: int | None = None,
    zero_since_ns: int | None = None,
) -> tuple[GateReport, np.ndarray, np.ndarray]:
    """One control period from t_ns (ns): (the gate's report, X, Ẋ at t_ns + dt).

    X [m, m, rad], Xdot [m/s, m/s, rad/s]: the state at t_ns; cmd: the latest command; dt (s),
    substeps: the control period and its RK4 steps; advance=False: the final tick, whose force
    is decided and reported but not integrated (X, Xdot come back unchanged). estop_since_ns,
    zero_since_ns: the gate's e-stop latch and hold timer (pass back report.zero_since_ns).
    """
    # One step, two state forms: the arrays go through the float form (the same gate call, the same kernel).
    rep, nxt = plant_step_f(gate, plant, t_ns, _floats3(X) + _floats3(Xdot), cmd, dt, substeps, advance=advance,
                            estop_since_ns=estop_since_ns, zero_since_ns=zero_since_ns)
    if not advance:
        return rep, X, Xdot
    return rep, np.array(nxt[:3]), np.array(nxt[3:])


def plant_step_f(
    gate: PlantGate,
    plant: PlantParams,
    t_ns: int,
    state: list[float],
    cmd: Command | None,
    dt: float,
    substeps: int,
    *,
    advance: bool = True,
    estop_since_ns: int | None = None,
    zero_since_ns: int | None = None,
) -> tuple[GateReport, list[float]]:
    """`plant_step` on a float state [x, y, θ, ẋ, ẏ, θ̇] (m, m, rad, m/s, m/s, rad/s): (report, next state).

    The same gate call and the same RK4 kernel (`integrate_f`), so the same bits; the
    simulators' loops keep the state as Python floats and skip two arrays a tick.
    advance=False returns `state` itself.
    """
    rep = gate.force(t_ns, cmd, lambda: wheel_speeds(state[2], state[3:6], plant.l), estop_since_ns, zero_since_ns)
    if advance:
        return rep, integrate_f(state, rep.u_applied, dt, substeps, plant)
    return rep, state
