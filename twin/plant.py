"""The plant twin's pure core: what force is applied, and the integration of eq. (1).

The node only moves messages; everything a reviewer must check about the
plant's safety behaviour is here, on the run's clock (sim or wall), with no
I/O:

- watchdog: a command older than `cmd_timeout_s` is stale, and the plant
  applies zero force (and says so) until a fresh one arrives;
- e-stop: once engaged (latched until an explicit reset) only the
  controller's controlled-stop commands are obeyed, for at most
  `estop_stop_s`; after that, zero force whatever arrives;
- saturation: each wheel's force is clipped to ±f_max and reported.

The same core runs in the distributed twin node and in the batch simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common import model as dynamics
from services.common.model import PlantParams
from services.runtime.lockstep import default_timeout


@dataclass(frozen=True)
class TwinParams:
    """Parameters of the plant twin (defaults reproduce the paper, Table I).

    control_hz: command / state rate (Hz); physics_hz: RK4 rate (Hz, ≥ 1 kHz,
    a multiple of control_hz); load_kg: the TRUE user load m (kg), which the
    controller does not know; r0: C–G distance (m); f_max: per-wheel force
    limit (N); cmd_timeout_s: watchdog deadline on the command (s, run clock);
    estop_stop_s: how long after an e-stop controlled-stop commands are still
    obeyed (s); lockstep_timeout_s: sim clock only, wall-time bound on each
    wait for the tick's command (s): longer than the controller's own wait for
    its reference (2 s) and the planner's for its ranges (1 s), so a fault
    upstream is reported by the service that sees it, not mistaken for a lost
    controller; heartbeat_s: while waiting, the twin publishes its diagnostics
    this often (s, wall), so a monitor can tell a waiting plant from a dead one;
    encoder_noise: std of the reported wheel rim speeds (m/s, white, per
    wheel; 0 = exact), encoder_seed: its generator's seed (drawn in tick order,
    so a sim run stays repeatable); hold_after_s: DESIGN §6 "zero force, then
    hold": once the plant has applied zero force (stale command, or an e-stop
    past its controlled-stop window) for this long (s, run clock; 0 = never),
    it holds: each wheel brakes against its own rim speed, f = −brake_c · w
    (N·s/m), clipped to f_max, as shorted motor windings do. Every wheel then
    only absorbs energy, and since B(θ)B(θ)ᵀ = diag(3/2, 3/2, 3l²) the unclipped
    brake decays ẋ, ẏ and θ̇ each exponentially (τ = (M+m)/(1.5·brake_c),
    (I0+m r0²)/(3 l² brake_c)): |θ̇| never grows while the plant holds. The
    frictionless twin would otherwise coast for ever. Under an e-stop the
    controlled-stop commands are obeyed only where they brake (per wheel, f·w < 0);
    a wheel whose command would not brake holds instead.
    """

    control_hz: float = float(dynamics.CONTROL_HZ)
    physics_hz: float = float(dynamics.PHYSICS_HZ)
    load_kg: float = 60.0
    r0: float = 0.1
    f_max: float = dynamics.PlantParams().f_max
    cmd_timeout_s: float = 0.05
    estop_stop_s: float = 3.0
    lockstep_timeout_s: float = default_timeout("twin")  # its nesting: services.runtime.lockstep.NESTING
    heartbeat_s: float = 0.5
    encoder_noise: float = 0.005
    encoder_seed: int = 0
    hold_after_s: float = 0.5
    brake_c: float = 60.0

    def validate(self) -> None:
        for name in ("control_hz", "physics_hz", "f_max", "cmd_timeout_s", "lockstep_timeout_s", "heartbeat_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if not (math.isfinite(self.load_kg) and 0 <= self.load_kg <= 500):
            raise ValueError(f"load_kg must be in [0, 500] kg, got {self.load_kg}")
        if self.physics_hz < 1000:
            raise ValueError(f"physics_hz must be at least 1000 (fixed-step RK4 at >= 1 kHz), got {self.physics_hz}")
        ratio = self.physics_hz / self.control_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics_hz ({self.physics_hz}) must be a whole multiple of control_hz "
                             f"({self.control_hz})")
        if self.estop_stop_s < 0:
            raise ValueError(f"estop_stop_s must be >= 0, got {self.estop_stop_s}")
        if not (math.isfinite(self.hold_after_s) and 0 <= self.hold_after_s <= 3600):
            raise ValueError(f"hold_after_s must be in [0, 3600] s (0 = never hold), got {self.hold_after_s}")
        if not (math.isfinite(self.brake_c) and self.brake_c > 0):
            raise ValueError(f"brake_c must be a positive number (N·s/m), got {self.brake_c}")
        if not (math.isfinite(self.encoder_noise) and 0 <= self.encoder_noise <= 1):
            raise ValueError(f"encoder_noise must be in [0, 1] m/s, got {self.encoder_noise}")

    @property
    def substeps(self) -> int:
        return round(self.physics_hz / self.control_hz)

    @property
    def dt_ns(self) -> int:
        return round(1e9 / self.control_hz)

    def plant(self) -> PlantParams:
        return dynamics.PlantParams(m=self.load_kg, r0=self.r0, f_max=self.f_max)


@dataclass
class Command:
    """The latest wheel-force command the plant holds: stamp (ns), u (N), mode."""

    stamp_ns: int
    u: np.ndarray
    mode: str = "track"


@dataclass
class StepReport:
    """What the plant did over one control period."""

    u_applied: np.ndarray
    saturated: bool
    cmd_stale: bool
    estop: bool
    holding: bool = False


@dataclass
class PlantCore:
    """State X [m, m, rad], Xdot [m/s, m/s, rad/s] of the twin, and its command handling."""

    params: TwinParams
    X: np.ndarray
    Xdot: np.ndarray
    t_ns: int = 0
    cmd: Command | None = None
    estop_since_ns: int | None = None
    saturated_steps: int = 0
    stale_steps: int = 0
    first_stale_ns: int | None = None
    zero_since_ns: int | None = None  # start of the current stretch of zero force (stale / e-stop)
    hold_steps: int = 0
    _plant: PlantParams = field(init=False)
    _encoder_rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.X = np.asarray(self.X, dtype=float).copy()
        self.Xdot = np.asarray(self.Xdot, dtype=float).copy()
        self._plant = self.params.plant()
        self._encoder_rng = np.random.default_rng(self.params.encoder_seed)

    def wheel_speeds(self) -> np.ndarray:
        """The wheels' rim speeds now (m/s), what encoders would read: B(θ)ᵀ Ẋ plus encoder_noise."""
        w = dynamics.wheel_speeds(float(self.X[2]), self.Xdot, self._plant.l)
        if self.params.encoder_noise > 0:
            w = w + self.params.encoder_noise * self._encoder_rng.standard_normal(3)
        return w

    def set_load(self, m: float) -> None:
        """The user's load changes to m (kg): the plant's true M0 from the next step on."""
        self._plant = self._plant.with_load(float(m))

    @property
    def load_kg(self) -> float:
        return self._plant.m

    def command(self, stamp_ns: int, u, mode: str = "track") -> None:
        """Hold a new command (the caller has already checked it decodes and is finite)."""
        self.cmd = Command(stamp_ns, np.asarray(u, dtype=float), mode)

    def set_estop(self, engaged: bool) -> None:
        if engaged and self.estop_since_ns is None:
            self.estop_since_ns = self.t_ns
        elif not engaged:
            self.estop_since_ns = None

    def cmd_is_fresh(self) -> bool:
        return self.cmd is not None and 0 <= self.t_ns - self.cmd.stamp_ns <= self.params.cmd_timeout_s * 1e9

    def force(self) -> StepReport:
        """The force to apply from now for one period, and why (pure decision)."""
        stale = not self.cmd_is_fresh()
        estop = self.estop_since_ns is not None
        if stale:
            return self._zero_or_hold(True, estop)
        u = self.cmd.u
        if estop:
            within = (self.t_ns - self.estop_since_ns) <= self.params.estop_stop_s * 1e9
            if not (within and self.cmd.mode == "stop_estop"):
                return self._zero_or_hold(False, True)
        self.zero_since_ns = None
        u_sat, saturated = dynamics.saturate(u, self.params.f_max)
        u_sat = np.asarray(u_sat, dtype=float)
        if estop:
            # Under an e-stop a wheel may only brake: a force that does not oppose its rim's motion (f·w ≥ 0,
            # a wheel at rest included) would feed the robot energy, whatever the controller believes (a stop
            # computed from a wrong estimate), so that wheel holds instead (f = −brake_c·w). The controlled
            # stop can then only take energy out.
            brake, _, w = self._brake()
            u_sat = np.where(u_sat * w < 0.0, u_sat, brake)
        return StepReport(u_sat, bool(saturated), False, estop)

    def _zero_or_hold(self, stale: bool, estop: bool) -> StepReport:
        """No command to obey: zero force, and after hold_after_s the wheel brake (see TwinParams)."""
        if self.zero_since_ns is None:
            self.zero_since_ns = self.t_ns
        p = self.params
        if p.hold_after_s > 0 and self.t_ns - self.zero_since_ns >= p.hold_after_s * 1e9:
            u, saturated, _ = self._brake()
            return StepReport(u, saturated, stale, estop, holding=True)
        return StepReport(np.zeros(3), False, stale, estop)

    def _brake(self) -> tuple[np.ndarray, bool, np.ndarray]:
        """The hold brake f = −brake_c · w on the true rim speeds w, clipped to f_max: (f N, clipped, w m/s)."""
        w = dynamics.wheel_speeds(float(self.X[2]), self.Xdot, self._plant.l)
        u, saturated = dynamics.saturate(-self.params.brake_c * w, self.params.f_max)
        return np.asarray(u, dtype=float), bool(saturated), w

    def step(self) -> StepReport:
        """Apply force() over one control period with RK4 at physics rate; advance time."""
        rep = self.force()
        if rep.saturated:
            self.saturated_steps += 1
        self.hold_steps += rep.holding
        if rep.cmd_stale:
            self.stale_steps += 1
            if self.first_stale_ns is None:
                self.first_stale_ns = self.t_ns
        self.X, self.Xdot = dynamics.integrate(self.X, self.Xdot, rep.u_applied, 1.0 / self.params.control_hz,
                                               self.params.substeps, self._plant)
        self.t_ns += self.params.dt_ns
        return rep
