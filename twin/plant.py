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
    verdict_timeout_s: sim clock with an enforcing monitor (`--verdicts-from`), wall-time bound on
    each wait for the monitor's verdict on the state just published (s); the verdict travels while
    the controller computes, so this only bounds a stalled monitor (then no longer waited for);
    encoder_noise: std of the reported wheel rim speeds (m/s, white, per
    wheel; 0 = exact), encoder_seed: its generator's seed (drawn in tick order,
    so a sim run stays repeatable). The gate's own parameters (f_max, cmd_timeout_s,
    estop_stop_s, hold_after_s: with no command to obey, zero force for this long, then hold, 0 = at
    once; brake_c: the hold brake, f = −brake_c · w per wheel) are described in
    `services.common.gate.GateParams`; `gate()` builds them.

    The motors (`motor_limit`, taken at every physics step while a wheel is above rim_speed_base):
    rim_speed_max: each wheel's no-load rim speed at full supply voltage (m/s; math.inf: no motor
    limit), rim_speed_base: the rim speed up to which the full ±f_max is
    available (m/s). Above it the back-EMF leaves less: the force a wheel can drive with falls
    linearly to 0 at rim_speed_max, and beyond rim_speed_max it can only brake, so no command, forged
    or buggy, drives a wheel much past it. Braking keeps the full f_max. Defaults 2.0 and 3.0 m/s
    (a ~290 rpm wheel of 0.1 m radius): above every clean run, which the limit never touches
    (eq. (28) and the paper's hardware keep |θ̇| ≤ 1.8 rad/s and v ≤ 0.6 m/s, so |w| ≤ v + l|θ̇|
    ≤ 1.41 m/s); what a wheel can reach bounds the twin to |θ̇| ≤ rim_speed_max / l = 6.7 rad/s and
    v ≤ rim_speed_max / cos 30° = 3.5 m/s.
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
    verdict_timeout_s: float = 1.0
    encoder_noise: float = 0.005
    encoder_seed: int = 0
    hold_after_s: float = 0.0
    brake_c: float = 120.0
    rim_speed_base: float = 2.0
    rim_speed_max: float = 3.0

    def validate(self) -> None:
        for name in ("control_hz", "physics_hz", "f_max", "cmd_timeout_s", "lockstep_timeout_s", "heartbeat_s",
                     "verdict_timeout_s"):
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
        if not (math.isfinite(self.rim_speed_base) and 0 < self.rim_speed_base < self.rim_speed_max):
            raise ValueError(f"rim speeds must satisfy 0 < rim_speed_base < rim_speed_max (m/s; rim_speed_max may be "
                             f"inf: no motor limit), got {self.rim_speed_base} and {self.rim_speed_max}")
        # The fall-off acts like a damper of f_max / (w_max - w_base) per wheel; the physics step must resolve it
        # on the stiffest axis (the spin, 3 l² / I0) or the motor model itself would oscillate.
        pl = PlantParams(r0=self.r0, f_max=self.f_max)
        gap = self.f_max * 3 * pl.l**2 / (pl.I0 * self.physics_hz)
        if math.isfinite(self.rim_speed_max) and not self.rim_speed_max - self.rim_speed_base > gap:
            raise ValueError(f"rim_speed_max - rim_speed_base must exceed {gap:.3g} m/s (the force fall-off resolved "
                             f"at physics_hz), got {self.rim_speed_max - self.rim_speed_base:g}")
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


def motor_limit(u: np.ndarray, w: np.ndarray, f_max: float, w_base: float,
                w_max: float) -> tuple[np.ndarray, bool]:
    """The wheel forces the motors can give (N) for the gate's u (N) at rim speeds w (m/s), and whether any
    was limited.

    A voltage-limited motor with linear back-EMF: the force along the rim speed is at most
    f_stall (1 − |w|/w_max), f_stall = f_max · w_max / (w_max − w_base) (so full f_max up to w_base),
    and at least −f_max (braking is never short of force). Per wheel, in the direction of w:
    hi = min(f_max, f_stall (1 − w/w_max)), lo = max(−f_max, −f_stall (1 + w/w_max)); beyond w_max
    hi < 0, a braking force even for u = 0 (the back-EMF exceeds the supply).
    """
    if not np.any(np.abs(w) > w_base):
        return u, False  # the common case: the constant-force region
    f_stall = f_max * w_max / (w_max - w_base)
    hi = np.minimum(f_max, f_stall * (1.0 - w / w_max))
    lo = np.maximum(-f_max, -f_stall * (1.0 + w / w_max))
    out = np.clip(u, lo, hi)
    return out, bool(np.any(out != u))


@dataclass
class PlantCore:
    """State X [m, m, rad], Xdot [m/s, m/s, rad/s] of the twin, the gate's inputs, and eq. (1).

    cmd: the latest command; estop_since_ns: the e-stop latch (None: not engaged);
    zero_since_ns: the gate's hold timer (start of the current stretch of zero force).
    saturated_steps: periods the gate clipped or the motors limited (`PlantState.saturated`), of which
    motor_limited_steps the motors (`motor_limit`); max_rim_speed: the largest |w| seen (m/s).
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
    motor_limited_steps: int = 0
    max_rim_speed: float = 0.0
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
        """Apply force(), as the motors can give it, over one control period with RK4 at physics rate; advance
        time. The report's u_applied is the force applied (N, its mean over the period when the motors
        limited it) and saturated says the gate clipped it or the motors limited it."""
        rep = self.force()
        p = self.params
        h = 1.0 / p.control_hz
        X, Xdot = integrate(self.X, self.Xdot, rep.u_applied, h, p.substeps, self._plant)
        if math.isfinite(p.rim_speed_max):
            # Under rim_speed_base at both ends of the period the motors give the full force: the clean runs
            # take this path and stay bit for bit what they were without a motor model.
            w0, w1 = self.rim_speeds(), wheel_speeds(float(X[2]), Xdot, self._plant.l)
            peak = max(float(np.max(np.abs(w0))), float(np.max(np.abs(w1))))
            if peak > p.rim_speed_base:
                X, Xdot, u_mean, limited, peak = self._integrate_motors(rep.u_applied)
                if limited:
                    self.motor_limited_steps += 1
                    rep = rep._replace(u_applied=u_mean, saturated=True)
            self.max_rim_speed = max(self.max_rim_speed, peak)
        if rep.saturated:
            self.saturated_steps += 1
        self.hold_steps += rep.holding
        if rep.cmd_stale:
            self.stale_steps += 1
            if self.first_stale_ns is None:
                self.first_stale_ns = self.t_ns
        self.X, self.Xdot = X, Xdot
        self.t_ns += p.dt_ns
        return rep

    def _integrate_motors(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, float]:
        """One control period with the motor limit taken at every physics step (the back-EMF changes within
        a period: at f_max a spinning robot gains ~1.8 m/s of rim speed in 5 ms): (X, Ẋ, mean force N,
        limited, largest |w| m/s)."""
        p, pl = self.params, self._plant
        X, Xdot, total, limited, peak = self.X, self.Xdot, np.zeros(3), False, 0.0
        h = 1.0 / p.physics_hz
        for _ in range(p.substeps):
            w = wheel_speeds(float(X[2]), Xdot, pl.l)
            peak = max(peak, float(np.max(np.abs(w))))
            f, lim = motor_limit(u, w, p.f_max, p.rim_speed_base, p.rim_speed_max)
            limited |= lim
            total += f
            X, Xdot = integrate(X, Xdot, f, h, 1, pl)
        peak = max(peak, float(np.max(np.abs(wheel_speeds(float(X[2]), Xdot, pl.l)))))
        return X, Xdot, total / p.substeps, limited, peak
