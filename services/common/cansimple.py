"""ODrive CANSimple, the subset the motor bridge and the simulated ODrive speak (stdlib `struct` only).

Pinned to ODrive firmware 0.6.10 (ODrive Pro / S1). A frame's 11-bit id is `node_id << 5 | cmd_id`
(node 0–0x3F, cmd 0–0x1F); payloads are little-endian, floats IEEE-754 f32. A `Get_*` value is asked
for with an RTR frame on the same id (DLC 0 here). Layouts (byte offsets):

| cmd | name | direction | DLC | payload |
|---|---|---|---|---|
| 0x001 | Heartbeat | ODrive → host, 100 ms | 8 | axis_error u32 @0, axis_state u8 @4, procedure_result u8 @5, |
|  |  |  |  | trajectory_done bit 0 of @6 |
| 0x002 | Estop | host → ODrive | 0 | — |
| 0x003 | Get_Error | ODrive → host (on RTR) | 8 | active_errors u32 @0, disarm_reason u32 @4 |
| 0x007 | Set_Axis_State | host → ODrive | 4 | axis_requested_state u32 @0 |
| 0x009 | Get_Encoder_Estimates | ODrive → host, every 10 ms | 8 | pos f32 @0 (rev), vel f32 @4 (rev/s) |
| 0x00B | Set_Controller_Mode | host → ODrive | 8 | control_mode u32 @0, input_mode u32 @4 |
| 0x00E | Set_Input_Torque | host → ODrive | 4 | input_torque f32 @0 (Nm) |
| 0x00F | Set_Limits | host → ODrive | 8 | vel_limit f32 @0 (rev/s), current_limit f32 @4 (A) |
| 0x018 | Clear_Errors | host → ODrive | 1 | identify u8 @0 |

Decoding is strict: an unknown cmd id, a wrong DLC, an RTR frame for a command that is not a `Get_*`, or a
non-finite float raises `FrameError` (the caller counts and rejects it). Nothing here does I/O: a frame is
an (arbitration id, data, rtr) triple, carried by python-can (or anything else) elsewhere.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

#: Command ids of the subset.
HEARTBEAT = 0x001
ESTOP = 0x002
GET_ERROR = 0x003
SET_AXIS_STATE = 0x007
GET_ENCODER_ESTIMATES = 0x009
SET_CONTROLLER_MODE = 0x00B
SET_INPUT_TORQUE = 0x00E
SET_LIMITS = 0x00F
CLEAR_ERRORS = 0x018

#: Axis states (ODrive.Axis.AxisState).
AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP_CONTROL = 8
#: Control and input modes (ODrive.Controller.ControlMode / InputMode).
CONTROL_MODE_TORQUE = 1
INPUT_MODE_PASSTHROUGH = 1

#: Axis error bits (ODrive.Error) the bridge names; any other bit is reported by its hex value.
ERRORS = {
    0x00000001: "INITIALIZING",
    0x00000002: "SYSTEM_LEVEL",
    0x00000004: "TIMING_ERROR",
    0x00000008: "MISSING_ESTIMATE",
    0x00000010: "BAD_CONFIG",
    0x00000020: "DRV_FAULT",
    0x00000040: "MISSING_INPUT",
    0x00000100: "DC_BUS_OVER_VOLTAGE",
    0x00000200: "DC_BUS_UNDER_VOLTAGE",
    0x00000400: "DC_BUS_OVER_CURRENT",
    0x00000800: "DC_BUS_OVER_REGEN_CURRENT",
    0x00001000: "CURRENT_LIMIT_VIOLATION",
    0x00002000: "MOTOR_OVER_TEMP",
    0x00004000: "INVERTER_OVER_TEMP",
    0x00008000: "VELOCITY_LIMIT_VIOLATION",
    0x00010000: "POSITION_LIMIT_VIOLATION",
    0x01000000: "WATCHDOG_TIMER_EXPIRED",
    0x02000000: "ESTOP_REQUESTED",
    0x04000000: "SPINOUT_DETECTED",
    0x08000000: "BRAKE_RESISTOR_DISARMED",
    0x10000000: "THERMISTOR_DISCONNECTED",
    0x40000000: "CALIBRATION_ERROR",
}
WATCHDOG_TIMER_EXPIRED = 0x01000000
ESTOP_REQUESTED = 0x02000000

MAX_NODE_ID = 0x3F
_U32 = struct.Struct("<I")
_U32U32 = struct.Struct("<II")
_F32 = struct.Struct("<f")
_F32F32 = struct.Struct("<ff")
_HEARTBEAT = struct.Struct("<IBBBx")


class FrameError(ValueError):
    """A frame that is not a valid frame of the subset (one sentence, for the reject counter)."""


class Frame(NamedTuple):
    """One CAN frame: 11-bit arbitration id, payload, remote-transmission request."""

    arbitration_id: int
    data: bytes = b""
    rtr: bool = False

    @property
    def node_id(self) -> int:
        return self.arbitration_id >> 5

    @property
    def cmd_id(self) -> int:
        return self.arbitration_id & 0x1F


# -- decoded messages --------------------------------------------------------------------

class Heartbeat(NamedTuple):
    node_id: int
    axis_error: int
    axis_state: int
    procedure_result: int
    trajectory_done: bool


class ErrorStatus(NamedTuple):
    node_id: int
    active_errors: int
    disarm_reason: int


class EncoderEstimates(NamedTuple):
    node_id: int
    pos_rev: float
    vel_rev_s: float


class Estop(NamedTuple):
    node_id: int


class SetAxisState(NamedTuple):
    node_id: int
    state: int


class SetControllerMode(NamedTuple):
    node_id: int
    control_mode: int
    input_mode: int


class SetInputTorque(NamedTuple):
    node_id: int
    torque_nm: float


class SetLimits(NamedTuple):
    node_id: int
    vel_limit_rev_s: float
    current_limit_a: float


class ClearErrors(NamedTuple):
    node_id: int
    identify: int


class Request(NamedTuple):
    """An RTR frame: the host asks node_id for the value of `cmd_id` (a Get_*)."""

    node_id: int
    cmd_id: int


Decoded = (Heartbeat | ErrorStatus | EncoderEstimates | Estop | SetAxisState | SetControllerMode | SetInputTorque
           | SetLimits | ClearErrors | Request)

#: The RTR-readable commands of the subset.
READABLE = frozenset({HEARTBEAT, GET_ERROR, GET_ENCODER_ESTIMATES})


def arbitration_id(node_id: int, cmd_id: int) -> int:
    """`node_id << 5 | cmd_id`, checked (node 0–0x3F, cmd 0–0x1F)."""
    if not (0 <= node_id <= MAX_NODE_ID):
        raise ValueError(f"ODrive node id must be in 0..{MAX_NODE_ID}, got {node_id}")
    if not (0 <= cmd_id <= 0x1F):
        raise ValueError(f"CANSimple cmd id must be in 0..0x1F, got {cmd_id}")
    return node_id << 5 | cmd_id


def _f32(value: float, what: str) -> bytes:
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {value}")
    return _F32.pack(value)


# -- encoders (one per frame of the subset) ------------------------------------------------

def heartbeat(node_id: int, axis_error: int, axis_state: int, procedure_result: int = 0,
              trajectory_done: bool = False) -> Frame:
    return Frame(arbitration_id(node_id, HEARTBEAT),
                 _HEARTBEAT.pack(axis_error, axis_state, procedure_result, 1 if trajectory_done else 0))


def error_status(node_id: int, active_errors: int, disarm_reason: int) -> Frame:
    return Frame(arbitration_id(node_id, GET_ERROR), _U32U32.pack(active_errors, disarm_reason))


def encoder_estimates(node_id: int, pos_rev: float, vel_rev_s: float) -> Frame:
    return Frame(arbitration_id(node_id, GET_ENCODER_ESTIMATES),
                 _f32(pos_rev, "pos") + _f32(vel_rev_s, "vel"))


def estop(node_id: int) -> Frame:
    return Frame(arbitration_id(node_id, ESTOP))


def set_axis_state(node_id: int, state: int) -> Frame:
    return Frame(arbitration_id(node_id, SET_AXIS_STATE), _U32.pack(state))


def set_controller_mode(node_id: int, control_mode: int, input_mode: int) -> Frame:
    return Frame(arbitration_id(node_id, SET_CONTROLLER_MODE), _U32U32.pack(control_mode, input_mode))


def set_input_torque(node_id: int, torque_nm: float) -> Frame:
    return Frame(arbitration_id(node_id, SET_INPUT_TORQUE), _f32(torque_nm, "input torque"))


def set_limits(node_id: int, vel_limit_rev_s: float, current_limit_a: float) -> Frame:
    return Frame(arbitration_id(node_id, SET_LIMITS),
                 _f32(vel_limit_rev_s, "vel_limit") + _f32(current_limit_a, "current_limit"))


def clear_errors(node_id: int, identify: int = 0) -> Frame:
    return Frame(arbitration_id(node_id, CLEAR_ERRORS), bytes([identify & 0xFF]))


def request(node_id: int, cmd_id: int) -> Frame:
    """The RTR frame asking node_id for a Get_* value."""
    if cmd_id not in READABLE:
        raise ValueError(f"cmd 0x{cmd_id:03X} is not readable by RTR in this subset")
    return Frame(arbitration_id(node_id, cmd_id), b"", True)


# -- strict decoder --------------------------------------------------------------------------

_DLC = {HEARTBEAT: 8, ESTOP: 0, GET_ERROR: 8, SET_AXIS_STATE: 4, GET_ENCODER_ESTIMATES: 8, SET_CONTROLLER_MODE: 8,
        SET_INPUT_TORQUE: 4, SET_LIMITS: 8, CLEAR_ERRORS: 1}
NAMES = {HEARTBEAT: "Heartbeat", ESTOP: "Estop", GET_ERROR: "Get_Error", SET_AXIS_STATE: "Set_Axis_State",
         GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates", SET_CONTROLLER_MODE: "Set_Controller_Mode",
         SET_INPUT_TORQUE: "Set_Input_Torque", SET_LIMITS: "Set_Limits", CLEAR_ERRORS: "Clear_Errors"}


def _finite(values: tuple[float, ...], name: str) -> tuple[float, ...]:
    if not all(math.isfinite(v) for v in values):
        raise FrameError(f"{name}: non-finite float {values}")
    return values


def decode(arbitration_id: int, data: bytes, rtr: bool = False) -> Decoded:
    """Decode one frame of the subset, strictly (FrameError on anything else)."""
    if not (0 <= arbitration_id <= 0x7FF):
        raise FrameError(f"id 0x{arbitration_id:X} is not an 11-bit id")
    node, cmd = arbitration_id >> 5, arbitration_id & 0x1F
    if cmd not in _DLC:
        raise FrameError(f"node {node}: unknown cmd 0x{cmd:03X}")
    name = NAMES[cmd]
    data = bytes(data)
    if rtr:
        if cmd not in READABLE:
            raise FrameError(f"node {node}: RTR for {name}, which is not a Get_*")
        if data:
            raise FrameError(f"node {node}: RTR {name} with {len(data)} data bytes")
        return Request(node, cmd)
    if len(data) != _DLC[cmd]:
        raise FrameError(f"node {node}: {name} needs DLC {_DLC[cmd]}, got {len(data)}")
    if cmd == HEARTBEAT:
        err, state, result, done = _HEARTBEAT.unpack(data)
        return Heartbeat(node, err, state, result, bool(done & 1))
    if cmd == GET_ERROR:
        return ErrorStatus(node, *_U32U32.unpack(data))
    if cmd == GET_ENCODER_ESTIMATES:
        return EncoderEstimates(node, *_finite(_F32F32.unpack(data), name))
    if cmd == ESTOP:
        return Estop(node)
    if cmd == SET_AXIS_STATE:
        return SetAxisState(node, _U32.unpack(data)[0])
    if cmd == SET_CONTROLLER_MODE:
        return SetControllerMode(node, *_U32U32.unpack(data))
    if cmd == SET_INPUT_TORQUE:
        return SetInputTorque(node, *_finite(_F32.unpack(data), name))
    if cmd == SET_LIMITS:
        return SetLimits(node, *_finite(_F32F32.unpack(data), name))
    return ClearErrors(node, data[0])


def error_names(bits: int) -> str:
    """`0x01000000 WATCHDOG_TIMER_EXPIRED` style text for an error word (0: "none")."""
    if bits == 0:
        return "none"
    names = [n for b, n in ERRORS.items() if bits & b]
    unknown = bits & ~sum(ERRORS)
    if unknown:
        names.append(f"0x{unknown:08X}")
    return f"0x{bits:08X} " + "|".join(names)
