"""The simulated ODrive: its CANSimple replies, cyclic frames, limits, the watchdog, coasting to rest, faults."""

import numpy as np
import pytest

from services.common import cansimple as cs
from twin.odrive_sim import Fault, ODriveSim, ODriveSimParams

MS = 1_000_000


def armed_sim(**kw) -> ODriveSim:
    sim = ODriveSim(ODriveSimParams(**kw), np.zeros(3), np.zeros(3))
    for a in sim.axes:
        sim.on_frame(*cs.set_controller_mode(a.node_id, 1, 1))
        sim.on_frame(*cs.set_limits(a.node_id, 80.0, 40.0))
        sim.on_frame(*cs.set_axis_state(a.node_id, 8))
    return sim


def test_cyclic_frames_and_rtr_replies():
    sim = ODriveSim(ODriveSimParams(), np.zeros(3), np.zeros(3))
    frames, _ = sim.advance(95 * MS)  # the first step (1 ms) sends both, then their periods
    kinds = [cs.decode(*f) for f in frames]
    assert sum(isinstance(k, cs.EncoderEstimates) for k in kinds) == 3 * 10  # every 10 ms, 3 axes
    assert sum(isinstance(k, cs.Heartbeat) for k in kinds) == 3  # every 100 ms
    frames, _ = sim.advance(101 * MS)
    assert sum(isinstance(cs.decode(*f), cs.Heartbeat) for f in frames) == 3
    assert sim.on_frame(*cs.request(1, cs.HEARTBEAT)) == [cs.heartbeat(1, 0, 1)]
    assert sim.on_frame(*cs.request(1, cs.GET_ERROR)) == [cs.error_status(1, 0, 0)]


def test_torque_drives_the_plant_and_the_encoders_report_it():
    sim = armed_sim()
    for a in sim.axes:
        sim.on_frame(*cs.set_input_torque(a.node_id, 0.5))
    for k in range(1, 21):
        for a in sim.axes:
            sim.on_frame(*cs.set_input_torque(a.node_id, 0.5))  # keep the watchdogs fed
        sim.advance(k * 10 * MS)
    # Equal torques on the three wheels: a pure rotation, theta_dot = 3 l f / I.
    assert sim.Xdot[2] > 0 and abs(sim.Xdot[0]) < 1e-9 and abs(sim.Xdot[1]) < 1e-9
    assert all(a.vel_rev_s > 0 for a in sim.axes)


def test_the_current_limit_clips_the_torque():
    sim = armed_sim()
    sim.on_frame(*cs.set_limits(0, 80.0, 10.0))
    sim.on_frame(*cs.set_input_torque(0, 100.0))
    assert sim.motor_torques()[0] == pytest.approx(10.0 * 0.083)


def test_the_watchdog_disarms_an_axis_left_unfed_and_the_robot_coasts_to_rest():
    sim = armed_sim()
    sim.Xdot = np.array([0.4, 0.0, 0.2])
    t = 0
    while t < 300 * MS:
        t += MS
        if t < 50 * MS:
            for a in sim.axes:
                sim.on_frame(*cs.set_input_torque(a.node_id, 0.0))
        sim.advance(t)
    for a in sim.axes:
        assert a.state == cs.AXIS_STATE_IDLE and a.error & cs.WATCHDOG_TIMER_EXPIRED
        assert a.watchdog_trip_ns - a.fed_ns == pytest.approx(100 * MS, abs=2 * MS)
    # An axis with an error refuses to arm until its errors are cleared.
    sim.on_frame(*cs.set_axis_state(0, 8))
    assert sim.axes[0].state == cs.AXIS_STATE_IDLE
    sim.advance(10_000 * MS)  # unpowered wheels drag: at rest within seconds
    assert np.abs(sim.Xdot).max() < 0.01
    sim.on_frame(*cs.clear_errors(0))
    sim.on_frame(*cs.set_axis_state(0, 8))
    assert sim.axes[0].state == 8


def test_faults_parse_and_bad_ones_are_refused():
    assert Fault.parse("axis-error:2:1.5") == Fault("axis-error", 2, 1.5)
    assert Fault.parse("bus-off:3") == Fault("bus-off", 1, 3.0)
    assert Fault.parse("drop:0.1") == Fault("drop", 1, 0.0, 0.1)
    for bad in ("axis-error:4:1", "frozen:1", "drop:2", "smoke:1:1"):
        with pytest.raises(ValueError, match="--fault"):
            Fault.parse(bad)


def test_estop_frame_disarms_with_estop_requested():
    sim = armed_sim()
    sim.on_frame(*cs.estop(2))
    assert sim.axes[2].state == cs.AXIS_STATE_IDLE and sim.axes[2].error == cs.ESTOP_REQUESTED


def _drive(sim: ODriveSim, torques, until_ms: int, start_ms: int = 0) -> None:
    for t in range(start_ms + 1, until_ms + 1):
        for a, tau in zip(sim.axes, torques, strict=True):
            sim.on_frame(*cs.set_input_torque(a.node_id, tau))  # feeds the watchdogs too
        sim.advance(t * MS)


def test_a_stalled_wheel_is_blocked_or_jammed_and_the_firmware_notices_nothing():
    assert Fault.parse("stall:2:1.5") == Fault("stall", 2, 1.5)
    assert Fault.parse("stall:3:0:40") == Fault("stall", 3, 0.0, 0.0, 40.0)
    with pytest.raises(ValueError, match="N > 0"):
        Fault.parse("stall:1:0:-5")
    push = (0.0, -0.4, 0.4)  # wheels 2 and 3 drive the robot along its body x axis
    free = armed_sim()
    _drive(free, push, 200)
    blocked = armed_sim()
    blocked.faults = (Fault("stall", 2, 0.0),)
    _drive(blocked, push, 200)
    w = blocked.rim_speeds()
    assert abs(w[1]) < 1e-9 and blocked.axes[1].vel_rev_s == pytest.approx(0.0, abs=1e-9)  # its encoder sees it still
    assert np.abs(free.rim_speeds()).max() > 0.1 and all(a.state == cs.AXIS_STATE_CLOSED_LOOP_CONTROL
                                                         for a in blocked.axes)
    jammed = armed_sim()
    jammed.faults = (Fault("stall", 2, 0.0, 0.0, 20.0),)
    _drive(jammed, push, 200)  # the drive (100 N per wheel) beats a 20 N jam: the wheel turns, slower than free
    assert 0 < abs(jammed.rim_speeds()[1]) < abs(free.rim_speeds()[1])
