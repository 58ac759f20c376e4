"""Computed-torque controller of eq. (6) and the controller's pure state machine.

u = B⁻¹(θ) M0 [Ẍd + Kp e1 + Kd e2], e1 = X − Xd (θ component wrapped), e2 = Ẋ − Ẋd.
On the exact model this gives the error dynamics of eq. (7), ë1 = Kd ė1 + Kp e1, which
are stable for negative diagonal Kp, Kd. The controller only knows a nominal M0 (load
m_nom); with a true load m the loop becomes ë1 = b (Kd ė1 + Kp e1) + (b − 1) Ẍd per axis,
b = M0,nom / M0,true > 0, still decoupled because B(θ) is inverted exactly.

Units: positions m, angles rad, times s (stamps in integer ns), forces N.
Pure numpy/math: no I/O, no bus; the controller node wraps `step`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Literal

import numpy as np

from services.common.gains import PAPER_SAFE, Gains
from services.common.model import DEFAULT_F_MAX, WHEEL_OFFSETS, PlantParams
from services.common.reference import RefSample, reference_at, wrap_angle

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_ALPHA = np.array(WHEEL_OFFSETS)
_A0, _A1, _A2 = (float(a) for a in WHEEL_OFFSETS)
_TWO_THIRDS = 2.0 / 3.0


def _is_positive_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) and v > 0

#: Largest wheel force (N) a WheelForces message carries (the schema's `Newtons` bound).
SCHEMA_F_MAX = 1e6

Mode = Literal["track", "stop_stale_ref", "stop_stale_state", "stop_estop", "idle"]
MODES: tuple[str, ...] = ("track", "stop_stale_ref", "stop_stale_state", "stop_estop", "idle")


def _generalised_to_wheels(F: np.ndarray, theta: float, l: float) -> np.ndarray:
    """u = B⁻¹(θ) F with B⁻¹ = Bᵀ diag(2/3, 2/3, 1/(3l²)) (see services.common.model.B_inv)."""
    f0, f1, f2 = F.tolist() if isinstance(F, np.ndarray) else (float(F[0]), float(F[1]), float(F[2]))
    return np.array(_wheels_f(f0, f1, f2, float(theta), l))


def _wheels_f(f0: float, f1: float, f2: float, theta: float, l: float) -> list[float]:
    """`_generalised_to_wheels` on Python floats: (2/3)(−sin φi F0 + cos φi F1) + F2/(3l), φi = θ + αi.

    Why scalars: numpy's per-call overhead dominates 3-element arithmetic at 200 Hz. The same
    operations in the same order as the array form (math.sin/cos equal numpy's float64 ones on
    this build: tests/unit/test_controller_fast_path.py holds the two paths bit for bit).
    """
    sin, cos = math.sin, math.cos
    p0, p1, p2 = theta + _A0, theta + _A1, theta + _A2
    t = f2 / (3.0 * l)
    return [_TWO_THIRDS * (-sin(p0) * f0 + cos(p0) * f1) + t,
            _TWO_THIRDS * (-sin(p1) * f0 + cos(p1) * f1) + t,
            _TWO_THIRDS * (-sin(p2) * f0 + cos(p2) * f1) + t]


def computed_torque(
    X: np.ndarray,
    Xdot: np.ndarray,
    Xd: np.ndarray,
    Xd_dot: np.ndarray,
    Xd_ddot: np.ndarray,
    gains: Gains,
    M0_nom: np.ndarray,
    l: float,
) -> np.ndarray:
    """Wheel forces u (N) of eq. (6): B⁻¹(θ) M0 [Ẍd + Kp e1 + Kd e2].

    e1 = X − Xd with the θ component wrapped to (−π, π] (so a reference at θd = π − ε
    and a robot at −π + ε are 2ε apart, not 2π − 2ε); e2 = Ẋ − Ẋd. M0_nom is the
    controller's nominal 3×3 inertia matrix, l the wheel distance (m).
    """
    X = np.asarray(X, dtype=float)
    e1 = X - np.asarray(Xd, dtype=float)
    e1[2] = wrap_angle(float(e1[2]))
    e2 = np.asarray(Xdot, dtype=float) - np.asarray(Xd_dot, dtype=float)
    acc = np.asarray(Xd_ddot, dtype=float) + gains.kp_vec * e1 + gains.kd_vec * e2
    return _generalised_to_wheels(np.asarray(M0_nom, dtype=float) @ acc, float(X[2]), l)


def _torque_f(
    x: float, y: float, th: float, vx: float, vy: float, w: float,
    xd: tuple[float, float, float], xv: tuple[float, float, float], xa: tuple[float, float, float],
    kp: list[float], kd: list[float], m0: tuple[float, float, float], l: float,
) -> list[float] | None:
    """`computed_torque` on Python floats for a diagonal M0 = diag(m0); None if the acceleration is not finite.

    The same operations in the same order as the array form: e1 = X − Xd (θ wrapped),
    e2 = Ẋ − Ẋd, acc = (Ẍd + kp e1) + kd e2, F = M0 acc, u = B⁻¹(θ) F. M0 acc for a diagonal
    M0 is m0·acc exactly (the off-diagonal products are exact zeros, so numpy's matmul gives
    the same bits in any order, with FMA or not); `+ 0.0` maps −0 to +0 as that sum does.
    A non-finite acceleration (0·inf = NaN in the matmul) is left to the array form.
    """
    e0, e1_, e2_ = x - xd[0], y - xd[1], th - xd[2]
    r = math.remainder(e2_, _TWO_PI)  # wrap_angle on a float
    e2_ = r + _TWO_PI if r <= -_PI else r
    a0 = xa[0] + kp[0] * e0 + kd[0] * (vx - xv[0])
    a1 = xa[1] + kp[1] * e1_ + kd[1] * (vy - xv[1])
    a2 = xa[2] + kp[2] * e2_ + kd[2] * (w - xv[2])
    if not math.isfinite(a0 + a1 + a2):
        return None
    return _wheels_f(m0[0] * a0 + 0.0, m0[1] * a1 + 0.0, m0[2] * a2 + 0.0, th, l)


def clip_wheels(u: np.ndarray, f_max: float) -> tuple[np.ndarray, bool]:
    """Clip each wheel force to [−f_max, f_max] (N), as the plant's drivers do; return (u, clipped).

    Why per wheel and not a uniform scaling of the vector: it is exactly what the plant does
    (`services.common.model.saturate`) at the same limit, and clipping twice at the same limit is
    clipping once. So on a plant whose f_max is at most the controller's the realised force is
    bit-identical to what an unclipped command would have produced: no run that stays under
    f_max, and no run the plant already saturates, changes (eq. 28 with the paper's safe gains
    peaks at 557 N, under the default 750 N). Scaling would keep the direction of B(θ) u, but
    only by changing the realised force of runs the plant saturates anyway. The controlled stop
    does scale (`controlled_stop`), because its monotone-|θ̇| argument needs the torque's sign.
    A non-finite component (only reachable through gains so large that the arithmetic overflows)
    becomes ±f_max for ±inf and 0 for NaN, so the command is always finite.
    """
    u = np.asarray(u, dtype=float)
    f1, f2, f3 = abs(float(u[0])), abs(float(u[1])), abs(float(u[2]))
    if max(f1, f2, f3) <= f_max:  # the common case (NaN compares False: handled below)
        return u, False
    u = np.nan_to_num(u, nan=0.0, posinf=f_max, neginf=-f_max)
    return np.clip(u, -f_max, f_max), True


@dataclass(frozen=True)
class StopParams:
    """Controlled-stop law: per axis Ẍ = −Ẋ/τ, limited in size.

    tau_s: time constant (s), must exceed the control period (and b·period for a load
    mismatch b = M0,nom/M0,true; b < 1.9 over 0–75 kg); acc_lin_max: limit on the norm of
    the linear deceleration (m/s²); acc_ang_max: limit on |θ̈| (rad/s²).
    """

    tau_s: float = 0.5
    acc_lin_max: float = 1.0
    acc_ang_max: float = 1.0

    def validate(self) -> StopParams:
        for name in ("tau_s", "acc_lin_max", "acc_ang_max"):
            v = getattr(self, name)
            if not _is_positive_real(v):
                raise ValueError(f"stop parameter {name} must be a finite number > 0, got {v!r}.")
        return self


def controlled_stop_accel(Xdot: np.ndarray, params: StopParams | ControllerParams) -> np.ndarray:
    """Commanded deceleration (m/s², m/s², rad/s²) that brings the robot to rest.

    Linear: a = −v/τ, its norm limited to acc_lin_max (scaling keeps it anti-parallel to
    v, so the path does not curve while braking). Angular: θ̈ = −clip(θ̇/τ, ±acc_ang_max).

    Why |θ̇| never increases: θ̈cmd has the sign opposite to θ̇ and size
    min(|θ̇|/τ, acc_ang_max) ≤ |θ̇|/τ. The torque row of B is (l, l, l), independent of θ,
    so under a zero-order hold over a period h the realised θ̈ = b θ̈cmd is constant
    (b = M0,nom/M0,true > 0). Then θ̇(t) moves linearly towards 0 and
    |θ̇(kh + s)| = |θ̇k| − s b min(|θ̇k|/τ, acc_ang_max) ≥ |θ̇k| (1 − b h/τ) ≥ 0 for s ≤ h,
    i.e. |θ̇| is non-increasing and never changes sign while b h ≤ τ. (Independent wheel
    clipping could alter the torque; the default limits keep wheel forces ~50 N.)
    """
    stop = params.stop if isinstance(params, ControllerParams) else params
    v = np.asarray(Xdot, dtype=float)
    tau = stop.tau_s
    a_lin = -v[:2] / tau
    n = math.hypot(float(a_lin[0]), float(a_lin[1]))
    if n > stop.acc_lin_max:
        a_lin = a_lin * (stop.acc_lin_max / n)
    a_ang = -min(max(float(v[2]) / tau, -stop.acc_ang_max), stop.acc_ang_max)
    return np.array([a_lin[0], a_lin[1], a_ang])


def controlled_stop(
    X: np.ndarray,
    Xdot: np.ndarray,
    M0_nom: np.ndarray,
    l: float,
    params: StopParams | ControllerParams,
    f_max: float | None = None,
) -> np.ndarray:
    """Wheel forces u = B⁻¹(θ) M0 Ẍcmd (N) realising `controlled_stop_accel`.

    If f_max (N) is given, u is scaled uniformly so max |fi| ≤ f_max: scaling (not
    clipping) keeps the sign of the torque, hence the monotonicity argument above.
    """
    acc = controlled_stop_accel(Xdot, params)
    u = _generalised_to_wheels(np.asarray(M0_nom, dtype=float) @ acc, float(np.asarray(X)[2]), l)
    if f_max is not None:
        peak = float(np.max(np.abs(u)))
        if peak > f_max:
            u = u * (f_max / peak)
    return u


@dataclass(frozen=True)
class ControllerParams:
    """Controller configuration.

    gains: Kp, Kd; m_nom: load (kg) the controller assumes, its only model of M0;
    ref_timeout_s: grace (s) after the reference's promised next sample (or its stamp
    when no promise) before it counts stale; state_timeout_s: the node's deadline (s)
    for a fresh plant state in wall-clock mode; stop: the controlled-stop law.
    f_max: per-wheel force limit (N) of the nominal plant; every command is clipped to ±f_max
    (`clip_wheels`), so no gains can make the controller send a force the plant cannot
    apply or the WheelForces schema rejects (at most 1e6 N).
    ref_horizon_s: how far (s) a reference's stamp may lie ahead of the controller's clock
    (the tick it is answering), and its promised next sample ahead of its own stamp; beyond
    that it is rejected (`accept_reference`), so one sample stamped in the far future cannot
    become "the newest" and shadow the genuine stream. Default 0.25 s: 5 periods of a 20 Hz
    source (the Reference message's minimum rate); it must exceed the source's period (plus, on
    the wall clock, any skew between the source's clock and the state publisher's).
    resume_rate (rad/s), resume_speed (m/s), resume_min_s (s): when tracking resumes after a
    stop (e-stop reset, stale reference or state), the reference has usually moved on while the
    robot stood still; the controller re-anchors (see `Anchor`) so that closing that gap adds
    at most resume_rate to the planned |θ̇_d| and resume_speed to the planned speed.
    load_range (kg): the true loads received gains must be certified for until a `control/load`
    report narrows them (services/gains/verify.py; presets are not checked).
    """

    gains: Gains = PAPER_SAFE
    m_nom: float = 60.0
    ref_timeout_s: float = 0.1
    state_timeout_s: float = 0.05
    stop: StopParams = field(default_factory=StopParams)
    resume_rate: float = 0.2
    resume_speed: float = 0.25
    resume_min_s: float = 0.5
    f_max: float = DEFAULT_F_MAX
    ref_horizon_s: float = 0.25
    load_range: tuple[float, float] = (0.0, 75.0)  # the gain manager's default interval

    def validate(self) -> ControllerParams:
        self.gains.validate()
        self.stop.validate()
        lr = tuple(self.load_range)
        if not (len(lr) == 2 and all(isinstance(v, numbers.Real) and math.isfinite(v) for v in lr)
                and 0 <= lr[0] <= lr[1] <= 1e4):
            raise ValueError(f"controller load_range must be [lo, hi] kg with 0 <= lo <= hi <= 1e4, got "
                             f"{self.load_range!r}.")
        if not (_is_positive_real(self.f_max) and self.f_max <= SCHEMA_F_MAX):
            raise ValueError(f"controller f_max must be a finite force in (0, {SCHEMA_F_MAX:g}] N, got {self.f_max!r}.")
        self.nominal_plant  # noqa: B018 - builds and validates the nominal plant
        for name in ("ref_timeout_s", "state_timeout_s", "ref_horizon_s"):
            v = getattr(self, name)
            if not _is_positive_real(v):
                raise ValueError(f"controller {name} must be a finite number of seconds > 0, got {v!r}.")
        return self

    @cached_property
    def nominal_plant(self) -> PlantParams:
        """PlantParams with the nominal load and f_max: what the controller believes it drives."""
        return PlantParams(m=float(self.m_nom), f_max=float(self.f_max)).validate()

    @cached_property
    def ref_timeout_ns(self) -> int:
        """ref_timeout_s in ns, as `ref_deadline_ns` rounds it."""
        return int(round(self.ref_timeout_s * 1e9))

    @cached_property
    def ref_horizon_ns(self) -> int:
        """ref_horizon_s in ns."""
        return int(round(self.ref_horizon_s * 1e9))

    @cached_property
    def M0_nom(self) -> np.ndarray:
        """Nominal inertia matrix (kg, kg, kg·m²), read-only."""
        M0 = self.nominal_plant.M0()
        M0.setflags(write=False)
        return M0

    @cached_property
    def m0_diag(self) -> tuple[float, float, float] | None:
        """The diagonal of M0_nom as floats (kg, kg, kg·m²) if M0_nom is diagonal (it always is), else None."""
        M0 = self.M0_nom
        off = M0 - np.diag(np.diag(M0))
        return tuple(float(v) for v in np.diag(M0)) if not np.any(off) else None

    @property
    def l(self) -> float:  # noqa: E743 - the paper's name for the wheel distance (m)
        """Wheel distance l (m) of the nominal plant."""
        return self.nominal_plant.l


def ref_deadline_ns(ref: RefSample, ref_timeout_s: float) -> int:
    """Last stamp (ns) at which `ref` still counts fresh."""
    base = ref.next_ns if ref.next_ns else ref.stamp_ns
    return base + int(round(ref_timeout_s * 1e9))


def reference_beyond_horizon(ref: RefSample, t_now_ns: int | None, params: ControllerParams) -> bool:
    """True if `ref` cannot be genuine for a controller whose clock reads t_now_ns (ns).

    Its stamp lies more than ref_horizon_s ahead of t_now_ns (None: no clock yet, the stamp
    is not judged), or it promises its next sample more than ref_horizon_s after its own stamp
    (such a promise would keep it fresh, and in sim lockstep stop the waiting, for that long).
    """
    h = params.ref_horizon_ns
    if ref.next_ns and ref.next_ns > ref.stamp_ns + h:
        return True
    return t_now_ns is not None and ref.stamp_ns > int(t_now_ns) + h


def accept_reference(held: RefSample | None, new: RefSample, t_now_ns: int | None, params: ControllerParams,
                     reject: Callable[[str, str], None] | None = None) -> bool:
    """The newest-reference rule: should `new` replace `held`, on a controller clock at t_now_ns (ns)?

    A sample beyond the horizon (`reference_beyond_horizon`) is refused, and reported through
    `reject(key, reason)` if given (the node passes its diag counter; the rule itself is pure).
    Otherwise `new` replaces nothing held, a held sample that is itself beyond the horizon
    (taken before the controller had a clock), or an older one. Equal or older stamps are
    dropped silently: duplicates and reordering are not faults. t_now_ns is the controller's
    last tick (`ControllerState.est_ns`), None before the first.
    """
    if reference_beyond_horizon(new, t_now_ns, params):
        if reject is not None:
            now = "no clock yet" if t_now_ns is None else f"{int(t_now_ns) / 1e9:.3f} s"
            reject("plan/reference", f"reference stamped {new.stamp_ns / 1e9:.3f} s (next {new.next_ns / 1e9:.3f} s) "
                   f"is beyond the {params.ref_horizon_s:g} s horizon of the controller's clock ({now})")
        return False
    return held is None or reference_beyond_horizon(held, t_now_ns, params) or new.stamp_ns > held.stamp_ns


RESUME_FROM = ("stop_estop", "stop_stale_ref", "stop_stale_state")
"""Modes after which tracking re-anchors. Not "idle": the start is what the gains' certificate
covers (an initial error within its set), and re-anchoring would change those error dynamics."""


@dataclass(frozen=True, eq=False)
class Anchor:
    """A re-anchoring of the reference on resuming: Xd_eff = Xd + off(t), off fading from the gap to 0.

    Why: after a stop the reference has moved on (an e-stop does not stop the planner), and
    tracking it at once is a step response: 0.58–0.76 rad/s with the paper's safe gains.
    off(t) = p0 h00(τ) + v0 T h10(τ), τ = (t − t0)/T, cubic Hermite: off(t0) = p0 = X − Xd and
    off'(t0) = v0 = Ẋ − Ẋd (no jump in error or error rate), off = off' = 0 at τ = 1.
    |off'| ≤ 1.5|p0|/T + |v0|, and v0 is the robot's own motion relative to the reference, so
    T = max(resume_min_s, 1.5|p0_θ|/resume_rate, 1.5|p0_xy|/resume_speed) keeps the added rate
    within those budgets.
    """

    t0_ns: int
    T_ns: int
    p0: np.ndarray
    v0: np.ndarray

    @staticmethod
    def make(t_ns: int, e1: np.ndarray, e2: np.ndarray, params: ControllerParams) -> Anchor:
        T = max(params.resume_min_s, 1.5 * abs(float(e1[2])) / params.resume_rate,
                1.5 * math.hypot(float(e1[0]), float(e1[1])) / params.resume_speed)
        return Anchor(int(t_ns), int(round(T * 1e9)), np.asarray(e1, dtype=float).copy(),
                      np.asarray(e2, dtype=float).copy())

    def offset(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(off, off', off'') at t_ns, or None once the anchor has faded out."""
        T = self.T_ns / 1e9
        tau = (int(t_ns) - self.t0_ns) / self.T_ns
        if tau >= 1.0:
            return None
        tau = max(0.0, tau)
        h00, h10 = 2 * tau**3 - 3 * tau**2 + 1, tau**3 - 2 * tau**2 + tau
        d00, d10 = (6 * tau**2 - 6 * tau) / T, 3 * tau**2 - 4 * tau + 1
        dd00, dd10 = (12 * tau - 6) / T**2, (6 * tau - 4) / T
        p0, v0 = self.p0, self.v0
        return p0 * h00 + v0 * T * h10, p0 * d00 + v0 * d10, p0 * dd00 + v0 * dd10


@dataclass(frozen=True, eq=False)
class ControllerState:
    """Everything the controller remembers between ticks (immutable; `step` returns a new one).

    mode: the mode of the last tick; last_ref: newest reference received;
    estop_latched: e-stop seen and not yet reset; stale_ref_stamp_ns: stamp of the reference
    that went stale (tracking resumes only with a newer one); last_state_ns: stamp of the
    last measured state; est_*: last state (measured, or dead-reckoned while state is stale).
    Counters: steps, track_steps, stop_steps, refs_received, refs_ignored (older than the
    newest), refs_rejected_future (distinct samples beyond the horizon, `accept_reference`;
    rejected_ref is the last of them), stale_ref_events, estop_events, stale_state_steps,
    clipped_steps (ticks whose command `clip_wheels` limited to ±f_max).
    """

    mode: str = "idle"
    last_ref: RefSample | None = None
    estop_latched: bool = False
    stale_ref_stamp_ns: int | None = None
    last_state_ns: int | None = None
    est_ns: int | None = None
    est_X: np.ndarray | None = None
    est_Xdot: np.ndarray | None = None
    steps: int = 0
    track_steps: int = 0
    stop_steps: int = 0
    refs_received: int = 0
    refs_ignored: int = 0
    refs_rejected_future: int = 0
    rejected_ref: RefSample | None = None
    stale_ref_events: int = 0
    estop_events: int = 0
    stale_state_steps: int = 0
    gains: Gains | None = None
    gains_from: Gains | None = None
    blend_t0_ns: int = 0
    blend_ns: int = 0
    gain_switches: int = 0
    anchor: Anchor | None = None
    clipped_steps: int = 0


def effective_gains(state: ControllerState, t_ns: int, params: ControllerParams) -> Gains:
    """The gains in force at t_ns: during a switch, a linear blend from the old to the new set.

    Why a blend: switching Kp, Kd at once steps the force by B⁻¹M0 (ΔKp e1 + ΔKd e2), a bump
    the user feels whenever the tracking error is not zero. Blending over T makes that a ramp:
    between two ticks dt apart the gain term moves by at most
    ‖B⁻¹M0‖∞ (|ΔKp|·|e1| + |ΔKd|·|e2|) dt/T (per wheel, N), on top of the ordinary change of
    the tracking force (`gain_bump_bound` gives that figure).
    """
    new = state.gains or params.gains
    if state.gains_from is None or state.blend_ns <= 0 or t_ns >= state.blend_t0_ns + state.blend_ns:
        return new
    w = min(1.0, max(0.0, (int(t_ns) - state.blend_t0_ns) / state.blend_ns))
    old = state.gains_from
    kp = tuple(float(o + w * (n - o)) for o, n in zip(old.kp, new.kp, strict=True))
    kd = tuple(float(o + w * (n - o)) for o, n in zip(old.kd, new.kd, strict=True))
    return Gains(kp=kp, kd=kd, source=f"blend {w:.2f} of {new.source}")


def switch_gains(state: ControllerState, new: Gains, t_ns: int, params: ControllerParams,
                 blend_s: float = 0.5) -> ControllerState:
    """Adopt `new` gains from t_ns, blended from the gains in force over `blend_s` seconds."""
    new.validate()
    if not (math.isfinite(blend_s) and blend_s >= 0):
        raise ValueError(f"gain blend time must be a finite number of seconds >= 0, got {blend_s!r}.")
    current = effective_gains(state, t_ns, params)
    return replace(state, gains=new, gains_from=current, blend_t0_ns=int(t_ns), blend_ns=int(round(blend_s * 1e9)),
                   gain_switches=state.gain_switches + 1)


def gain_bump_bound(old: Gains, new: Gains, e1, e2, M0_nom, l: float, dt_s: float, blend_s: float) -> float:
    """Bound (N, per wheel) on the per-tick force change a blended switch adds, for errors e1, e2.

    The gain term's generalised force moves by F = M0 (ΔKp e1 + ΔKd e2)·dt/T per tick; wheel i
    gets u_i = (2/3)(−sin φ_i F_x + cos φ_i F_y) + F_θ/(3l) (B⁻¹ = Bᵀ diag(2/3, 2/3, 1/(3l²))),
    so |u_i| ≤ (2/3)·hypot(F_x, F_y) + |F_θ|/(3l) for every θ.
    """
    m = np.diag(np.asarray(M0_nom, dtype=float))
    dkp = np.abs(np.asarray(new.kp) - np.asarray(old.kp))
    dkd = np.abs(np.asarray(new.kd) - np.asarray(old.kd))
    e1 = np.abs(np.asarray(e1, dtype=float))
    e2 = np.abs(np.asarray(e2, dtype=float))
    dacc = dkp * e1 + dkd * e2
    frac = dt_s / blend_s if blend_s > 0 else 1.0
    return float((2.0 / 3.0) * math.hypot(m[0] * dacc[0], m[1] * dacc[1]) + m[2] * dacc[2] / (3.0 * l)) * frac


def reset_estop(state: ControllerState) -> ControllerState:
    """Explicit operator reset: clear the latched e-stop (it re-latches if still engaged)."""
    return replace(state, estop_latched=False)


def state_is_stale(state: ControllerState, t_ns: int, params: ControllerParams) -> bool:
    """True when no plant state arrived within state_timeout_s before t_ns (wall-clock mode)."""
    if state.last_state_ns is None:
        return True
    return int(t_ns) > state.last_state_ns + int(round(params.state_timeout_s * 1e9))


def _latch_estop(state: ControllerState, estop_engaged: bool) -> tuple[bool, int]:
    if estop_engaged and not state.estop_latched:
        return True, state.estop_events + 1
    return state.estop_latched, state.estop_events


def _ref_floats(ref: RefSample) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """(Xd, Ẋd, Ẍd) of `ref` as tuples of Python floats (RefSample keeps them; duck-typed samples are converted)."""
    f = getattr(ref, "floats", None)
    if f is None:
        f = (tuple(np.asarray(ref.Xd, dtype=float).tolist()), tuple(np.asarray(ref.Xd_dot, dtype=float).tolist()),
             tuple(np.asarray(ref.Xd_ddot, dtype=float).tolist()))
    return f


def step(
    state: ControllerState,
    t_ns: int,
    X: np.ndarray,
    Xdot: np.ndarray,
    ref: RefSample | None,
    estop_engaged: bool,
    params: ControllerParams,
) -> tuple[ControllerState, np.ndarray, str]:
    """One control tick at t_ns with a fresh measured state (X, Ẋ); returns (state, u, mode).

    ref is the newest reference the node holds (None = none yet); an older stamp than one
    already seen is ignored (counted), and one beyond ref_horizon_s of t_ns is rejected
    (counted once per sample) and never becomes the newest (`accept_reference`). The command
    is clipped to ±f_max per wheel (`clip_wheels`, counted in clipped_steps). Mode, by priority:
    - "stop_estop": an e-stop was seen; latched until `reset_estop`;
    - "idle": no reference yet, or the source asks "stop": brake with the stop law
      (a moving robot is braked; at rest that is zero force);
    - "stop_stale_ref": t > (next_ns or stamp) + ref_timeout; latched until a reference
      with a newer stamp arrives (and is itself fresh), then tracking resumes;
    - "track": eq. (6) on the reference evaluated at t by `reference_at` ("arrived" and
      "hold" are tracked too: they hold a pose with zero velocity).
    """
    t_ns = int(t_ns)
    X = np.array(X, dtype=float)  # copies: kept in the new state as est_X / est_Xdot
    Xdot = np.array(Xdot, dtype=float)
    last_ref, received, ignored = state.last_ref, state.refs_received, state.refs_ignored
    rejected, rejected_ref = state.refs_rejected_future, state.rejected_ref
    if ref is not None and ref is not last_ref and ref is not rejected_ref:
        if reference_beyond_horizon(ref, t_ns, params):
            rejected, rejected_ref = rejected + 1, ref
        elif accept_reference(last_ref, ref, t_ns, params):
            last_ref, received = ref, received + 1
        elif ref.stamp_ns < last_ref.stamp_ns:
            ignored += 1
    estop_latched, estop_events = _latch_estop(state, estop_engaged)
    stale_stamp, stale_events = state.stale_ref_stamp_ns, state.stale_ref_events

    if estop_latched:
        mode = "stop_estop"
    elif last_ref is None:
        mode = "idle"
    elif t_ns > (last_ref.next_ns or last_ref.stamp_ns) + params.ref_timeout_ns:  # `ref_deadline_ns`
        if stale_stamp is None or last_ref.stamp_ns > stale_stamp:
            stale_events += 1
        stale_stamp, mode = last_ref.stamp_ns, "stop_stale_ref"
    elif stale_stamp is not None and last_ref.stamp_ns <= stale_stamp:
        mode = "stop_stale_ref"  # same reference that went stale (e.g. wall clock stepped back)
    else:
        stale_stamp = None
        mode = "idle" if last_ref.mode == "stop" else "track"

    anchor = state.anchor
    u = None
    if mode == "track" and anchor is None and state.mode not in RESUME_FROM and params.m0_diag is not None:
        # The common tick: `reference_at` and `computed_torque` on Python floats (`_torque_f`),
        # the same operations in the same order, so the same bits without ~20 tiny arrays.
        xd, xv, xa = _ref_floats(last_ref)
        d = (t_ns - last_ref.stamp_ns) / 1e9
        dd = d * d
        xd = (xd[0] + xv[0] * d + 0.5 * xa[0] * dd, xd[1] + xv[1] * d + 0.5 * xa[1] * dd,
              xd[2] + xv[2] * d + 0.5 * xa[2] * dd)
        xv = (xv[0] + xa[0] * d, xv[1] + xa[1] * d, xv[2] + xa[2] * d)
        g = effective_gains(state, t_ns, params)
        x, y, th = X.tolist()
        vx, vy, w = Xdot.tolist()
        ul = _torque_f(x, y, th, vx, vy, w, xd, xv, xa, g.kp_vec.tolist(), g.kd_vec.tolist(), params.m0_diag,
                       params.l)
        if ul is not None:
            u0, u1, u2 = ul
            if max(abs(u0), abs(u1), abs(u2)) <= params.f_max:  # `clip_wheels`' common case
                u, clipped = np.array(ul), False
            else:
                u, clipped = clip_wheels(np.array(ul), params.f_max)
    if u is None and mode == "track":  # resuming, re-anchored, or a non-diagonal M0: the array form
        Xd, Xd_dot, Xd_ddot = reference_at(last_ref, t_ns)
        if state.mode in RESUME_FROM:  # resuming: close the gap gently instead of with a step response
            e1 = X - Xd
            e1[2] = wrap_angle(float(e1[2]))
            anchor = Anchor.make(t_ns, e1, Xdot - Xd_dot, params)
        off = anchor.offset(t_ns) if anchor is not None else None
        if off is None:
            anchor = None
        else:
            Xd, Xd_dot, Xd_ddot = Xd + off[0], Xd_dot + off[1], Xd_ddot + off[2]
        u = computed_torque(X, Xdot, Xd, Xd_dot, Xd_ddot, effective_gains(state, t_ns, params), params.M0_nom,
                            params.l)
        u, clipped = clip_wheels(u, params.f_max)
    elif u is None:
        anchor = None
        u = controlled_stop(X, Xdot, params.M0_nom, params.l, params.stop, params.f_max)
        u, clipped = clip_wheels(u, params.f_max)

    # Every field changes or is carried: the new state is the old one's field dict with the
    # changed fields set (a frozen dataclass's __init__ sets its 25 fields one object.__setattr__
    # at a time: several µs a tick; test_step_state_is_the_constructor_state holds the fields).
    d = state.__dict__.copy()
    d["mode"] = mode
    d["last_ref"] = last_ref
    d["estop_latched"] = estop_latched
    d["stale_ref_stamp_ns"] = stale_stamp
    d["last_state_ns"] = t_ns
    d["est_ns"] = t_ns
    d["est_X"] = X
    d["est_Xdot"] = Xdot
    d["steps"] = state.steps + 1
    d["track_steps"] = state.track_steps + (mode == "track")
    d["stop_steps"] = state.stop_steps + (mode != "track")
    d["refs_received"] = received
    d["refs_ignored"] = ignored
    d["refs_rejected_future"] = rejected
    d["rejected_ref"] = rejected_ref
    d["stale_ref_events"] = stale_events
    d["estop_events"] = estop_events
    d["anchor"] = anchor
    d["clipped_steps"] = state.clipped_steps + clipped
    new = object.__new__(ControllerState)
    object.__setattr__(new, "__dict__", d)
    return new, u, mode


def _dead_reckon(
    X: np.ndarray, Xdot: np.ndarray, dt_s: float, stop: StopParams, h_max: float = 0.005
) -> tuple[np.ndarray, np.ndarray]:
    """Propagate (X, Ẋ) for dt_s under the nominal model driven by the stop law.

    Exact per sub-step (constant acceleration, sub-steps ≤ h_max s), matching a control
    loop that holds each stop command for one period.
    """
    X, Xdot = X.copy(), Xdot.copy()
    n = max(1, math.ceil(dt_s / h_max)) if dt_s > 0 else 0
    for _ in range(n):
        h = dt_s / n
        a = controlled_stop_accel(Xdot, stop)
        X = X + Xdot * h + 0.5 * a * h * h
        Xdot = Xdot + a * h
    return X, Xdot


def stale_state_step(
    state: ControllerState, t_ns: int, estop_engaged: bool, params: ControllerParams
) -> tuple[ControllerState, np.ndarray, str]:
    """Control tick when the node has no fresh plant state (wall-clock mode only).

    The last state is dead-reckoned from its time to t_ns assuming the previous stop
    commands were realised on the nominal model, and the stop law is applied to that
    estimate: the command keeps braking in the right direction instead of freezing the
    last (possibly tracking) force. On the true plant the realised θ̈ is b θ̈cmd with
    b = M0,nom/M0,true ∈ (0, 2) over 0–75 kg, so |θ̇| cannot exceed its value when state
    was lost (it may undershoot to at most −(b − 1)|θ̇0|). Mode "stop_stale_state", or
    "stop_estop" if an e-stop is latched. With no state ever received the force is zero.
    """
    t_ns = int(t_ns)
    estop_latched, estop_events = _latch_estop(state, estop_engaged)
    mode = "stop_estop" if estop_latched else "stop_stale_state"
    if state.est_X is None or state.est_Xdot is None or state.est_ns is None:
        u = np.zeros(3)
        est_X, est_Xdot, est_ns = None, None, state.est_ns
    else:
        dt_s = max(0, t_ns - state.est_ns) * 1e-9
        est_X, est_Xdot = _dead_reckon(state.est_X, state.est_Xdot, dt_s, params.stop)
        est_ns = max(t_ns, state.est_ns)
        u = controlled_stop(est_X, est_Xdot, params.M0_nom, params.l, params.stop, params.f_max)
    u, clipped = clip_wheels(u, params.f_max)
    new = replace(
        state,
        mode=mode,
        estop_latched=estop_latched,
        estop_events=estop_events,
        est_ns=est_ns,
        est_X=est_X,
        est_Xdot=est_Xdot,
        steps=state.steps + 1,
        stop_steps=state.stop_steps + 1,
        stale_state_steps=state.stale_state_steps + 1,
        clipped_steps=state.clipped_steps + clipped,
    )
    return new, u, mode
