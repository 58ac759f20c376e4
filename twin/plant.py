"""The plant twin's pure core: eq. (1) integrated over a control period, behind the plant's gate.

The node only moves messages; the core holds the twin's state (X, Ẋ, the run clock, the latest
command, the e-stop latch, the hold timer) and integrates. What force is applied is not decided
here: every period the core asks the plant's safety gate (`services.common.gate.PlantGate`:
watchdog, e-stop window and brake-only rule, zero force then hold, saturation, who may reset an
e-stop) with the twin's true wheel rim speeds. The in-process simulators and a motor bridge ask
the same gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.gate import Command, GateParams, GateReport, PlantGate
from services.common.model import CONTROL_HZ, DEFAULT_F_MAX, PHYSICS_HZ, PlantParams, integrate, wheel_speeds
from services.common.timeouts import default_timeout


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
    so a sim run stays repeatable). The gate's own parameters (f_max, cmd_timeout_s,
    estop_stop_s, hold_after_s: zero force for this long, then hold; brake_c: the hold brake,
    f = −brake_c · w per wheel) are described in `services.common.gate.GateParams`; `gate()`
    builds them.
    """

    control_hz: float = float(CONTROL_HZ)
    physics_hz: float = float(PHYSICS_HZ)
    load_kg: float = 60.0
    r0: float = 0.1
    f_max: float = DEFAULT_F_MAX
    cmd_timeout_s: float = 0.05
    estop_stop_s: float = 3.0
    lockstep_timeout_s: float = default_timeout("twin")  # its nesting: services.common.timeouts.NESTING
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
        self.gate().validate()
        if not (math.isfinite(self.encoder_noise) and 0 <= self.encoder_noise <= 1):
            raise ValueError(f"encoder_noise must be in [0, 1] m/s, got {self.encoder_noise}")

    @property
    def substeps(self) -> int:
        return round(self.physics_hz / self.control_hz)

    @property
    def dt_ns(self) -> int:
        return round(1e9 / self.control_hz)

    def plant(self) -> PlantParams:
        return PlantParams(m=self.load_kg, r0=self.r0, f_max=self.f_max)

    def gate(self) -> GateParams:
        """The gate's parameters, taken from these fields (the reset sources keep their default)."""
        return GateParams(f_max=self.f_max, cmd_timeout_s=self.cmd_timeout_s, estop_stop_s=self.estop_stop_s,
                          hold_after_s=self.hold_after_s, brake_c=self.brake_c)


@dataclass
class PlantCore:
    """State X [m, m, rad], Xdot [m/s, m/s, rad/s] of the twin, the gate's inputs, and eq. (1).

    cmd: the latest command; estop_since_ns: the e-stop latch (None: not engaged);
    zero_since_ns: the gate's hold timer (start of the current stretch of zero force).
    """

    params: TwinParams
    X: np.ndarray
    Xdot: np.ndarray
    t_ns: int = 0
    cmd: Command | None = None
    estop_since_ns: int | None = None
    saturated_steps: int = 0
    stale_steps: int = 0
    first_stale_ns: int | None = None
    zero_since_ns: int | None = None
    hold_steps: int = 0
    gate: PlantGate = field(init=False)
    _plant: PlantParams = field(init=False)
    _encoder_rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.X = np.asarray(self.X, dtype=float).copy()
        self.Xdot = np.asarray(self.Xdot, dtype=float).copy()
        self.gate = PlantGate(self.params.gate())
        self._plant = self.params.plant()
        self._encoder_rng = np.random.default_rng(self.params.encoder_seed)

    def rim_speeds(self) -> np.ndarray:
        """The wheels' true rim speeds now (m/s): w = B(θ)ᵀ Ẋ, what the gate brakes against."""
        return wheel_speeds(float(self.X[2]), self.Xdot, self._plant.l)

    def wheel_speeds(self) -> np.ndarray:
        """The wheels' rim speeds now (m/s), what encoders would read: B(θ)ᵀ Ẋ plus encoder_noise."""
        w = self.rim_speeds()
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

    def set_estop(self, engaged: bool, source: str, authentic: bool = False) -> bool:
        """An EStop from `source` now; False if the gate refused it (a reset not authentic, or from a source
        not allowed)."""
        self.estop_since_ns, obeyed = self.gate.estop(self.t_ns, self.estop_since_ns, engaged, source, authentic)
        return obeyed

    def force(self) -> GateReport:
        """The force to apply from now for one period, and why: the gate's answer (it updates the hold timer)."""
        rep = self.gate.force(self.t_ns, self.cmd, self.rim_speeds, self.estop_since_ns, self.zero_since_ns)
        self.zero_since_ns = rep.zero_since_ns
        return rep

    def step(self) -> GateReport:
        """Apply force() over one control period with RK4 at physics rate; advance time."""
        rep = self.force()
        if rep.saturated:
            self.saturated_steps += 1
        self.hold_steps += rep.holding
        if rep.cmd_stale:
            self.stale_steps += 1
            if self.first_stale_ns is None:
                self.first_stale_ns = self.t_ns
        self.X, self.Xdot = integrate(self.X, self.Xdot, rep.u_applied, 1.0 / self.params.control_hz,
                                      self.params.substeps, self._plant)
        self.t_ns += self.params.dt_ns
        return rep
