"""Scenario catalogue: a name (or file) -> start state, run length and what drives the reference.

Two kinds: `path` scenarios replay a fixed reference path of the paper
(`eq28`, `eq13-step`; services/reference), `world` scenarios are rooms with
obstacles that the planner navigates (twin/scenario.py). Every service
resolves the same name here, so the twin, the reference source and the run
summary agree on the start and the length of a run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

SETTLE_S = 3.0
"""Time the run continues after a fixed path ends, so the robot comes to rest (s)."""


class UnknownScenario(ValueError):
    """A scenario name that is neither built in nor a readable file."""


@dataclass(frozen=True)
class ScenarioSpec:
    """A resolved scenario: X0 [m, m, rad], Xdot0 [m/s, m/s, rad/s], duration_s (s)."""

    name: str
    kind: str  # "path" | "world"
    X0: tuple[float, float, float]
    Xdot0: tuple[float, float, float]
    duration_s: float
    source: Any  # the PiecewisePath or the twin.scenario.Scenario


def fixed_paths() -> dict[str, Any]:
    from services.common.paths import PATHS

    return PATHS


def resolve(name: str) -> ScenarioSpec:
    """Resolve a scenario name; raise UnknownScenario (a ValueError) naming the known ones."""
    from services.common.paths import initial_state

    paths = fixed_paths()
    if name in paths:
        path = paths[name]()
        X0, Xdot0 = initial_state(path)
        return ScenarioSpec(name, "path", _t3(X0), _t3(Xdot0), float(path.duration) + SETTLE_S, path)
    known = sorted(paths)
    try:
        from . import scenario as sc
    except ImportError:
        sc = None
    if sc is not None:
        known += sorted(sc.BUILTIN)
        try:
            scenarios = sc.get_scenario(name)
        except sc.ScenarioError as exc:
            if name in sc.BUILTIN or "/" in name or name.endswith((".json", ".toml")):
                raise UnknownScenario(str(exc)) from None
            scenarios = None
        if scenarios:
            if len(scenarios) != 1:
                raise UnknownScenario(f"{name} holds {len(scenarios)} scenarios; `cushion run` takes one "
                                      "(use `cushion sweep` for a set)")
            s = scenarios[0]
            return ScenarioSpec(s.name, "world", _t3(s.start), (0.0, 0.0, 0.0), float(s.time_limit), s)
    raise UnknownScenario(f"unknown scenario {name!r} (known: {', '.join(known)}; or a .json/.toml file)")


def _t3(v) -> tuple[float, float, float]:
    a, b, c = (float(x) for x in v)
    return (a, b, c)


def rangers_for(scenario):
    """The ranger array a world scenario is sensed with (the twin's sonars and the batch sim alike).

    The paper's three sonars (left +45°, front 0°, right −45°, 30° cones, 4 m),
    with the scenario's range noise (m, 1σ).
    """
    from .ultrasonic import RangerArray

    return RangerArray.default(noise_std=float(scenario.sensor_noise))
