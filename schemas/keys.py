"""Key expressions: every key is `cushion/<robot>/<group>/<name>` (docs/architecture.md).

Keys are derived here and nowhere else, so a service never spells a literal
key: it asks for `Keys(robot).wheels` or `key_for(robot, "cmd/wheels")`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from . import messages as m

PREFIX = "cushion"
DEFAULT_ROBOT = "r1"
_ROBOT_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")
_NAME_RE = re.compile(r"^[a-z0-9_]+(/[a-z0-9_]+)*$")

#: The message catalogue: relative key -> message type.
TOPICS: dict[str, type[m.Message]] = {
    "sense/pose": m.Pose2D,
    "sense/pose_lost": m.PoseLost,
    "sense/ranges": m.Ranges,
    "sense/camera": m.CameraFrame,
    "plan/goal": m.Goal,
    "plan/reference": m.Reference,
    "control/load": m.Load,
    "control/gains": m.Gains,
    "cmd/wheels": m.WheelForces,
    "state/plant": m.PlantState,
    "state/estimate": m.StateEstimate,
    "safety/status": m.SafetyStatus,
    "safety/estop": m.EStop,
    "safety/verdict": m.Verdict,
    "sim/truth": m.SimTruth,  # simulated ODrive runs only: the true state the robot cannot know
    "plant/active": m.PlantActive,  # runs with a standby plant: which plant drives (cushion switch)
    "plant/switch": m.PlantSwitch,
    "plant/handover": m.PlantHandover,
    "state/shadow": m.PlantState,  # the shadow twin's prediction (source "shadow")
    "shadow/residual": m.ShadowResidual,
}

#: Relative keys whose value a late joiner must get (served by a queryable).
LATCHED = frozenset({"control/gains", "safety/estop", "plan/goal", "control/load", "plant/active"})


def check_robot(robot: str) -> str:
    """Return `robot` if it is a valid robot id, else raise ValueError."""
    if not _ROBOT_RE.match(robot):
        raise ValueError(f"invalid robot id {robot!r}: use 1-32 of [a-z0-9_-], starting alphanumeric")
    return robot


def key_for(robot: str, rel: str) -> str:
    """Absolute key expression for a relative key such as `cmd/wheels`."""
    if not _NAME_RE.match(rel):
        raise ValueError(f"invalid relative key {rel!r}")
    return f"{PREFIX}/{check_robot(robot)}/{rel}"


def relative(robot: str, key: str) -> str:
    """Inverse of key_for: `cushion/r1/cmd/wheels` -> `cmd/wheels`."""
    head = f"{PREFIX}/{robot}/"
    if not key.startswith(head):
        raise ValueError(f"key {key!r} is not under {head!r}")
    return key[len(head):]


def type_for(rel: str) -> type[m.Message]:
    """Message type of a relative key (diag/<service> is ServiceStatus)."""
    if rel.startswith("diag/"):
        return m.ServiceStatus
    try:
        return TOPICS[rel]
    except KeyError:
        raise ValueError(f"no message type for key {rel!r}") from None


def diag_key(robot: str, service: str) -> str:
    return key_for(robot, f"diag/{service}")


def alive_key(robot: str, service: str) -> str:
    """Liveliness token key of a service (a token, not a message)."""
    return key_for(robot, f"alive/{service}")


@dataclass(frozen=True)
class Keys:
    """All absolute keys of one robot."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        check_robot(self.robot)

    def __getitem__(self, rel: str) -> str:
        return key_for(self.robot, rel)

    @property
    def all(self) -> str:
        return f"{PREFIX}/{self.robot}/**"

    @property
    def alive_all(self) -> str:
        return f"{PREFIX}/{self.robot}/alive/*"

    def alive(self, service: str) -> str:
        return alive_key(self.robot, service)

    def diag(self, service: str) -> str:
        return diag_key(self.robot, service)
