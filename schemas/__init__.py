"""Message types, key expressions and strict codecs of the cushion robot bus."""

from .codec import SchemaError, decode, encode, validate
from .keys import DEFAULT_ROBOT, LATCHED, TOPICS, Keys, key_for, relative, type_for
from .messages import (
    MESSAGE_TYPES,
    CameraFrame,
    EStop,
    Gains,
    Goal,
    Load,
    Message,
    PlantActive,
    PlantHandover,
    PlantState,
    PlantSwitch,
    Pose2D,
    PoseLost,
    Ranges,
    Reference,
    SafetyStatus,
    ServiceStatus,
    ShadowResidual,
    SimTruth,
    StateEstimate,
    Verdict,
    WheelForces,
)

__all__ = [
    "CameraFrame", "DEFAULT_ROBOT", "EStop", "Gains", "Goal", "Keys", "LATCHED", "Load",
    "MESSAGE_TYPES", "Message", "PlantActive", "PlantHandover", "PlantState", "PlantSwitch",
    "Pose2D", "PoseLost", "Ranges", "Reference", "SafetyStatus",
    "SchemaError", "ServiceStatus", "ShadowResidual", "SimTruth", "StateEstimate", "TOPICS", "Verdict", "WheelForces",
    "decode", "encode",
    "key_for",
    "relative", "type_for", "validate",
]
