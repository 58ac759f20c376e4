"""Tables for the closing note, computed with the in-process batch simulator (pure, no printing)."""

from __future__ import annotations

from collections.abc import Iterable

from services.common.gains import GAIN_PRESETS
from services.sim.batch import simulate


def gain_table(
    paths: Iterable[str] = ("eq28", "eq13-step"),
    loads: Iterable[float] = (60, 50, 0, 75),
    presets: Iterable[str] = tuple(GAIN_PRESETS),
    nominal_load_kg: float = 60.0,
    **sim_kwargs,
) -> list[dict]:
    """One row per (path, gain preset, true load): the controller always assumes
    nominal_load_kg. Row keys: path, gains, true_load_kg, max_abs_theta_dot (rad/s),
    theta_dot_violations, rmse_x, rmse_y (m), rmse_theta (rad), max_wheel_force (N) and
    when it occurred t_max_wheel_force_s (s), saturated_steps. Extra keyword arguments go to
    `services.sim.batch.simulate`."""
    rows = []
    for path in paths:
        for preset in presets:
            for m in loads:
                r = simulate(path, preset, true_load_kg=float(m), nominal_load_kg=nominal_load_kg, **sim_kwargs)
                met = r.metrics
                rows.append(
                    {
                        "path": path,
                        "gains": preset,
                        "true_load_kg": float(m),
                        "max_abs_theta_dot": met["max_abs_theta_dot"],
                        "theta_dot_violations": met["theta_dot_violations"],
                        "rmse_x": met["rmse"]["x"],
                        "rmse_y": met["rmse"]["y"],
                        "rmse_theta": met["rmse"]["theta"],
                        "max_wheel_force": met["max_abs_wheel_force"],
                        "t_max_wheel_force_s": met["t_max_abs_wheel_force_s"],
                        "saturated_steps": met["saturated_steps"],
                    }
                )
    return rows
