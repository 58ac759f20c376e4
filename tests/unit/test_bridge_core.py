"""The motor bridge's core: force <-> torque, encoder turns <-> rim motion, odometry, the axis lifecycle and its
faults (each an e-stop whose reason names the axis and the error); and the bridge core against the simulated
ODrive in-process (frames handed across directly, no bus)."""

import math

import numpy as np
import pytest

from services.bridge.core import (
    BridgeCore,
    BridgeParams,
    force_to_torque,
    odometry_step,
    rim_speed,
    rim_to_motor_rev,
    torque_to_force,
    world_velocity,
)
from services.common import cansimple as cs
from services.common.gate import STOP_MODE
from services.common.model import body_velocity_from_wheels, integrate, wheel_speeds
from services.runtime.config import DEPLOY_DIR, load_params
from twin.odrive_sim import Fault, ODriveSim, ODriveSimParams

P = BridgeParams()
MS = 1_000_000


def test_force_torque_and_rim_speed_through_r_and_g():
    p = BridgeParams(wheel_radius_m=0.05, gear_ratio=10.0, axis_signs=(1.0, -1.0, 1.0), current_limit_a=100.0)
    # tau = s f r / g: 100 N on a 5 cm wheel through 10:1 is 0.5 Nm at the motor.
    assert force_to_torque([100.0, 100.0, -20.0], p) == pytest.approx([0.5, -0.5, -0.1])
    assert torque_to_force(force_to_torque([1.0, 2.0, 3.0], p), p) == pytest.approx([1.0, 2.0, 3.0])
    # w = s vel 2 pi r / g: 10 motor rev/s is one wheel turn per second, 2 pi 5 cm of rim.
    assert rim_speed([10.0, 10.0, 0.0], p) == pytest.approx([2 * math.pi * 0.05, -2 * math.pi * 0.05, 0.0])
    assert rim_to_motor_rev(rim_speed([1.0, -2.0, 3.0], p), p) == pytest.approx([1.0, -2.0, 3.0])


def test_odometry_integrates_the_body_motion_of_the_rims():
    # A pure turn: every rim moves l * dtheta; a pure body-x move: the rims move B(0)^T [dx, 0, 0].
    l = P.l
    X = odometry_step(np.zeros(3), [l * 0.1, l * 0.1, l * 0.1], l)
    assert X == pytest.approx([0.0, 0.0, 0.1])
    X = odometry_step(np.array([1.0, 2.0, math.pi / 2]), wheel_speeds(0.0, [0.01, 0.0, 0.0], l), l)
    assert X == pytest.approx([1.0, 2.01, math.pi / 2])  # body x is world y at theta = 90 deg
    # Against the plant: integrate eq. (1) and the odometry of its rim displacements side by side.
    from services.common.model import PlantParams

    pp = PlantParams()
    Xt, Vt, Xo = np.zeros(3), np.array([0.2, -0.1, 0.3]), np.zeros(3)
    for _ in range(2000):  # 2 s at 1 kHz with a constant force
        w0 = wheel_speeds(float(Xt[2]), Vt, pp.l)
        Xt, Vt = integrate(Xt, Vt, np.array([20.0, -5.0, 3.0]), 1e-3, 1, pp)
        Xo = odometry_step(Xo, 0.5 * (w0 + wheel_speeds(float(Xt[2]), Vt, pp.l)) * 1e-3, pp.l)
    assert Xo == pytest.approx(Xt, abs=1e-4)
    assert world_velocity(float(Xt[2]), wheel_speeds(float(Xt[2]), Vt, pp.l), pp.l) == pytest.approx(Vt)
    assert body_velocity_from_wheels(wheel_speeds(0.0, Vt, pp.l), pp.l) == pytest.approx(Vt)


def test_the_parameter_file_holds_the_defaults_and_bad_values_are_refused():
    assert load_params(BridgeParams, DEPLOY_DIR / "params" / "bridge.toml") == BridgeParams()
    for bad, needle in [({"node_ids": (0, 0, 1)}, "distinct"), ({"axis_signs": (1.0, 0.5, 1.0)}, "axis_signs"),
                        ({"watchdog_timeout_s": 0.01}, "at least 4 control periods"),
                        ({"current_limit_a": 1.0}, "below the torque of f_max"),
                        ({"heartbeat_timeout_s": 0.05}, "must exceed heartbeat_period_s")]:
        with pytest.raises(ValueError, match=needle):
            BridgeParams(**bad).validate()


def test_arming_waits_until_every_axis_is_heard():
    core = BridgeCore(P, np.zeros(3))
    assert core.arm(0) == [] and core.state == "arming"
    feed(core, MS, skip=(1,))
    frames, _ = core.step(2 * MS)
    assert not any(f.cmd_id == cs.CLEAR_ERRORS for f in frames)
    frames, _ = core.step(round(P.arm_timeout_s * 1e9) + 3 * MS)
    assert core.state == "fault"
    assert core.reason == f"arming did not finish within {P.arm_timeout_s:g} s: axis 2 (node 1) silent (no " \
                          "heartbeat or encoder estimate)"


def test_arming_sends_the_frames_in_order_and_waits_for_closed_loop():
    core = BridgeCore(P, np.zeros(3))
    for n in P.node_ids:  # the axes send heartbeats (IDLE) and encoder estimates before arming
        core.on_frame(0, *cs.heartbeat(n, 0, 1)[:2])
        core.on_frame(0, *cs.encoder_estimates(n, 0.0, 0.0)[:2])
    frames = core.arm(0)
    expect = []
    for n in P.node_ids:
        expect += [cs.clear_errors(n), cs.set_input_torque(n, 0.0), cs.set_axis_state(n, 8),
                   cs.set_controller_mode(n, 1, 1), cs.set_limits(n, P.vel_limit_rev_s, P.current_limit_a)]
    assert frames == expect
    assert core.state == "arming"
    for i, n in enumerate(P.node_ids):
        core.on_frame(MS, *cs.encoder_estimates(n, 0.0, 0.0)[:2])
        core.on_frame(MS, *cs.heartbeat(n, 0, 8 if i < 2 else 1)[:2])
    out, _ = core.step(5 * MS)
    assert core.state == "arming"  # one axis not yet in closed loop
    assert out == [cs.set_input_torque(n, 0.0) for n in P.node_ids]  # zero torque, feeding the watchdogs
    core.on_frame(6 * MS, *cs.heartbeat(P.node_ids[2], 0, 8)[:2])
    core.step(10 * MS)
    assert core.state == "armed"


def test_forces_before_arming_are_refused_and_counted():
    core = BridgeCore(P, np.zeros(3))
    assert core.command(0, [10.0, 0.0, 0.0]) is False
    feed(core, 0)
    core.arm(0)
    assert core.command(0, [10.0, 0.0, 0.0]) is False
    assert core.counters["refused_forces"] == 2
    frames, rep = core.step(MS)
    assert all(f == cs.set_input_torque(f.node_id, 0.0) for f in frames) and not rep.u_applied.any()


def _armed(t_ns: int = 0) -> BridgeCore:
    core = BridgeCore(P, np.zeros(3))
    feed(core, t_ns)
    core.arm(t_ns)
    feed(core, t_ns)
    core.step(t_ns)
    assert core.state == "armed"
    return core


def feed(core: BridgeCore, t_ns: int, vel=(0.0, 0.0, 0.0), error: int = 0, skip=()) -> None:
    for i, n in enumerate(P.node_ids):
        if i not in skip:
            core.on_frame(t_ns, *cs.heartbeat(n, error if i == 1 else 0, 8)[:2])
            core.on_frame(t_ns, *cs.encoder_estimates(n, vel[i] * t_ns / 1e9, vel[i])[:2])  # constant speed


def test_armed_forces_become_one_torque_frame_per_axis():
    core = _armed()
    assert core.command(MS, [100.0, -50.0, 0.0])
    frames, rep = core.step(2 * MS)
    tau = force_to_torque([100.0, -50.0, 0.0], P)
    assert frames == [cs.set_input_torque(n, float(t)) for n, t in zip(P.node_ids, tau, strict=True)]
    assert rep.u_applied == pytest.approx([100.0, -50.0, 0.0])


@pytest.mark.parametrize(("inject", "needle"), [
    (lambda c, t: feed(c, t, error=cs.WATCHDOG_TIMER_EXPIRED),
     "axis 2 (node 1): error 0x01000000 WATCHDOG_TIMER_EXPIRED"),
    (lambda c, t: feed(c, t - 400 * MS, skip=(0,)) or feed(c, t, skip=(2,)), "axis 3 (node 2): heartbeat missing"),
    (lambda c, t: c.on_frame(t, *cs.heartbeat(0, 0, 1)[:2]),
     "axis 1 (node 0): left CLOSED_LOOP_CONTROL (axis state 1)"),
    (lambda c, t: c.on_frame(t, 0x009, bytes(3)), "axis 1 (node 0): malformed frame (node 0: Get_Encoder_Estimates "
                                                  "needs DLC 8, got 3)"),
    (lambda c, t: c.on_frame(t, 0x040, bytes(8), error_frame=True), "CAN bus-off (error frame)"),
    (lambda c, t: c.bus_error(t, "send failed: No buffer space"), "CAN bus-off: send failed: No buffer space"),
])
def test_each_fault_is_an_estop_naming_the_axis_and_the_error(inject, needle):
    core = _armed()
    t = 500 * MS
    feed(core, t)
    core.step(t)
    assert core.state == "armed"
    t += 5 * MS
    inject(core, t)
    frames, rep = core.step(t)
    assert core.state == "fault" and core.reason.startswith(needle), core.reason
    assert core.pending_estop == core.reason and core.estop_since_ns == t and rep.estop
    assert core.counters["faults"] >= 1
    # Every motor lets go at once: Estop to a faulted axis, IDLE to the others, and no torque any more.
    faulted = {a.node_id for a in core.axes if a.faulted}
    assert {f.node_id for f in frames if f.cmd_id == cs.ESTOP} == faulted
    assert {f.node_id for f in frames if f == cs.set_axis_state(f.node_id, 1)} == set(P.node_ids) - faulted
    assert core.disarmed and not rep.u_applied.any()
    assert not any(f.cmd_id == cs.SET_INPUT_TORQUE for f in core.step(t + 5 * MS)[0])


def test_an_encoder_that_goes_quiet_is_a_fault():
    core = _armed()
    for k in range(1, 12):  # encoder estimates for axes 1 and 2 only, heartbeats for all
        t = k * 10 * MS
        for i, n in enumerate(P.node_ids):
            core.on_frame(t, *cs.heartbeat(n, 0, 8)[:2])
            if i != 2:
                core.on_frame(t, *cs.encoder_estimates(n, 0.0, 0.0)[:2])
        core.step(t)
    assert core.state == "fault" and core.reason.startswith("axis 3 (node 2): encoder estimates missing")


def test_foreign_frames_are_counted_not_judged():
    core = _armed()
    core.on_frame(MS, *cs.heartbeat(9, 0xFFFF, 1)[:2])  # another ODrive on the bus
    core.on_frame(MS, *cs.set_input_torque(0, 1.0)[:2])  # another host's command (not ours to judge)
    core.on_frame(MS, 0x7FF, bytes(2))  # garbage from a node that is not ours
    assert core.counters["foreign_frames"] == 2 and core.counters["rejected_frames"] == 1
    assert core.state == "armed"


def test_under_estop_only_braking_torques_then_idle():
    core = _armed()
    vel = (10.0, -10.0, 0.0)  # wheel 1 rolls forward, wheel 2 backward, wheel 3 at rest
    feed(core, MS, vel)
    assert core.set_estop(MS, True, "monitor") and core.state == "estop"
    core.command(2 * MS, [-50.0, -50.0, 30.0], STOP_MODE)  # wheel 1 brakes; wheels 2 and 3 would feed energy
    frames, rep = core.step(3 * MS)
    w = rim_speed(vel, P)
    assert rep.u_applied[0] == pytest.approx(-50.0)
    assert rep.u_applied[1] == pytest.approx(-P.brake_c * w[1]) and rep.u_applied[2] == 0.0
    t = 3 * MS + round(P.estop_stop_s * 1e9) + 5 * MS
    feed(core, t, vel)
    frames, rep = core.step(t)
    assert frames == [cs.set_axis_state(n, cs.AXIS_STATE_IDLE) for n in P.node_ids] and core.disarmed
    assert not rep.u_applied.any()
    assert core.set_estop(t, False, "nobody") is False  # a reset only from the gate's reset sources
    assert core.set_estop(t, False, "user") is False  # nor without an authenticator (the node verifies it)
    assert core.set_estop(t, False, "user", authentic=True) and core.estop_since_ns is None


def test_arming_that_does_not_finish_is_a_fault_and_disarms():
    core = BridgeCore(P, np.zeros(3))
    feed(core, 0)
    core.arm(0)
    for n in P.node_ids:
        core.on_frame(MS, *cs.heartbeat(n, 0x20 if n == 1 else 0, 8 if n != 1 else 1)[:2])
    frames, _ = core.step(round(P.arm_timeout_s * 1e9) + MS)
    assert core.state == "fault" and core.disarmed
    assert "axis 2 (node 1) in axis state 1, error 0x00000020 DRV_FAULT" in core.reason
    assert cs.set_axis_state(0, cs.AXIS_STATE_IDLE) in frames


# -- against the simulated ODrive, in-process --------------------------------------------------------------

def couple(faults=(), seconds=2.0, u=(10.0, -5.0, 3.0), X0=(0.0, 0.0, 0.0), V0=(0.0, 0.0, 0.0)):
    core = BridgeCore(P, np.array(X0))
    sim = ODriveSim(ODriveSimParams(), np.array(X0), np.array(V0), tuple(Fault.parse(f) for f in faults))
    t = 0

    def deliver(frames):
        for f in frames:
            for r in sim.on_frame(*f):
                core.on_frame(t, *r)

    deliver(core.arm(t))  # nothing yet: arming waits until every axis is heard
    while t < seconds * 1e9:
        for _ in range(P.dt_ns // MS):  # the frames arrive the millisecond they are sent
            t += MS
            frames, errors = sim.advance(t)
            for f in frames:
                core.on_frame(t, *f)
            for f in errors:
                core.on_frame(t, f.arbitration_id, f.data, error_frame=True)
        if core.state == "armed":
            core.command(t, u)
        deliver(core.step(t)[0])
    return core, sim


def test_the_odometry_follows_the_simulated_robot():
    core, sim = couple(seconds=3.0, u=(10.0, -5.0, -4.0), V0=(0.3, 0.1, 0.0))
    assert core.state == "armed" and core.counters["faults"] == 0
    # 0.5 mm after 3 s and ~1.5 m: the estimates are f32 and 10 ms apart (carried forward at their speed).
    assert core.X == pytest.approx(sim.X, abs=5e-4)
    assert core.Xdot() == pytest.approx(sim.Xdot, abs=1e-3)


@pytest.mark.parametrize(("fault", "needle", "sim_states"), [
    ("axis-error:2:1", "axis 2 (node 1): error 0x00000020 DRV_FAULT", None),
    ("encoder-loss:1:1", "axis 1 (node 0): encoder estimates missing", None),
    ("frozen:3:1", "axis 3 (node 2): ", None),
    ("bus-off:1", "CAN bus-off (error frame)", [1, 1, 1]),  # the silent bus starves every watchdog
    ("heartbeat-loss:2:1", "axis 2 (node 1): heartbeat missing (for 0.3", None),
    ("encoder-stuck:1:1", "axis 1 (node 0): encoder estimates frozen (unchanged for 0.1", None),
])
def test_each_simulated_fault_ends_in_an_estop(fault, needle, sim_states):
    core, sim = couple([fault], seconds=1.5)
    assert core.state == "fault" and core.reason.startswith(needle), core.reason
    faulted = [a for a in sim.axes if a.state == cs.AXIS_STATE_IDLE]
    assert faulted, "the faulted axis is disarmed"
    if sim_states is not None:
        assert [a.state for a in sim.axes] == sim_states


def test_dropped_frames_at_five_percent_do_not_stop_the_robot():
    core, sim = couple(["drop:0.05"], seconds=2.0)
    assert sim.counters["dropped_frames"] > 0
    assert core.state == "armed" and core.counters["faults"] == 0


def test_frozen_encoder_estimates_are_a_fault_only_when_they_claim_a_turning_wheel():
    core = _armed()
    t = 0
    for k in range(1, 40):  # axis 1 reports 2 rev/s, but the same position, every 10 ms: frozen
        t = k * 10 * MS
        for i, n in enumerate(P.node_ids):
            core.on_frame(t, *cs.heartbeat(n, 0, 8)[:2])
            pos, vel = ((1.0, 2.0) if i == 0 else (0.0, 0.0))  # axes 2 and 3 at rest, unchanged: not judged
            core.on_frame(t, *cs.encoder_estimates(n, pos, vel)[:2])
        core.step(t)
        if core.state == "fault":
            break
    assert core.reason.startswith("axis 1 (node 0): encoder estimates frozen (unchanged for 0.1"), core.reason
    assert 0.1 < t / 1e9 <= 0.1 + 0.02  # within two estimate periods of the bound


def test_frames_that_are_not_an_axis_own_are_counted_not_judged():
    core = _armed()
    before = dict(core.counters)
    garbage = [
        (0x017, bytes(8), False, False),  # node 0, cmd 0x17 (Get_Bus_Voltage_Current): outside the subset
        (0x02E, bytes(3), False, False),  # node 1, Set_Input_Torque with DLC 3 (another host's, malformed)
        (0x047, bytes(2), True, False),  # node 2, RTR for Set_Axis_State (not a Get_*)
        (0x009, cs.encoder_estimates(0, 1e4, 1e3).data, False, True),  # a 29-bit id whose low bits are axis 1's
        (0x7E9, bytes(5), False, False),  # node 63: not ours, malformed
    ]
    for arb, data, rtr, ext in garbage:
        core.on_frame(MS, arb, data, rtr, extended=ext)
    frames, _ = core.step(2 * MS)
    assert core.state == "armed" and core.counters["faults"] == 0
    assert core.counters["rejected_frames"] - before["rejected_frames"] == 4
    assert core.counters["foreign_frames"] - before["foreign_frames"] == 1
    assert core.axes[0].pos_rev == 0.0  # the extended frame did not move the odometry
    core.on_frame(3 * MS, 0x029, bytes(7))  # axis 2's own Get_Encoder_Estimates id, malformed: its fault
    core.step(4 * MS)
    assert core.state == "fault" and core.reason.startswith("axis 2 (node 1): malformed frame (node 1: "
                                                            "Get_Encoder_Estimates needs DLC 8, got 7)")


def test_a_lost_monitor_is_a_controlled_stop_then_idle():
    core = _armed()
    vel = (10.0, -10.0, 0.0)
    feed(core, MS, vel)
    core.command(MS, [5.0, 5.0, 0.0])
    core.monitor_lost(2 * MS, "no safety/status for 0.301 s (bound 0.3 s)")
    assert core.state == "estop" and core.pending_estop == "monitor lost: no safety/status for 0.301 s (bound 0.3 s)"
    assert core.counters["monitor_losses"] == 1 and core.estop_since_ns == 2 * MS
    frames, rep = core.step(3 * MS)
    assert rep.estop and not rep.u_applied.any()  # the tracking command is not obeyed any more
    core.command(4 * MS, [-5.0, 5.0, 0.0], STOP_MODE)  # the controller's controlled stop: both wheels brake
    frames, rep = core.step(5 * MS)
    assert rep.u_applied == pytest.approx([-5.0, 5.0, 0.0]) and not core.disarmed
    core.monitor_lost(6 * MS, "again")
    assert core.reason.startswith("monitor lost: no safety/status") and core.estop_since_ns == 2 * MS  # latched
    t = 2 * MS + round(P.estop_stop_s * 1e9) + 5 * MS
    feed(core, t, vel)
    frames, _ = core.step(t)
    assert frames == [cs.set_axis_state(n, cs.AXIS_STATE_IDLE) for n in P.node_ids] and core.disarmed
