"""Plant model of the cushion robot, eq. (1) of Sun & Yu: M0 Ẍ = B(θ) u.

State X = [x, y, θ] (m, m, rad) in the world frame, Ẋ its rate (m/s, m/s, rad/s),
u = [f1, f2, f3] the wheel driving forces (N). Pure numpy/math: no I/O.

The generalised force has a structure the integrator exploits: every column of B(θ)
is the rolling direction of one wheel, (−sin φi, cos φi, l) with φi = θ + 2π(i−1)/3,
so B(θ) u = [R(θ) B(0)[:2] u, l Σ fi]. Under a zero-order hold on u the force is
therefore constant in the body frame and only rotates with θ, and the torque l Σ fi
does not depend on θ at all.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace

import numpy as np

#: Default control rate (Hz) of the computed-torque loop and of the lockstep sim tick.
CONTROL_HZ = 200
#: Default physics rate (Hz): RK4 steps per second (≥ 1 kHz, CONTROL_HZ divides it).
PHYSICS_HZ = 1000

#: Wheel angular offsets (rad) relative to θ: wheels at θ, θ + 2π/3, θ + 4π/3.
WHEEL_OFFSETS = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
_ALPHA = np.array(WHEEL_OFFSETS)
_SQRT3_2 = math.sqrt(3.0) / 2.0

#: Default per-wheel force limit (N). Above the peak wheel force measured with the
#: paper's gains on eq. (28) and the eq. (13) heading step at true loads 0–75 kg
#: (200 Hz control): corners reach 376 N (unconstrained gains, eq. 13 step) and the
#: reference's instant stop at the end of eq. (28) 557 N; 750 N leaves ≈ 35 % margin so
#: those runs never saturate. The paper gives no motor data. See services/sim/figures.py.
DEFAULT_F_MAX = 750.0


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters (Table I of the paper).

    M: robot mass (kg); m: user load (kg); l: centre-to-wheel distance (m);
    I0: robot yaw inertia (kg·m²); r0: distance from the robot centre C to the load
    centre G (m); f_max: per-wheel force limit (N), math.inf means unlimited.
    """

    M: float = 15.0
    m: float = 60.0
    l: float = 0.45
    I0: float = 0.67
    r0: float = 0.1
    f_max: float = DEFAULT_F_MAX

    def validate(self) -> PlantParams:
        """Raise ValueError (one sentence) for non-physical values; return self."""
        for name in ("M", "m", "l", "I0", "r0"):
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value):
                raise ValueError(f"plant parameter {name} must be a finite number, got {value!r}.")
        if not _is_real(self.f_max) or math.isnan(self.f_max):
            raise ValueError(f"plant parameter f_max must be a number, got {self.f_max!r}.")
        if self.M <= 0:
            raise ValueError(f"robot mass M must be > 0 kg, got {self.M}.")
        if self.m < 0:
            raise ValueError(f"load m must be >= 0 kg, got {self.m}.")
        if self.l <= 0:
            raise ValueError(f"wheel distance l must be > 0 m, got {self.l}.")
        if self.I0 <= 0:
            raise ValueError(f"robot inertia I0 must be > 0 kg·m², got {self.I0}.")
        if self.r0 < 0:
            raise ValueError(f"load offset r0 must be >= 0 m, got {self.r0}.")
        if self.f_max <= 0:
            raise ValueError(f"wheel force limit f_max must be > 0 N, got {self.f_max}.")
        return self

    def M0(self) -> np.ndarray:
        """Inertia matrix diag(M+m, M+m, I0 + m r0²) (kg, kg, kg·m²)."""
        return np.diag([self.M + self.m, self.M + self.m, self.I0 + self.m * self.r0**2])

    def with_load(self, m: float) -> PlantParams:
        """The same robot carrying load m (kg), validated."""
        return replace(self, m=float(m)).validate()


def B(theta: float, l: float) -> np.ndarray:
    """Input matrix B(θ) of eq. (1), with the paper's sign typo corrected.

    Column i is the rolling direction of wheel i at angle φi = θ + 2π(i−1)/3 plus its
    lever arm: (−sin φi, cos φi, l). The paper prints −cos(4π/3 + θ) in row 2, column 3;
    that breaks the pattern of the other two columns and gives
    det B = √3 l (½ − cos(2θ + 2π/3)), singular at θ = −90°, −30°, 90°, 150°. With
    +cos(4π/3 + θ) the determinant is 3√3/2 · l for every θ (B Bᵀ = diag(3/2, 3/2, 3l²)),
    so the controller's B⁻¹(θ) always exists. θ in rad, l in m.
    """
    phi = theta + _ALPHA
    return np.array([-np.sin(phi), np.cos(phi), np.full(3, float(l))])


def B_printed(theta: float, l: float) -> np.ndarray:
    """B(θ) exactly as printed in the paper (with the typo); kept only to document the erratum."""
    Bp = B(theta, l)
    Bp[1, 2] = -Bp[1, 2]
    return Bp


def B_inv(theta: float, l: float) -> np.ndarray:
    """Closed-form inverse of the corrected B(θ): B⁻¹ = Bᵀ diag(2/3, 2/3, 1/(3 l²)).

    Exact because the wheel directions are 120° apart: Σ sin² φi = Σ cos² φi = 3/2 and
    Σ sin φi cos φi = Σ sin φi = Σ cos φi = 0.
    """
    return B(theta, l).T * np.array([2.0 / 3.0, 2.0 / 3.0, 1.0 / (3.0 * l * l)])


def wheel_speeds(theta: float, Xdot, l: float) -> np.ndarray:
    """Rim speeds of the three wheels (m/s), what wheel encoders measure: w = B(θ)ᵀ Ẋ.

    Wheel i rolls along column i of B(θ) (force direction and lever arm), so its rim moves at
    that column dotted with Ẋ = (ẋ, ẏ, θ̇) (m/s, m/s, rad/s); the omniwheels' rollers take the rest.
    """
    return B(theta, l).T @ np.asarray(Xdot, dtype=float)


def body_velocity_from_wheels(w, l: float) -> np.ndarray:
    """Body-frame velocity (ẋ_b m/s, ẏ_b m/s, θ̇ rad/s) from wheel rim speeds w (m/s).

    B(θ) is B(0) with its force rows rotated by θ, so w = B(0)ᵀ v_body with v_body the velocity in
    the robot's frame: v_body = B(0)⁻ᵀ w, independent of θ (odometry needs no heading).
    """
    return B_inv(0.0, l).T @ np.asarray(w, dtype=float)


def saturate(u: np.ndarray, f_max: float) -> tuple[np.ndarray, bool]:
    """Clip each wheel force to [−f_max, f_max] (N); return (u_sat, any wheel clipped).

    Each wheel is clipped on its own, as a real motor driver's current limit does. That
    changes the direction of the generalised force B(θ) u (and can change the torque),
    not just its size; a controller that needs the direction preserved must scale its
    command itself before sending it.
    """
    u = np.array(u, dtype=float)
    f = u.tolist()
    if max(abs(f[0]), abs(f[1]), abs(f[2])) <= f_max:  # the common case, kept cheap for the 200 Hz loop
        return u, False
    return np.clip(u, -f_max, f_max), True


def accel(X: np.ndarray, u: np.ndarray, params: PlantParams) -> np.ndarray:
    """Ẍ = M0⁻¹ B(θ) u (m/s², m/s², rad/s²) for state X and wheel forces u (N)."""
    M0 = params.M0()
    return (B(float(X[2]), params.l) @ np.asarray(u, dtype=float)) / np.diag(M0)


def _body_force(u: np.ndarray, params: PlantParams) -> tuple[float, float, float, float, float]:
    """(Fbx, Fby, torque, 1/(M+m), 1/(I0+m r0²)): B(0) u split for the fast kernel."""
    f1, f2, f3 = u.tolist() if isinstance(u, np.ndarray) else (float(u[0]), float(u[1]), float(u[2]))
    # Columns of B(0): (0, 1, l), (−√3/2, −½, l), (√3/2, −½, l).
    fbx = _SQRT3_2 * (f3 - f2)
    fby = f1 - 0.5 * (f2 + f3)
    torque = params.l * (f1 + f2 + f3)
    return fbx, fby, torque, 1.0 / (params.M + params.m), 1.0 / (params.I0 + params.m * params.r0**2)


def _rk4_kernel(state: list[float], u: np.ndarray, h: float, n: int, params: PlantParams) -> list[float]:
    """n classic RK4 steps of size h (s) on [x, y, θ, ẋ, ẏ, θ̇] with u held constant.

    Scalar math instead of 3×3 numpy per stage: the eq28 run needs ~2.6e5 stage
    evaluations, and this keeps it ~10× cheaper. The world force is R(θ) Fb with the body
    force Fb = B(0)[:2] u constant during the hold, and θ̈ = torque / I is constant.
    """
    fbx, fby, torque, inv_mt, inv_it = _body_force(u, params)
    ath = torque * inv_it
    x, y, th, vx, vy, w = state
    cos, sin = math.cos, math.sin
    h2 = 0.5 * h
    h6 = h / 6.0
    # θ̈ is constant over the hold, so the stage rates w2 = w3 = w + (h/2)θ̈ are one value and the
    # products h2·θ̈, h·θ̈ are the same every step: computed once (the same roundings, fewer operations).
    dw2, dw = h2 * ath, h * ath
    for _ in range(n):
        c, s = cos(th), sin(th)
        ax1, ay1 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        vx2, vy2, w2 = vx + h2 * ax1, vy + h2 * ay1, w + dw2
        th2 = th + h2 * w
        c, s = cos(th2), sin(th2)
        ax2, ay2 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        vx3, vy3 = vx + h2 * ax2, vy + h2 * ay2  # w3 = w2
        th3 = th + h2 * w2
        c, s = cos(th3), sin(th3)
        ax3, ay3 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        vx4, vy4, w4 = vx + h * ax3, vy + h * ay3, w + dw
        th4 = th + h * w2
        c, s = cos(th4), sin(th4)
        ax4, ay4 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        x += h6 * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4)
        y += h6 * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4)
        th += h6 * (w + 2.0 * w2 + 2.0 * w2 + w4)
        vx += h6 * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4)
        vy += h6 * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4)
        w = w4  # w + h·θ̈: RK4's weighted sum of a constant θ̈ is exact here
    return [x, y, th, vx, vy, w]


def rk4_step(
    X: np.ndarray, Xdot: np.ndarray, u: np.ndarray, dt: float, params: PlantParams
) -> tuple[np.ndarray, np.ndarray]:
    """One RK4 step of dt (s) of eq. (1) with u (N) held constant (zero-order hold)."""
    return integrate(X, Xdot, u, dt, 1, params)


def integrate(
    X: np.ndarray,
    Xdot: np.ndarray,
    u: np.ndarray,
    dt_ctrl: float,
    substeps: int,
    params: PlantParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance one control period dt_ctrl (s) in `substeps` RK4 steps, u (N) held constant.

    Defaults elsewhere: dt_ctrl = 1/CONTROL_HZ, substeps = PHYSICS_HZ // CONTROL_HZ. θ is
    not wrapped (the plant angle is continuous; wrapping is the controller's business).
    """
    out = integrate_f(_floats3(X) + _floats3(Xdot), u, dt_ctrl, substeps, params)
    return np.array(out[:3]), np.array(out[3:])


def _floats3(v) -> list[float]:
    if isinstance(v, np.ndarray) and v.ndim == 1 and v.dtype.kind == "f":
        return v.tolist()[:3]
    return [float(v[0]), float(v[1]), float(v[2])]


def integrate_f(state: list[float], u, dt_ctrl: float, substeps: int, params: PlantParams) -> list[float]:
    """`integrate` on Python floats: state [x, y, θ, ẋ, ẏ, θ̇] in, the same after dt_ctrl (s) out.

    The simulators keep the plant state as floats between ticks; this skips the two arrays
    `integrate` builds (the same kernel, so the same bits).
    """
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}.")
    if not (dt_ctrl > 0 and math.isfinite(dt_ctrl)):
        raise ValueError(f"dt_ctrl must be a positive finite time in s, got {dt_ctrl}.")
    return _rk4_kernel(state, u, dt_ctrl / substeps, substeps, params)
