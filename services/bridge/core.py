"""The motor bridge's pure core: three ODrive axes over CANSimple behind the plant's safety gate.

No I/O and no python-can: the node hands in decoded-or-not frames (`on_frame`) and the run clock, and
sends the frames the core returns. The core holds

- the conversions: wheel force f (N) ↔ motor torque τ (Nm), τ = s·f·r/g, and encoder turns ↔ rim motion,
  w = s·vel·2πr/g (m/s), with r the wheel radius (m), g the gear ratio (motor turns per wheel turn) and
  s = ±1 the axis's mounting sign;
- the odometry: body motion from the three rim displacements (`services.common.model`: B(0)⁻ᵀ), rotated by
  the heading and integrated into the pose X (m, m, rad); Ẋ from the rim speeds w;
- the lifecycle of the robot and of each axis: *unarmed* → *arming* (Clear_Errors, Set_Input_Torque 0,
  Set_Axis_State CLOSED_LOOP_CONTROL, Set_Controller_Mode torque/passthrough, Set_Limits; then wait until every
  heartbeat shows CLOSED_LOOP_CONTROL without error) → *armed* → *estop* (the bus e-stop, or a lost safety
  monitor: `monitor_lost`) or *fault* (the bridge's own e-stop: an axis error, an axis leaving closed loop, a
  heartbeat missing for more than `heartbeat_timeout_s`, encoder estimates missing for `encoder_timeout_s`,
  encoder estimates frozen: bit-identical for `encoder_stuck_s` while they report the wheel turning at
  ≥ `stuck_min_vel_rev_s`, which no turning encoder does; bus-off, a malformed frame of a kind the axis sends
  (Heartbeat, Get_Error, Get_Encoder_Estimates), arming that does not finish within `arm_timeout_s`). Forces
  commanded while not armed are refused and counted;
- frames that are not the axes' own are counted, never judged: other nodes' frames, other hosts' commands and
  requests, command ids outside the subset (an ODrive's other cyclic messages, replies to another host's
  request), malformed frames of those (`rejected_frames`), extended-id frames (`foreign_frames`);
- the plant gate (`services.common.gate.PlantGate`, the same as the twin's), asked every period with the
  encoder rim speeds as its w: stale command → zero torque, then the hold brake; under the bus e-stop only
  braking torques for `estop_stop_s`, then every axis is sent IDLE. A fault is the bridge's own e-stop, and it
  lets the motors go at once: the faulted axis is sent Estop, the others IDLE (see `step`: with one drive
  lost, braking with the other two turned the robot past a in the simulated axis-error run).

Arming sends Set_Input_Torque 0 before CLOSED_LOOP_CONTROL so that an input torque left over from before
(the firmware does not promise to clear it on IDLE) cannot drive the wheel at the moment the axis arms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common import cansimple as cs
from services.common.gate import Command, GateParams, GateReport, PlantGate
from services.common.model import DEFAULT_F_MAX, B_inv, PlantParams

AXES = 3
#: The frames an axis itself sends (not as an RTR): a malformed one on an axis's id is that axis's fault.
AXIS_SENDS = frozenset({cs.HEARTBEAT, cs.GET_ERROR, cs.GET_ENCODER_ESTIMATES})


@dataclass(frozen=True)
class BridgeParams:
    """The bridge's parameters (deploy/params/bridge.toml). Units in the names: m, s, A, Nm, rev.

    node_ids: the ODrive CAN node id of wheel 1, 2, 3 (wheel i at θ + 2π(i−1)/3, as in B(θ)); axis_signs:
    +1 when a positive motor torque pushes the wheel along its column of B(θ), −1 if it is mounted the other
    way; wheel_radius_m: r; gear_ratio: g, motor turns per wheel turn; torque_constant_nm_a: the motor's kt
    (Nm/A), used to check the current limit covers f_max; current_limit_a, vel_limit_rev_s: sent with
    Set_Limits (motor side); watchdog_timeout_s: the axis watchdog the ODrives are configured with (it must
    outlast several control periods: a dead bridge disarms the motors after it); heartbeat_period_s: the
    ODrives' heartbeat period; heartbeat_timeout_s: no heartbeat for this long is a fault (default 3
    periods); encoder_timeout_s: no encoder estimate for this long is a fault (default 5 of their 10 ms
    periods); encoder_stuck_s, stuck_min_vel_rev_s: estimates that stay bit-identical this long while they report
    at least this motor speed (rev/s) are frozen, a fault (0.1 s at 0.5 rev/s is 0.05 rev the position did not
    move, over 6 f32 steps even at 10⁵ rev); arm_timeout_s: bound on arming; control_hz: the state/torque rate
    (Hz, wall clock); l: the centre-to-wheel distance (m) of the odometry. The gate's parameters (f_max,
    cmd_timeout_s, estop_stop_s, hold_after_s, brake_c) are the twin's (`services.common.gate.GateParams`).
    """

    node_ids: tuple[int, int, int] = (0, 1, 2)
    axis_signs: tuple[float, float, float] = (1.0, 1.0, 1.0)
    wheel_radius_m: float = 0.0635
    gear_ratio: float = 16.0
    torque_constant_nm_a: float = 0.083
    current_limit_a: float = 40.0
    vel_limit_rev_s: float = 80.0
    watchdog_timeout_s: float = 0.1
    heartbeat_period_s: float = 0.1
    heartbeat_timeout_s: float = 0.3
    encoder_timeout_s: float = 0.05
    encoder_stuck_s: float = 0.1
    stuck_min_vel_rev_s: float = 0.5
    arm_timeout_s: float = 2.0
    control_hz: float = 200.0
    l: float = PlantParams.l
    f_max: float = DEFAULT_F_MAX
    cmd_timeout_s: float = 0.05
    estop_stop_s: float = 3.0
    hold_after_s: float = 0.5
    brake_c: float = 60.0

    def validate(self) -> BridgeParams:
        """Raise ValueError (one sentence) for values the bridge cannot work with; return self."""
        ids = self.node_ids
        if len(set(ids)) != AXES or not all(isinstance(n, int) and 0 <= n <= cs.MAX_NODE_ID for n in ids):
            raise ValueError(f"node_ids must be three distinct ids in 0..{cs.MAX_NODE_ID}, got {ids}")
        if any(s not in (1.0, -1.0) for s in self.axis_signs):
            raise ValueError(f"axis_signs must each be 1 or -1, got {self.axis_signs}")
        for name in ("wheel_radius_m", "gear_ratio", "torque_constant_nm_a", "current_limit_a", "vel_limit_rev_s",
                     "watchdog_timeout_s", "heartbeat_period_s", "heartbeat_timeout_s", "encoder_timeout_s",
                     "encoder_stuck_s", "stuck_min_vel_rev_s", "arm_timeout_s", "control_hz", "l"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        period = 1.0 / self.control_hz
        if self.watchdog_timeout_s < 4 * period:
            raise ValueError(f"watchdog_timeout_s ({self.watchdog_timeout_s} s) must be at least 4 control periods "
                             f"({4 * period:g} s): the bridge feeds it once a period")
        if self.heartbeat_timeout_s <= self.heartbeat_period_s:
            raise ValueError(f"heartbeat_timeout_s ({self.heartbeat_timeout_s} s) must exceed heartbeat_period_s "
                             f"({self.heartbeat_period_s} s)")
        tau_max = self.f_max * self.wheel_radius_m / self.gear_ratio
        if math.isfinite(tau_max) and self.current_limit_a * self.torque_constant_nm_a < tau_max:
            raise ValueError(f"current_limit_a x torque_constant_nm_a = "
                             f"{self.current_limit_a * self.torque_constant_nm_a:.3g} Nm is below the torque of "
                             f"f_max ({tau_max:.3g} Nm): lower f_max or raise the current limit")
        self.gate().validate()
        return self

    def gate(self) -> GateParams:
        return GateParams(f_max=self.f_max, cmd_timeout_s=self.cmd_timeout_s, estop_stop_s=self.estop_stop_s,
                          hold_after_s=self.hold_after_s, brake_c=self.brake_c)

    @property
    def dt_ns(self) -> int:
        return round(1e9 / self.control_hz)


# -- conversions (per axis i, vectorised over the three) -------------------------------------

def force_to_torque(f, p: BridgeParams) -> np.ndarray:
    """Motor torques τ (Nm) for wheel forces f (N): τ = s·f·r/g."""
    return np.asarray(p.axis_signs) * np.asarray(f, dtype=float) * p.wheel_radius_m / p.gear_ratio


def torque_to_force(tau, p: BridgeParams) -> np.ndarray:
    """Wheel forces f (N) for motor torques τ (Nm): f = s·τ·g/r."""
    return np.asarray(p.axis_signs) * np.asarray(tau, dtype=float) * p.gear_ratio / p.wheel_radius_m


def rim_speed(vel_rev_s, p: BridgeParams) -> np.ndarray:
    """Rim speeds w (m/s) from motor speeds (rev/s): w = s·vel·2πr/g."""
    return np.asarray(p.axis_signs) * np.asarray(vel_rev_s, dtype=float) * (2 * math.pi * p.wheel_radius_m
                                                                              / p.gear_ratio)


def rim_to_motor_rev(d, p: BridgeParams) -> np.ndarray:
    """Motor turns (rev) for rim displacements d (m), or rev/s for rim speeds (m/s): the inverse of rim_speed."""
    return np.asarray(p.axis_signs) * np.asarray(d, dtype=float) * p.gear_ratio / (2 * math.pi * p.wheel_radius_m)


def odometry_step(X, d_rim, l: float) -> np.ndarray:
    """The pose X (m, m, rad) after the wheels' rims moved by d_rim (m) over one period.

    The body-frame displacement is B(0)⁻ᵀ d_rim (as `body_velocity_from_wheels`), rotated by the heading at
    the middle of the step (exact for a constant-curvature arc to second order)."""
    dxb, dyb, dth = B_inv(0.0, l).T @ np.asarray(d_rim, dtype=float)
    th = float(X[2]) + 0.5 * dth
    c, s = math.cos(th), math.sin(th)
    return np.array([X[0] + c * dxb - s * dyb, X[1] + s * dxb + c * dyb, X[2] + dth])


def world_velocity(theta: float, w, l: float) -> np.ndarray:
    """Ẋ (m/s, m/s, rad/s) from rim speeds w (m/s) at heading θ (rad)."""
    vxb, vyb, om = B_inv(0.0, l).T @ np.asarray(w, dtype=float)
    c, s = math.cos(theta), math.sin(theta)
    return np.array([c * vxb - s * vyb, s * vxb + c * vyb, om])


# -- the lifecycle ---------------------------------------------------------------------------

@dataclass
class Axis:
    """What the bridge knows of one ODrive axis (wheel `index`, CAN node `node_id`)."""

    index: int
    node_id: int
    axis_state: int | None = None  # from the newest heartbeat
    axis_error: int = 0
    heartbeat_ns: int | None = None  # when the newest heartbeat arrived (run clock)
    encoder_ns: int | None = None
    changed_ns: int | None = None  # when its encoder estimate last changed (run clock)
    pos_rev: float | None = None
    vel_rev_s: float = 0.0
    faulted: bool = False  # sent Estop: no torque goes to it any more

    @property
    def name(self) -> str:
        return f"axis {self.index + 1} (node {self.node_id})"


@dataclass
class BridgeCore:
    """The robot's state machine, odometry and gate (see the module docstring). Times: ns, run clock.

    state: unarmed | arming | armed | estop | fault; reason: why it is in estop or fault; disarmed: the axes
    have been sent IDLE (e-stop window over, or the run ended).
    """

    params: BridgeParams
    X: np.ndarray
    state: str = "unarmed"
    reason: str = ""
    disarmed: bool = False
    cmd: Command | None = None
    estop_since_ns: int | None = None
    zero_since_ns: int | None = None
    arm_since_ns: int | None = None
    counters: dict[str, int] = field(default_factory=dict)
    pending_estop: str | None = None  # a fault's reason, for the node to publish on safety/estop once
    standby: bool = False  # the standby plant of a two-plant run: no command accepted, no torque sent
    axes: list[Axis] = field(init=False)
    gate: PlantGate = field(init=False)
    _odo_pos: np.ndarray | None = field(init=False, default=None)
    _arm_sent: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        p = self.params.validate()
        self.X = np.asarray(self.X, dtype=float).copy()
        self.axes = [Axis(i, n) for i, n in enumerate(p.node_ids)]
        self._by_node = {a.node_id: a for a in self.axes}
        self.gate = PlantGate(p.gate())
        for k in ("refused_forces", "rejected_frames", "foreign_frames", "error_frames", "faults", "heartbeats",
                  "encoder_frames", "saturated_steps", "stale_steps", "hold_steps", "monitor_losses"):
            self.counters.setdefault(k, 0)

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    # -- measurements --------------------------------------------------------------------
    def rim_speeds(self) -> np.ndarray:
        """The encoder rim speeds w (m/s) of the three wheels, the gate's w."""
        return rim_speed([a.vel_rev_s for a in self.axes], self.params)

    def Xdot(self) -> np.ndarray:
        return world_velocity(float(self.X[2]), self.rim_speeds(), self.params.l)

    # -- frames in -------------------------------------------------------------------------
    def on_frame(self, t_ns: int, arbitration_id: int, data: bytes, rtr: bool = False,
                 error_frame: bool = False, extended: bool = False) -> None:
        """One frame from the bus. A malformed frame of a kind our axes send, on an axis's id, is a fault; every
        other frame that is not an axis's own is counted, not judged (see the module docstring)."""
        if error_frame:
            self._count("error_frames")
            if arbitration_id & 0x40:  # CAN_ERR_BUSOFF (linux/can/error.h)
                self.fault(t_ns, "CAN bus-off (error frame)")
            return
        if extended:  # the axes speak 11-bit ids: a 29-bit id is another device's, whatever its low bits say
            self._count("foreign_frames")
            return
        node = arbitration_id >> 5
        axis = self._by_node.get(node)
        try:
            msg = cs.decode(arbitration_id, data, rtr)
        except cs.FrameError as exc:
            self._count("rejected_frames")
            if axis is not None and not rtr and (arbitration_id & 0x1F) in AXIS_SENDS:
                self.fault(t_ns, f"{axis.name}: malformed frame ({exc})")
            return
        if axis is None or not isinstance(msg, cs.Heartbeat | cs.EncoderEstimates | cs.ErrorStatus):
            self._count("foreign_frames")  # another device, or another host's request: not ours to judge
            return
        if isinstance(msg, cs.Heartbeat):
            self._count("heartbeats")
            axis.heartbeat_ns, axis.axis_state, axis.axis_error = t_ns, msg.axis_state, msg.axis_error
        elif isinstance(msg, cs.EncoderEstimates):
            self._count("encoder_frames")
            if axis.changed_ns is None or (msg.pos_rev, msg.vel_rev_s) != (axis.pos_rev, axis.vel_rev_s):
                axis.changed_ns = t_ns
            axis.encoder_ns, axis.pos_rev, axis.vel_rev_s = t_ns, msg.pos_rev, msg.vel_rev_s
        else:
            axis.axis_error = msg.active_errors or axis.axis_error

    def bus_error(self, t_ns: int, what: str) -> None:
        """The CAN interface failed (a send refused, the bus off): a fault."""
        self.fault(t_ns, f"CAN bus-off: {what}")

    # -- commands in ------------------------------------------------------------------------
    def command(self, stamp_ns: int, u, mode: str = "track") -> bool:
        """Hold a wheel-force command (N); refused (False, counted) unless the robot is armed or in e-stop
        (a controlled stop must reach the motors)."""
        if self.state not in ("armed", "estop", "fault") or self.standby:
            self._count("refused_forces")
            return False
        self.cmd = Command(stamp_ns, np.asarray(u, dtype=float), mode)
        return True

    def set_estop(self, t_ns: int, engaged: bool, source: str, authentic: bool = False) -> bool:
        """The bus e-stop; False if the gate refused it (a reset from a source not allowed, or not
        authenticated: the node verifies the tag, `services.common.auth`).

        A reset clears the latch; the node then re-arms (`arm`) a robot that was in estop or fault."""
        self.estop_since_ns, obeyed = self.gate.estop(t_ns, self.estop_since_ns, engaged, source, authentic)
        if obeyed and engaged and self.state in ("unarmed", "arming", "armed"):
            self.state, self.reason = "estop", f"e-stop by {source}"
        return obeyed

    def monitor_lost(self, t_ns: int, why: str) -> None:
        """The safety monitor is lost (`services.runtime.monitor_watch`): the bridge's e-stop, as the bus's (a
        controlled stop: braking torques only for `estop_stop_s`, then IDLE), latched, reason "monitor lost: ..."
        for the node to publish, also when another's e-stop (the controller's, which watches the monitor too) came
        first; the latch keeps its first time, a fault keeps its reason, and a second loss while stopped for the
        first is only counted."""
        self._count("monitor_losses")
        self.estop_since_ns, _ = self.gate.estop(t_ns, self.estop_since_ns, True, "bridge", False)
        if self.state != "fault" and not self.reason.startswith("monitor lost"):
            self.state, self.reason = "estop", f"monitor lost: {why}"
            self.pending_estop = self.reason

    def fault(self, t_ns: int, reason: str) -> None:
        """The bridge's own e-stop: latch it, remember why (the first reason wins), count."""
        self._count("faults")
        if self.state != "fault":
            self.state, self.reason, self.pending_estop = "fault", reason, reason
        if self.estop_since_ns is None:
            self.estop_since_ns = t_ns

    # -- frames out --------------------------------------------------------------------------
    def heard(self) -> bool:
        """Every axis has sent a heartbeat and an encoder estimate (they send both in IDLE too)."""
        return all(a.heartbeat_ns is not None and a.pos_rev is not None for a in self.axes)

    def arm(self, t_ns: int) -> list[cs.Frame]:
        """Start arming: the frames, axis by axis, in the order sent. Until every axis has been heard (heartbeat
        and encoder estimate) nothing is sent; `step` sends the frames then. Waiting for the encoders first
        also starts the odometry from a position taken before the motors could move."""
        self.state, self.reason, self.disarmed, self.arm_since_ns = "arming", "", False, t_ns
        self.cmd, self.zero_since_ns = None, None
        self._arm_sent = False
        return self._arm_frames() if self.heard() else []

    def _arm_frames(self) -> list[cs.Frame]:
        p = self.params
        self._arm_sent = True
        frames = []
        for a in self.axes:
            a.faulted, a.axis_state, a.axis_error = False, None, 0  # only a heartbeat after these frames counts
            frames += [cs.clear_errors(a.node_id), cs.set_input_torque(a.node_id, 0.0),
                       cs.set_axis_state(a.node_id, cs.AXIS_STATE_CLOSED_LOOP_CONTROL),
                       cs.set_controller_mode(a.node_id, cs.CONTROL_MODE_TORQUE, cs.INPUT_MODE_PASSTHROUGH),
                       cs.set_limits(a.node_id, p.vel_limit_rev_s, p.current_limit_a)]
        return frames

    def disarm(self) -> list[cs.Frame]:
        """IDLE to every axis (the end of a run, or an e-stop's window over)."""
        self.disarmed = True
        return [cs.set_axis_state(a.node_id, cs.AXIS_STATE_IDLE) for a in self.axes if not a.faulted]

    def _check_axes(self, t_ns: int) -> None:
        """Faults from what the armed axes say (or do not say); while arming only the arm timeout judges, since a
        heartbeat sent just before an axis read Clear_Errors may still show the old error."""
        p = self.params
        for a in self.axes:
            if a.faulted:
                continue
            hb_age = None if a.heartbeat_ns is None else (t_ns - a.heartbeat_ns) / 1e9
            enc_age = None if a.encoder_ns is None else (t_ns - a.encoder_ns) / 1e9
            if a.axis_error:
                self._fault_axis(t_ns, a, f"{a.name}: error {cs.error_names(a.axis_error)}")
            elif hb_age is None or hb_age > p.heartbeat_timeout_s:
                since = "never" if hb_age is None else f"for {hb_age:.3f} s"
                self._fault_axis(t_ns, a, f"{a.name}: heartbeat missing ({since})")
            elif enc_age is None or enc_age > p.encoder_timeout_s:
                since = "never" if enc_age is None else f"for {enc_age:.3f} s"
                self._fault_axis(t_ns, a, f"{a.name}: encoder estimates missing ({since})")
            elif (abs(a.vel_rev_s) >= p.stuck_min_vel_rev_s and a.changed_ns is not None
                  and a.encoder_ns - a.changed_ns > p.encoder_stuck_s * 1e9):  # estimates that kept arriving
                self._fault_axis(t_ns, a, f"{a.name}: encoder estimates frozen (unchanged for "
                                          f"{(a.encoder_ns - a.changed_ns) / 1e9:.3f} s at {a.vel_rev_s:.3g} rev/s)")
            elif a.axis_state != cs.AXIS_STATE_CLOSED_LOOP_CONTROL:
                self._fault_axis(t_ns, a, f"{a.name}: left CLOSED_LOOP_CONTROL (axis state {a.axis_state})")

    def _fault_axis(self, t_ns: int, a: Axis, reason: str) -> None:
        a.faulted = True
        self._frames.append(cs.estop(a.node_id))
        self.fault(t_ns, reason)

    def _odometry(self, t_ns: int) -> None:
        """Integrate the pose from the rim displacements since the last period. Each axis's position is carried
        forward from its newest estimate to t_ns at its speed (estimates come every 10 ms, periods every 5 ms),
        so X is the pose at the state's stamp; the carried part telescopes away, nothing accumulates."""
        if any(a.pos_rev is None for a in self.axes):
            return
        pos = np.array([a.pos_rev + a.vel_rev_s * min(max(t_ns - a.encoder_ns, 0), self.params.encoder_timeout_s * 1e9)
                        / 1e9 for a in self.axes])
        if self._odo_pos is not None:
            d = rim_speed(pos - self._odo_pos, self.params)  # the same linear map: rev -> m
            self.X = odometry_step(self.X, d, self.params.l)
        self._odo_pos = pos

    def step(self, t_ns: int) -> tuple[list[cs.Frame], GateReport]:
        """One control period at t_ns: the frames to send, and the gate's report (u_applied N, why)."""
        p = self.params
        self._frames: list[cs.Frame] = []
        self._odometry(t_ns)
        if self.state == "arming":
            if not self._arm_sent and self.heard():
                self._frames += self._arm_frames()
            if self._arm_sent and all(a.axis_state == cs.AXIS_STATE_CLOSED_LOOP_CONTROL and not a.axis_error
                                      for a in self.axes):
                self.state = "armed"
            elif t_ns - self.arm_since_ns > p.arm_timeout_s * 1e9:
                if self._arm_sent:
                    late = [f"{a.name} in axis state {a.axis_state}, error {cs.error_names(a.axis_error)}"
                            for a in self.axes if a.axis_state != cs.AXIS_STATE_CLOSED_LOOP_CONTROL or a.axis_error]
                else:
                    late = [f"{a.name} silent (no heartbeat or encoder estimate)" for a in self.axes
                            if a.heartbeat_ns is None or a.pos_rev is None]
                self.fault(t_ns, f"arming did not finish within {p.arm_timeout_s:g} s: {'; '.join(late)}")
        elif self.state == "armed" or (self.state in ("estop", "fault") and self.arm_since_ns is not None
                                       and not self.disarmed):
            self._check_axes(t_ns)
        if self.state == "fault" and not self.disarmed:
            # A fault lets every motor go at once, not after a controlled stop: with one drive lost the other two
            # cannot brake without turning the robot (two wheels do not hold three degrees of freedom), while
            # three unpowered drives drag alike, which decays ẋ, ẏ and θ̇ each, as the hold brake does.
            self._frames += self.disarm()
        w = self.rim_speeds()
        rep = self.gate.force(t_ns, self.cmd, w, self.estop_since_ns, self.zero_since_ns)
        self.zero_since_ns = rep.zero_since_ns
        if self.state in ("unarmed", "arming"):
            rep = rep._replace(u_applied=np.zeros(AXES), saturated=False)  # the motors are not ours yet
        u = np.array(rep.u_applied, dtype=float)
        if self.estop_since_ns is not None and not self.disarmed and \
                t_ns - self.estop_since_ns > p.estop_stop_s * 1e9:
            self._frames += self.disarm()  # the controlled-stop window is over: the motors let go
        if self.disarmed or self.state == "unarmed" or self.standby:
            u[:] = 0.0
        else:
            for a in self.axes:
                if a.faulted:
                    u[a.index] = 0.0
                else:  # one Set_Input_Torque per axis per period: it also feeds the axis watchdog
                    self._frames.append(cs.set_input_torque(a.node_id, float(force_to_torque(u, p)[a.index])))
        self.counters["saturated_steps"] += bool(rep.saturated)
        self.counters["stale_steps"] += bool(rep.cmd_stale and self.state == "armed")
        self.counters["hold_steps"] += bool(rep.holding)
        return self._frames, rep._replace(u_applied=u)
