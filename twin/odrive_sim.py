"""A simulated ODrive (firmware 0.6.10, CANSimple): three axes driving the twin's dynamics. Pure: no I/O.

Each axis speaks the subset of `services.common.cansimple`: it obeys Clear_Errors, Set_Axis_State
(IDLE / CLOSED_LOOP_CONTROL), Set_Controller_Mode, Set_Input_Torque, Set_Limits and Estop, answers RTR
requests for Heartbeat, Get_Error and Get_Encoder_Estimates, and sends its heartbeat every
`heartbeat_period_s` and its encoder estimates every `encoder_period_s`. In closed loop with torque control
the motor torque is the input torque clipped to ±current_limit·kt, and cut when the motor already spins
faster than vel_limit in the torque's direction; the torques become wheel forces f = s·τ·g/r and drive
eq. (1) (`services.common.model.integrate`, RK4 at `physics_hz`); the encoders report the motor turns and
speed of the rim motion B(θ)ᵀ Ẋ. The watchdog (`enable_watchdog`, `watchdog_timeout_s`) is fed by every frame
addressed to the axis (RTR too) and, once it runs out in closed loop, disarms the axis: IDLE with
WATCHDOG_TIMER_EXPIRED. An unpowered axis (not in closed loop) drags its wheel with `idle_drag_n_s_m`
(gearbox and bearing losses), so a robot whose motors let go comes to rest; the powered drive is lossless,
like the twin.

The scenario's initial state is where the robot is put: the physics holds it there (X0, and Ẋ0 from the
moment it is let go; the encoders see it standing) until all three axes have entered closed loop once, as the
twin starts only when its services are up.

Injectable faults (`Fault`), each from a time t_s on (s after the robot was let go, so a fault hits the driven robot
however long the services took to start): `axis-error` (the axis reports DRV_FAULT and disarms), `encoder-loss` (its
encoder estimates stop), `encoder-stuck` (its encoder estimates keep coming, every one the last value before the
fault), `heartbeat-loss` (its heartbeats stop; it still sends its estimates and obeys frames), `frozen` (the axis
stops talking and ignores frames; its watchdog still disarms it), `bus-off` (an error frame with CAN_ERR_BUSOFF, then
the bus is silent both ways), `drop` (each frame the ODrive sends is lost with probability `rate`, seeded), `stall`
(the wheel is mechanically jammed: a resisting rim force of up to `force_n` N opposes its rim motion, Coulomb-like,
and holds it at rest while the other forces on it stay below that; math.inf, the default, blocks it outright, rim
speed 0. The firmware notices nothing: the axis stays in closed loop and its encoder reports the jammed wheel's true
speed). The jam acts on the rim along the wheel's rolling direction, as a constraint force b_i λ of eq. (1) (b_i the
wheel's column of B(θ)): each physics step the impulse λ that would stop the rim (in the inertia metric, λ = b_iᵀẊ /
b_iᵀM0⁻¹b_i) is applied, clipped to ±force_n·dt. `fired` lists each fault with the time (ns) it fired.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common import cansimple as cs
from services.common.model import PHYSICS_HZ, B, PlantParams, integrate, wheel_speeds

AXIS_FAULTS = ("axis-error", "encoder-loss", "encoder-stuck", "heartbeat-loss", "frozen", "stall")
FAULT_KINDS = (*AXIS_FAULTS, "bus-off", "drop")
DRV_FAULT = 0x00000020
CAN_ERR_BUSOFF = 0x40


@dataclass(frozen=True)
class Fault:
    """One injected fault: kind (FAULT_KINDS), axis (1–3; unused by bus-off and drop), from t_s (s), rate (drop),
    force_n (stall: the jam's largest resisting rim force, N; math.inf blocks the wheel)."""

    kind: str
    axis: int = 1
    t_s: float = 0.0
    rate: float = 0.0
    force_n: float = math.inf

    @staticmethod
    def parse(text: str) -> Fault:
        """`KIND:AXIS:T` (the AXIS_FAULTS), `stall:AXIS:T:N`, `bus-off:T`, `drop:RATE`; ValueError otherwise."""
        kind, _, rest = text.partition(":")
        parts = rest.split(":") if rest else []
        try:
            if kind in AXIS_FAULTS and len(parts) == 2:
                f = Fault(kind, int(parts[0]), float(parts[1]))
            elif kind == "stall" and len(parts) == 3:
                f = Fault(kind, int(parts[0]), float(parts[1]), 0.0, float(parts[2]))
            elif kind == "bus-off" and len(parts) == 1:
                f = Fault(kind, 1, float(parts[0]))
            elif kind == "drop" and len(parts) == 1:
                f = Fault(kind, 1, 0.0, float(parts[0]))
            else:
                raise ValueError
        except ValueError:
            raise ValueError(f"--fault expects KIND:AXIS:T ({', '.join(AXIS_FAULTS)}), stall:AXIS:T:N, "
                             f"bus-off:T or drop:RATE, got {text!r}") from None
        if not (1 <= f.axis <= 3 and math.isfinite(f.t_s) and f.t_s >= 0 and 0 <= f.rate <= 1 and f.force_n > 0):
            raise ValueError(f"--fault {text!r}: axis 1-3, T >= 0 s, RATE in [0, 1], N > 0")
        return f


@dataclass(frozen=True)
class ODriveSimParams:
    """The simulated drive (defaults match `services.bridge.core.BridgeParams`; units in the names).

    load_kg: the TRUE user load (kg); physics_hz: RK4 rate; the other names as in BridgeParams; the current
    and velocity limits start at the firmware's defaults until Set_Limits; idle_drag_n_s_m: the drag of an
    unpowered wheel (N·s/m of rim speed); seed: the drop fault's generator.
    """

    node_ids: tuple[int, int, int] = (0, 1, 2)
    axis_signs: tuple[float, float, float] = (1.0, 1.0, 1.0)
    wheel_radius_m: float = 0.0635
    gear_ratio: float = 16.0
    torque_constant_nm_a: float = 0.083
    current_limit_a: float = 10.0
    vel_limit_rev_s: float = 2.0
    enable_watchdog: bool = True
    watchdog_timeout_s: float = 0.1
    heartbeat_period_s: float = 0.1
    encoder_period_s: float = 0.01
    physics_hz: float = float(PHYSICS_HZ)
    load_kg: float = 60.0
    r0: float = 0.1
    idle_drag_n_s_m: float = 20.0
    seed: int = 0

    def validate(self) -> ODriveSimParams:
        if len(set(self.node_ids)) != 3 or not all(0 <= n <= cs.MAX_NODE_ID for n in self.node_ids):
            raise ValueError(f"node_ids must be three distinct ids in 0..{cs.MAX_NODE_ID}, got {self.node_ids}")
        for name in ("wheel_radius_m", "gear_ratio", "torque_constant_nm_a", "current_limit_a", "vel_limit_rev_s",
                     "watchdog_timeout_s", "heartbeat_period_s", "encoder_period_s", "physics_hz"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)}")
        if not (0 <= self.load_kg <= 500 and self.idle_drag_n_s_m >= 0):
            raise ValueError("load_kg must be in [0, 500] kg and idle_drag_n_s_m >= 0")
        return self


@dataclass
class SimAxis:
    """One simulated axis: the firmware's state and its motor's position and speed (motor side)."""

    node_id: int
    sign: float
    current_limit_a: float
    vel_limit_rev_s: float
    state: int = cs.AXIS_STATE_IDLE
    error: int = 0
    disarm_reason: int = 0
    control_mode: int = 3  # the firmware's default, velocity control, until Set_Controller_Mode
    input_mode: int = 1
    input_torque: float = 0.0
    fed_ns: int = 0  # the watchdog's last feed
    watchdog_trip_ns: int | None = None  # when the watchdog last disarmed the axis
    watchdog_trips: int = 0
    pos_rev: float = 0.0
    vel_rev_s: float = 0.0
    frozen: bool = False
    encoder_lost: bool = False
    encoder_stuck: tuple[float, float] | None = None  # the (pos, vel) its encoder keeps reporting
    heartbeat_lost: bool = False

    def disarm(self, error: int) -> None:
        self.state = cs.AXIS_STATE_IDLE
        self.error |= error
        self.disarm_reason = self.disarm_reason or error


@dataclass
class ODriveSim:
    """Three axes on one bus and the robot they drive. Times: ns since the simulation started (wall)."""

    params: ODriveSimParams
    X: np.ndarray
    Xdot: np.ndarray
    faults: tuple[Fault, ...] = ()
    t_ns: int = 0
    started: bool = False  # the physics runs once every axis entered closed loop
    bus_off: bool = False
    counters: dict[str, int] = field(default_factory=dict)
    axes: list[SimAxis] = field(init=False)
    fired: list[tuple[Fault, int]] = field(init=False, default_factory=list)  # (fault, t_ns it fired)

    def __post_init__(self) -> None:
        p = self.params.validate()
        self.X = np.asarray(self.X, dtype=float).copy()
        self.Xdot = np.asarray(self.Xdot, dtype=float).copy()
        self.stalled: dict[int, float] = {}  # axis index -> the jam's largest resisting rim force (N)
        self.axes = [SimAxis(n, s, p.current_limit_a, p.vel_limit_rev_s) for n, s in zip(p.node_ids, p.axis_signs,
                                                                                       strict=True)]
        self._by_node = {a.node_id: a for a in self.axes}
        self._plant = PlantParams(m=p.load_kg, r0=p.r0, f_max=math.inf)
        self._k_rev = p.gear_ratio / (2 * math.pi * p.wheel_radius_m)  # motor rev per m of rim
        self._rng = np.random.default_rng(p.seed)
        self._dt_ns = round(1e9 / p.physics_hz)
        self._next_hb = 0
        self._next_enc = 0
        self._fired: set[Fault] = set()
        self._start_ns: int | None = None  # when the robot was let go (every axis in closed loop)
        self._drop = max((f.rate for f in self.faults if f.kind == "drop"), default=0.0)
        for k in ("frames_in", "frames_out", "rejected_frames", "dropped_frames", "physics_steps"):
            self.counters.setdefault(k, 0)
        self._update_encoders(0.0)

    # -- the motors ---------------------------------------------------------------------
    def rim_speeds(self) -> np.ndarray:
        return wheel_speeds(float(self.X[2]), self.Xdot, self._plant.l)

    def _update_encoders(self, dt: float) -> None:
        w = self.rim_speeds() if self.started else np.zeros(3)  # held in place: the encoders see no motion
        for a, wi in zip(self.axes, w, strict=True):
            vel = a.sign * wi * self._k_rev
            a.pos_rev += 0.5 * (a.vel_rev_s + vel) * dt
            a.vel_rev_s = vel

    def motor_torques(self) -> np.ndarray:
        """The torque (Nm) each motor applies now."""
        kt = self.params.torque_constant_nm_a
        out = np.zeros(3)
        for i, a in enumerate(self.axes):
            if a.state != cs.AXIS_STATE_CLOSED_LOOP_CONTROL or a.control_mode != cs.CONTROL_MODE_TORQUE:
                continue
            lim = a.current_limit_a * kt
            tau = min(max(a.input_torque, -lim), lim)
            if abs(a.vel_rev_s) > a.vel_limit_rev_s and tau * a.vel_rev_s > 0:
                tau = 0.0
            out[i] = tau
        return out

    def wheel_forces(self) -> np.ndarray:
        """The wheel forces (N): the motors' through r and g, the drag of the unpowered wheels."""
        p = self.params
        f = np.array([a.sign for a in self.axes]) * self.motor_torques() * p.gear_ratio / p.wheel_radius_m
        w = None
        for i, a in enumerate(self.axes):
            if a.state != cs.AXIS_STATE_CLOSED_LOOP_CONTROL and p.idle_drag_n_s_m > 0:
                w = self.rim_speeds() if w is None else w
                f[i] -= p.idle_drag_n_s_m * w[i]
        return f

    def _jam(self, dt: float) -> None:
        """The stalled wheels' constraint impulses over one physics step of dt (s): see the module docstring."""
        inv_m = 1.0 / np.diag(self._plant.M0())
        for i, f_max in self.stalled.items():
            b = B(float(self.X[2]), self._plant.l)[:, i]
            lam = float(b @ self.Xdot) / float(b @ (inv_m * b))  # N·s: the impulse that stops the rim
            self.Xdot = self.Xdot - inv_m * b * min(max(lam, -f_max * dt), f_max * dt)

    # -- frames in ----------------------------------------------------------------------
    def on_frame(self, arbitration_id: int, data: bytes, rtr: bool = False,
                 at_ns: int | None = None) -> list[cs.Frame]:
        """One frame from the host at the current time, or arrived by at_ns (ns, ≥ now: the node hands over what
        came while its process was not scheduled, to be advanced to at_ns next); the replies (to RTR requests)."""
        if self.bus_off:
            return []
        a = self._by_node.get(arbitration_id >> 5)
        if a is None or a.frozen:
            return []
        self.counters["frames_in"] += 1
        # Every frame addressed to the axis feeds its watchdog. Frames that queued while the simulator's process
        # stalled count as arrived when it looks (at_ns): the stall is the host machine's, not the bus's, and a
        # trip it caused would be an artefact (measured on a loaded 2-core machine: a false WATCHDOG_TIMER_EXPIRED).
        a.fed_ns = self.t_ns if at_ns is None else max(self.t_ns, at_ns)
        try:
            msg = cs.decode(arbitration_id, data, rtr)
        except cs.FrameError:
            self.counters["rejected_frames"] += 1
            return []
        if isinstance(msg, cs.Request):
            return self._out([self._reply(a, msg.cmd_id)])
        if isinstance(msg, cs.ClearErrors):
            a.error, a.disarm_reason = 0, 0
        elif isinstance(msg, cs.Estop):
            a.disarm(cs.ESTOP_REQUESTED)
        elif isinstance(msg, cs.SetAxisState):
            if msg.state == cs.AXIS_STATE_CLOSED_LOOP_CONTROL:
                if a.error == 0:  # an axis with an active error refuses to arm
                    a.state = cs.AXIS_STATE_CLOSED_LOOP_CONTROL
            elif msg.state == cs.AXIS_STATE_IDLE:
                a.state = cs.AXIS_STATE_IDLE
        elif isinstance(msg, cs.SetControllerMode):
            a.control_mode, a.input_mode = msg.control_mode, msg.input_mode
        elif isinstance(msg, cs.SetInputTorque):
            a.input_torque = msg.torque_nm
        elif isinstance(msg, cs.SetLimits):
            a.vel_limit_rev_s, a.current_limit_a = msg.vel_limit_rev_s, msg.current_limit_a
        return []

    def _reply(self, a: SimAxis, cmd: int) -> cs.Frame:
        if cmd == cs.HEARTBEAT:
            return cs.heartbeat(a.node_id, a.error, a.state)
        if cmd == cs.GET_ERROR:
            return cs.error_status(a.node_id, a.error, a.disarm_reason)
        return cs.encoder_estimates(a.node_id, *(a.encoder_stuck or (a.pos_rev, a.vel_rev_s)))

    def _out(self, frames: list[cs.Frame]) -> list[cs.Frame]:
        kept = []
        for f in frames:
            if self._drop > 0 and self._rng.random() < self._drop:
                self.counters["dropped_frames"] += 1
                continue
            kept.append(f)
        self.counters["frames_out"] += len(kept)
        return kept

    # -- time -----------------------------------------------------------------------------
    def _inject(self) -> list[cs.Frame]:
        out: list[cs.Frame] = []
        if self._start_ns is None:
            return out
        for f in self.faults:
            if f in self._fired or f.kind == "drop" or self.t_ns - self._start_ns < f.t_s * 1e9:
                continue
            self._fired.add(f)
            self.fired.append((f, self.t_ns))
            a = self.axes[f.axis - 1]
            if f.kind == "axis-error":
                a.disarm(DRV_FAULT)
            elif f.kind == "encoder-loss":
                a.encoder_lost = True
            elif f.kind == "encoder-stuck":
                a.encoder_stuck = (a.pos_rev, a.vel_rev_s)
            elif f.kind == "heartbeat-loss":
                a.heartbeat_lost = True
            elif f.kind == "frozen":
                a.frozen = True
            elif f.kind == "stall":
                self.stalled[f.axis - 1] = f.force_n
            elif f.kind == "bus-off":
                out.append(cs.Frame(CAN_ERR_BUSOFF, bytes(8)))  # an error frame: the node sends it as one
                self.bus_off = True
        return out

    def advance(self, t_ns: int) -> tuple[list[cs.Frame], list[cs.Frame]]:
        """Run the axes and the physics up to t_ns: (frames, error frames) the ODrive sends meanwhile."""
        frames: list[cs.Frame] = []
        errors: list[cs.Frame] = []
        p = self.params
        while self.t_ns + self._dt_ns <= t_ns:
            self.t_ns += self._dt_ns
            errors += self._inject()
            for a in self.axes:  # the watchdog runs in the firmware even when the axis is frozen
                if (p.enable_watchdog and a.state == cs.AXIS_STATE_CLOSED_LOOP_CONTROL
                        and self.t_ns - a.fed_ns > p.watchdog_timeout_s * 1e9):
                    a.disarm(cs.WATCHDOG_TIMER_EXPIRED)
                    a.watchdog_trip_ns, a.watchdog_trips = self.t_ns, a.watchdog_trips + 1
            if not self.started and all(a.state == cs.AXIS_STATE_CLOSED_LOOP_CONTROL for a in self.axes):
                self.started, self._start_ns = True, self.t_ns
            if self.started:
                self.X, self.Xdot = integrate(self.X, self.Xdot, self.wheel_forces(), self._dt_ns / 1e9, 1,
                                              self._plant)
                if self.stalled:
                    self._jam(self._dt_ns / 1e9)
                self.counters["physics_steps"] += 1
            self._update_encoders(self._dt_ns / 1e9 if self.started else 0.0)
            if self.bus_off:
                continue
            if self.t_ns >= self._next_enc:
                self._next_enc += round(p.encoder_period_s * 1e9)
                frames += [cs.encoder_estimates(a.node_id, *(a.encoder_stuck or (a.pos_rev, a.vel_rev_s)))
                           for a in self.axes if not (a.frozen or a.encoder_lost)]
            if self.t_ns >= self._next_hb:
                self._next_hb += round(p.heartbeat_period_s * 1e9)
                frames += [cs.heartbeat(a.node_id, a.error, a.state) for a in self.axes
                           if not (a.frozen or a.heartbeat_lost)]
        return self._out(frames), errors
