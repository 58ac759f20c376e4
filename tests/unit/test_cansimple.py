"""The CANSimple subset (ODrive 0.6.10), byte for byte against layouts worked out by hand, and its strict decoder."""

import math
import struct

import pytest

from services.common import cansimple as cs


def test_the_arbitration_id_is_node_shifted_by_five_or_cmd():
    assert cs.arbitration_id(0, cs.HEARTBEAT) == 0x001
    assert cs.arbitration_id(1, cs.SET_INPUT_TORQUE) == 0x02E  # 1 << 5 | 0x0E
    assert cs.arbitration_id(0x3F, cs.CLEAR_ERRORS) == 0x7F8  # 63 << 5 | 0x18
    assert cs.Frame(0x02E).node_id == 1 and cs.Frame(0x02E).cmd_id == 0x0E
    with pytest.raises(ValueError):
        cs.arbitration_id(0x40, 1)


def test_host_frames_byte_for_byte():
    # Set_Input_Torque 1.5 Nm to node 2: f32 LE 1.5 = 0x3FC00000 -> 00 00 C0 3F.
    assert cs.set_input_torque(2, 1.5) == cs.Frame(0x04E, bytes([0x00, 0x00, 0xC0, 0x3F]))
    # Set_Axis_State CLOSED_LOOP_CONTROL (8) to node 0: u32 LE.
    assert cs.set_axis_state(0, 8) == cs.Frame(0x007, bytes([8, 0, 0, 0]))
    # Set_Controller_Mode torque (1), passthrough (1) to node 1.
    assert cs.set_controller_mode(1, 1, 1) == cs.Frame(0x02B, bytes([1, 0, 0, 0, 1, 0, 0, 0]))
    # Set_Limits 80 rev/s (0x42A00000), 40 A (0x42200000) to node 0.
    assert cs.set_limits(0, 80.0, 40.0) == cs.Frame(0x00F, bytes([0, 0, 0xA0, 0x42, 0, 0, 0x20, 0x42]))
    assert cs.clear_errors(1) == cs.Frame(0x038, b"\x00")
    assert cs.estop(2) == cs.Frame(0x042, b"")
    assert cs.request(0, cs.GET_ENCODER_ESTIMATES) == cs.Frame(0x009, b"", True)


def test_odrive_frames_byte_for_byte():
    # Heartbeat node 1: axis_error WATCHDOG_TIMER_EXPIRED (0x01000000), state IDLE, result 0, trajectory done.
    hb = cs.heartbeat(1, 0x01000000, 1, 0, True)
    assert hb == cs.Frame(0x021, bytes([0, 0, 0, 0x01, 1, 0, 1, 0]))
    assert cs.decode(*hb) == cs.Heartbeat(1, 0x01000000, 1, 0, True)
    # Encoder estimates node 2: pos -2.0 rev (0xC0000000), vel 0.5 rev/s (0x3F000000).
    enc = cs.encoder_estimates(2, -2.0, 0.5)
    assert enc == cs.Frame(0x049, bytes([0, 0, 0, 0xC0, 0, 0, 0, 0x3F]))
    assert cs.decode(*enc) == cs.EncoderEstimates(2, -2.0, 0.5)
    err = cs.error_status(0, 0x02000000, 0x02000000)
    assert err.data == struct.pack("<II", 0x02000000, 0x02000000)
    assert cs.decode(*err) == cs.ErrorStatus(0, 0x02000000, 0x02000000)


def test_every_encoder_round_trips():
    frames = [cs.set_input_torque(3, -0.25), cs.set_axis_state(3, 1), cs.set_controller_mode(3, 1, 1),
              cs.set_limits(3, 10.0, 5.0), cs.clear_errors(3, 1), cs.estop(3), cs.request(3, cs.HEARTBEAT)]
    decoded = [cs.decode(*f) for f in frames]
    assert decoded == [cs.SetInputTorque(3, -0.25), cs.SetAxisState(3, 1), cs.SetControllerMode(3, 1, 1),
                       cs.SetLimits(3, 10.0, 5.0), cs.ClearErrors(3, 1), cs.Estop(3), cs.Request(3, cs.HEARTBEAT)]


@pytest.mark.parametrize(("arb", "data", "rtr", "needle"), [
    (0x001, bytes(7), False, "Heartbeat needs DLC 8, got 7"),
    (0x009, bytes(4), False, "Get_Encoder_Estimates needs DLC 8"),
    (0x00E, bytes(8), False, "Set_Input_Torque needs DLC 4"),
    (0x002, b"\x00", False, "Estop needs DLC 0"),
    (0x010, bytes(8), False, "unknown cmd 0x010"),
    (0x00E, b"", True, "RTR for Set_Input_Torque"),
    (0x009, struct.pack("<ff", math.nan, 0.0), False, "non-finite"),
    (0x800, b"", False, "not an 11-bit id"),
])
def test_the_decoder_is_strict(arb, data, rtr, needle):
    with pytest.raises(cs.FrameError, match=needle):
        cs.decode(arb, data, rtr)


def test_encoders_refuse_non_finite_values():
    with pytest.raises(ValueError, match="finite"):
        cs.set_input_torque(0, math.inf)


def test_error_names():
    assert cs.error_names(0) == "none"
    assert cs.error_names(0x01000000) == "0x01000000 WATCHDOG_TIMER_EXPIRED"
    assert cs.error_names(0x02000020) == "0x02000020 DRV_FAULT|ESTOP_REQUESTED"
    assert cs.error_names(0x80000000) == "0x80000000 0x80000000"
