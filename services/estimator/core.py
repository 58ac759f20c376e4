"""Planar Kalman filter for the cushion robot: X = [x, y, θ], Ẋ at control rate, fed by delayed camera poses.

State s = [x, y, θ, ẋ, ẏ, θ̇] (m, m, rad, m/s, m/s, rad/s) in the world frame; θ is continuous (not wrapped),
like the plant's, so the controller sees no jump when the robot turns past ±π.

Prediction (`Estimator.predict`), at control rate, one of:
- ``forces=u`` (N): the nominal plant of eq. (1), Ẍ = M0⁻¹ B(θ) u (services.common.model), an EKF linearised in θ
  (∂Ẍ/∂θ = M0⁻¹ ∂B/∂θ u enters the transition Jacobian);
- ``accel=a`` (m/s², m/s², rad/s²): a known generalised acceleration in the world frame (linear KF);
- neither: constant velocity (a = 0).
The input is held (zero-order hold) over the interval that ends at the predict time. Model error enters as
white acceleration noise of power spectral density `accel_psd` per axis ((m/s²)²/Hz, (rad/s²)²/Hz), so the
process noise does not depend on the rate: Q = q [[dt³/3, dt²/2], [dt²/2, dt]] per axis.

Measurements:
- `update_pose`: a camera pose z = (x, y, θ) (m, m, rad) with per-axis std, stamped with the time the frame
  was *taken* (usually 50–100 ms before it arrives). The θ innovation is wrapped to (−π, π], so the camera may
  report θ in any representation. Latency compensation: every predict step and every measurement is kept in
  a ring buffer (`buffer_s` long) with the filter state after it; a delayed pose is inserted at its stamp,
  the filter is restored to the state just before that stamp, and every later input and measurement is
  re-run; a stamp later than the last predict is fused at the filter time. Outliers are gated on the squared
  Mahalanobis distance of the innovation (`gate_chi2`, 3 dof),
  rejected and counted; after `max_consecutive_rejects` rejections in a row the next pose re-initialises
  the pose (the filter, not the camera, is assumed lost; velocity kept, its variance raised) and is counted as a
  reset. A pose older than the buffer is
  dropped and counted as stale.
- `update_velocity`: a wheel-odometry velocity (ẋ_b, ẏ_b, θ̇) in the body frame (m/s, m/s, rad/s) with
  per-axis std; an EKF update through v_world = R(θ) v_body. Buffered and re-run like poses.

Load (`estimate_load`): the user's weight m (kg) is a seventh state, a random walk (`load_psd`, kg²/s) started
at the nominal `plant.m` with std `load_std0_kg`; it enters the force prediction through
M0(m) = diag(M+m, M+m, I0+m r0²), and the poses and encoders observe it through the accelerations they see.
It is kept within [0, `load_max_kg`]. Without it the seventh state is the nominal load with zero variance, and
the filter is exactly the 6-state one. Why: a computed-torque loop on a model 5x too heavy (an empty cushion
against 60 kg) has 5x its design gains, and with camera poses only (no encoders) the filter's velocity,
predicted with the wrong mass, is the one thing between that loop and |θ̇| > a.

Coasting: without poses the covariance grows with the process noise; `estimate` reports `degraded` when the
position std (square root of the largest eigenvalue of the x-y covariance, m) exceeds `degraded_pos_std_m`
or the heading std exceeds `degraded_theta_std_rad`, so the monitor can see a degraded source.

Times are integer ns on the run's clock. Bad inputs (NaN, infinity, wrong shape, non-positive std, time going
backwards) raise `EstimatorInputError` (a ValueError) with one sentence; bad parameters `EstimatorParamsError`.
Pure numpy/math: no I/O.
"""

from __future__ import annotations

import bisect
import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from services.common.model import WHEEL_OFFSETS, B, PlantParams
from services.common.reference import wrap_angle  # (−π, π]; re-exported: the estimator's callers use it too

_ALPHA = np.array(WHEEL_OFFSETS)
_NS = 1e-9
#: χ² quantile with 3 degrees of freedom at p = 0.999 (innovation gate).
CHI2_3DOF_999 = 16.266


class EstimatorError(ValueError):
    """Base class of the estimator's errors (a ValueError: bad data or parameters)."""


class EstimatorParamsError(EstimatorError):
    """Non-physical or non-finite estimator parameters."""


class EstimatorInputError(EstimatorError):
    """A bad input to the filter: NaN/infinity, wrong shape, non-positive std or a time going backwards."""


class EstimatorNotReady(RuntimeError):
    """`estimate` asked before the filter was initialised (no pose and no `reset` yet)."""


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _stamp(value, name: str) -> int:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise EstimatorInputError(f"{name} must be an integer time in ns, got {value!r}.")
    return int(value)


def _vec3(value, name: str, positive: bool = False) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise EstimatorInputError(f"{name} must be 3 finite numbers, got {value!r}.") from None
    if v.shape != (3,):
        raise EstimatorInputError(f"{name} must have 3 components, got shape {v.shape}.")
    if not np.all(np.isfinite(v)):
        raise EstimatorInputError(f"{name} must be finite (no NaN or infinity), got {v.tolist()}.")
    if positive and not np.all(v > 0):
        raise EstimatorInputError(f"{name} must be > 0 on every axis, got {v.tolist()}.")
    return v


@dataclass(frozen=True)
class EstimatorParams:
    """Filter parameters.

    plant: nominal plant (mass, load, inertia, wheel distance) for the ``forces`` prediction.
    accel_psd: white-acceleration noise PSD per axis ((m/s²)²/Hz, (m/s²)²/Hz, (rad/s²)²/Hz): the model error.
    init_vel_std: std of Ẋ when a pose initialises the filter (m/s, m/s, rad/s).
    buffer_s: length of the latency-compensation buffer (s); poses older than this are dropped as stale.
    compensate_latency: False fuses a delayed pose as if it were taken now (the naive filter, for comparison).
    gate_chi2: squared-Mahalanobis gate on the 3-dof pose innovation (dimensionless; inf disables gating).
    max_consecutive_rejects: after this many gated poses in a row the next one re-initialises the pose (a reset).
    degraded_pos_std_m: position std (m) above which the estimate is flagged degraded.
    degraded_theta_std_rad: heading std (rad) above which the estimate is flagged degraded.
    estimate_load: estimate the load m (kg) as a seventh state (see the module docstring).
    load_std0_kg: std (kg) of the load's prior, centred on plant.m (60 kg: with 30 kg an empty cushion on
        clutter, camera only, passed a at 0.16 s, before the load was learned).
    load_psd: random-walk PSD of the load (kg²/s): how fast the filter lets it drift.
    load_max_kg: upper bound (kg) the estimate is clipped to (the lower bound is 0).
    """

    plant: PlantParams = field(default_factory=PlantParams)
    accel_psd: tuple[float, float, float] = (0.002, 0.002, 0.002)
    init_vel_std: tuple[float, float, float] = (0.5, 0.5, 1.0)
    buffer_s: float = 0.5
    compensate_latency: bool = True
    gate_chi2: float = CHI2_3DOF_999
    max_consecutive_rejects: int = 15
    degraded_pos_std_m: float = 0.025
    degraded_theta_std_rad: float = 0.1
    estimate_load: bool = False
    load_std0_kg: float = 60.0
    load_psd: float = 1.0
    load_max_kg: float = 200.0

    def validate(self) -> EstimatorParams:
        """Raise EstimatorParamsError (one sentence) for bad values; return self."""
        if not isinstance(self.plant, PlantParams):
            raise EstimatorParamsError(f"plant must be a PlantParams, got {type(self.plant).__name__}.")
        try:
            self.plant.validate()
        except ValueError as exc:
            raise EstimatorParamsError(str(exc)) from None
        for name in ("accel_psd", "init_vel_std"):
            value = getattr(self, name)
            if (
                not isinstance(value, tuple | list)
                or len(value) != 3
                or not all(_is_real(v) and math.isfinite(v) and v > 0 for v in value)
            ):
                raise EstimatorParamsError(f"{name} must be 3 finite numbers > 0, got {value!r}.")
        for name in ("buffer_s", "degraded_pos_std_m", "degraded_theta_std_rad", "load_std0_kg", "load_psd",
                     "load_max_kg"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and value > 0):
                raise EstimatorParamsError(f"{name} must be a finite number > 0, got {value!r}.")
        if not (_is_real(self.gate_chi2) and not math.isnan(self.gate_chi2) and self.gate_chi2 > 0):
            raise EstimatorParamsError(f"gate_chi2 must be a number > 0 (inf disables), got {self.gate_chi2!r}.")
        if not isinstance(self.max_consecutive_rejects, int) or self.max_consecutive_rejects < 1:
            n = self.max_consecutive_rejects
            raise EstimatorParamsError(f"max_consecutive_rejects must be an int >= 1, got {n!r}.")
        if not isinstance(self.compensate_latency, bool):
            raise EstimatorParamsError(f"compensate_latency must be a bool, got {self.compensate_latency!r}.")
        if not isinstance(self.estimate_load, bool):
            raise EstimatorParamsError(f"estimate_load must be a bool, got {self.estimate_load!r}.")
        if not self.plant.m <= self.load_max_kg:
            raise EstimatorParamsError(f"load_max_kg ({self.load_max_kg} kg) must be >= the nominal load "
                                       f"plant.m ({self.plant.m} kg).")
        return self


@dataclass(frozen=True)
class Estimate:
    """What the controller and the monitor read: X (m, m, rad; θ continuous), Ẋ (m/s, m/s, rad/s),
    std of [x, y, θ, ẋ, ẏ, θ̇] (same units), degraded flag, and the time t_ns it refers to; the load m (kg) and
    its std (kg): the nominal load and 0 unless the filter estimates it."""

    t_ns: int
    X: np.ndarray
    Xdot: np.ndarray
    std: np.ndarray
    degraded: bool
    load_kg: float = math.nan
    load_std_kg: float = 0.0

    def __iter__(self):  # (X, Xdot, std, degraded) unpacking
        return iter((self.X, self.Xdot, self.std, self.degraded))


@dataclass
class EstimatorStats:
    """Counters: predict steps, poses accepted / rejected as outliers / dropped as stale / fused as resets,
    odometry updates accepted, and the number of buffered steps re-run for latency compensation."""

    predicts: int = 0
    poses_accepted: int = 0
    poses_rejected: int = 0
    poses_stale: int = 0
    resets: int = 0
    velocities: int = 0
    replayed_steps: int = 0
    last_mahalanobis2: float = math.nan


@dataclass
class _Event:
    t_ns: int
    kind: str  # "accel" | "forces" | "none" (inputs over the interval ending at t_ns) | "pose" | "vel"
    data: np.ndarray | None
    std: np.ndarray | None = None
    accepted: bool = True
    reset: bool = False  # a pose fused as a re-initialisation after too many rejections
    x: np.ndarray | None = None  # filter state after the event
    P: np.ndarray | None = None


_INPUT_KINDS = ("accel", "forces", "none")


class Estimator:
    """The filter with its latency buffer. Not thread-safe; one per robot.

    Construct with `params`; optionally `t_ns`, `X0` (m, m, rad), `Xdot0` and `std0` (6 stds) to start
    initialised, otherwise the first accepted pose initialises it (Ẋ = 0 with `init_vel_std`).
    """

    def __init__(
        self,
        params: EstimatorParams | None = None,
        t_ns: int | None = None,
        X0=None,
        Xdot0=None,
        std0=None,
    ) -> None:
        self.params = (params or EstimatorParams()).validate()
        self.stats = EstimatorStats()
        self._q = np.array(self.params.accel_psd, dtype=float)
        pl = self.params.plant
        self._M, self._I0, self._r02 = pl.M, pl.I0, pl.r0**2
        self._load_var0 = self.params.load_std0_kg**2 if self.params.estimate_load else 0.0
        self._load_q = self.params.load_psd if self.params.estimate_load else 0.0
        self._events: list[_Event] = []
        self._times: list[int] = []
        self._anchor_t: int | None = None
        self._anchor_x: np.ndarray | None = None
        self._anchor_P: np.ndarray | None = None
        self._t: int | None = None  # newest time the filter has reached
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._rejects_in_row = 0
        self._last_pose_ns: int | None = None
        if X0 is not None:
            if t_ns is None:
                raise EstimatorInputError("t_ns is required together with X0.")
            self.reset(t_ns, X0, Xdot0, std0)
        elif t_ns is not None:
            self._t = _stamp(t_ns, "t_ns")

    # ------------------------------------------------------------------ public API
    @property
    def ready(self) -> bool:
        """True once the filter holds a state (after `reset` or the first accepted pose)."""
        return self._x is not None

    @property
    def last_pose_ns(self) -> int | None:
        """Stamp (ns, as the camera gave it) of the newest pose fused so far, or None."""
        return self._last_pose_ns

    @property
    def t_ns(self) -> int | None:
        """The newest time (ns) the filter has been propagated to, or None before any input."""
        return self._t

    def reset(self, t_ns: int, X, Xdot=None, std=None) -> None:
        """Set the state at t_ns: X (m, m, rad), Xdot (m/s, m/s, rad/s, default 0), std (6, default 1 cm,
        1°, init_vel_std); clears the buffer."""
        t = _stamp(t_ns, "t_ns")
        x = np.concatenate([_vec3(X, "X"), _vec3(Xdot if Xdot is not None else np.zeros(3), "Xdot"),
                            [self.params.plant.m]])
        if std is None:
            sd = np.array([0.01, 0.01, math.radians(1.0), *self.params.init_vel_std])
        else:
            sd = np.asarray(std, dtype=float)
            if sd.shape != (6,) or not np.all(np.isfinite(sd)) or not np.all(sd > 0):
                raise EstimatorInputError(f"std must be 6 finite numbers > 0, got {np.asarray(std).tolist()}.")
        self._x, self._P, self._t = x, np.diag(np.append(sd**2, self._load_var0)), t
        self._events.clear()
        self._times.clear()
        self._set_anchor(t, x, self._P)
        self._rejects_in_row = 0

    def predict(self, t_ns: int, *, accel=None, forces=None) -> None:
        """Propagate to t_ns with `forces` (N, wheel forces through eq. 1) or `accel` (world generalised
        acceleration) held over the interval since the last call, or with a = 0 if neither is given."""
        t = _stamp(t_ns, "t_ns")
        if accel is not None and forces is not None:
            raise EstimatorInputError("give either accel or forces to predict, not both.")
        if accel is not None:
            kind, data = "accel", _vec3(accel, "accel")
        elif forces is not None:
            kind, data = "forces", _vec3(forces, "forces")
        else:
            kind, data = "none", None
        if self._t is not None and t < self._t:
            raise EstimatorInputError(f"predict time {t} ns is before the filter time {self._t} ns.")
        self.stats.predicts += 1
        if self._x is None:  # not initialised: remember the inputs so a delayed first pose can replay them
            self._t = t
            self._append(_Event(t, kind, data))
            horizon = t - int(self.params.buffer_s * 1e9)
            n = bisect.bisect_left(self._times, horizon)
            if n:  # keep only the buffer's length of inputs
                del self._events[:n]
                del self._times[:n]
            return
        if t == self._t:
            return
        self._x, self._P = self._propagate(self._x, self._P, t - self._t, kind, data)
        self._t = t
        self._append(_Event(t, kind, data, x=self._x, P=self._P))
        self._trim()

    def update_pose(self, stamp_ns: int, z, std) -> bool:
        """Fuse a camera pose z = (x, y, θ) (m, m, rad) with std (m, m, rad) taken at stamp_ns (may be in the
        past). Return True if it was fused, False if gated out as an outlier or dropped as stale."""
        s = _stamp(stamp_ns, "stamp_ns")
        zv, sd = _vec3(z, "pose z"), _vec3(std, "pose std", positive=True)
        if self._x is None:
            self._initialise_from_pose(s, zv, sd)
            ok = True
        else:
            at = self._t if (s > self._t or not self.params.compensate_latency) else s
            # (a stamp past the last predict is fused now; the naive filter fuses everything now)
            ok = self._insert(_Event(at, "pose", zv, sd))
        if ok:
            self._last_pose_ns = s if self._last_pose_ns is None else max(self._last_pose_ns, s)
        return ok

    def update_velocity(self, stamp_ns: int, v_body, std) -> bool:
        """Fuse a wheel-odometry velocity (ẋ_b, ẏ_b, θ̇) in the body frame (m/s, m/s, rad/s) with std, taken at
        stamp_ns. Ignored (False) before the filter is initialised or when older than the buffer."""
        s = _stamp(stamp_ns, "stamp_ns")
        vv, sd = _vec3(v_body, "velocity"), _vec3(std, "velocity std", positive=True)
        if self._x is None:
            return False
        if s > self._t or not self.params.compensate_latency:
            s = self._t
        return self._insert(_Event(s, "vel", vv, sd))

    def estimate(self, t_ns: int | None = None) -> Estimate:
        """The estimate at t_ns (default: the filter time), extrapolated at constant velocity when t_ns is
        later than the last predict (the filter itself is not advanced). Raises EstimatorNotReady if not
        initialised and EstimatorInputError if t_ns is before the filter time."""
        if self._x is None:
            raise EstimatorNotReady("the estimator has no state yet: no pose and no reset.")
        x, P, t = self._x, self._P, self._t
        if t_ns is not None:
            tq = _stamp(t_ns, "t_ns")
            if tq < t:
                raise EstimatorInputError(f"estimate time {tq} ns is before the filter time {t} ns.")
            if tq > t:
                x, P = self._propagate(x, P, tq - t, "none", None)
                t = tq
        std = np.sqrt(np.clip(np.diag(P), 0.0, None))
        pos_std = math.sqrt(max(float(np.linalg.eigvalsh(P[:2, :2])[-1]), 0.0))
        degraded = pos_std > self.params.degraded_pos_std_m or std[2] > self.params.degraded_theta_std_rad
        return Estimate(t, x[:3].copy(), x[3:6].copy(), std[:6], bool(degraded), float(x[6]), float(std[6]))

    def position_std(self) -> float:
        """Position std (m): square root of the largest eigenvalue of the x-y covariance."""
        if self._P is None:
            raise EstimatorNotReady("the estimator has no state yet: no pose and no reset.")
        return math.sqrt(max(float(np.linalg.eigvalsh(self._P[:2, :2])[-1]), 0.0))

    # ------------------------------------------------------------------ model
    def _accel(self, theta: float, m: float, kind: str, data: np.ndarray | None):
        """(a, ∂a/∂θ, ∂a/∂m) for the input held over a step with load m (kg), a in m/s², m/s², rad/s²."""
        if kind == "forces":
            u = data
            diag_m = np.array([self._M + m, self._M + m, self._I0 + m * self._r02])  # M0(m), eq. (1)
            inv_m = 1.0 / diag_m
            Bu = B(theta, self.params.plant.l) @ u
            phi = theta + _ALPHA  # the wheels' angles, as in B(θ)
            dB = np.array([-np.cos(phi), -np.sin(phi), np.zeros(3)])
            dm = -Bu * np.array([1.0, 1.0, self._r02]) * inv_m**2
            return Bu * inv_m, (dB @ u) * inv_m, dm
        if kind == "accel":
            return data, np.zeros(3), np.zeros(3)
        return np.zeros(3), np.zeros(3), np.zeros(3)

    def _propagate(self, x, P, dt_ns: int, kind: str, data) -> tuple[np.ndarray, np.ndarray]:
        dt = dt_ns * _NS
        if dt <= 0:
            return x, P
        # Midpoint heading for the force direction: second-order accurate for the rotating body force.
        th_mid = x[2] + 0.5 * dt * x[5]
        a, da, dm = self._accel(th_mid, x[6], kind, data)
        xn = np.empty(7)
        xn[:3] = x[:3] + dt * x[3:6] + 0.5 * dt * dt * a
        xn[3:6] = x[3:6] + dt * a
        xn[6] = x[6]
        F = np.eye(7)
        F[0:3, 3:6] = np.eye(3) * dt
        if kind == "forces":
            # ∂/∂θ and ∂/∂θ̇ (through th_mid) of the acceleration terms, and ∂/∂m through M0(m).
            g = np.concatenate([0.5 * dt * dt * da, dt * da])
            F[:6, 2] += g
            F[:6, 5] += g * 0.5 * dt
            F[:6, 6] = np.concatenate([0.5 * dt * dt * dm, dt * dm])
        q = self._q
        Q = np.zeros((7, 7))
        idx = np.arange(3)
        Q[idx, idx] = q * dt**3 / 3.0
        Q[idx, idx + 3] = Q[idx + 3, idx] = q * dt**2 / 2.0
        Q[idx + 3, idx + 3] = q * dt
        Q[6, 6] = self._load_q * dt
        Pn = F @ P @ F.T + Q
        return xn, 0.5 * (Pn + Pn.T)

    def _fuse(self, x, P, ev: _Event, gate: bool) -> tuple[np.ndarray, np.ndarray, bool, float]:
        """Kalman update with a pose or body-velocity event; returns (x, P, accepted, d²)."""
        if ev.kind == "pose":
            H = np.zeros((3, 7))
            H[0, 0] = H[1, 1] = H[2, 2] = 1.0
            nu = ev.data - x[:3]
            nu[2] = wrap_angle(nu[2])
        else:  # body velocity: h = [R(θ)ᵀ v, θ̇]
            c, s = math.cos(x[2]), math.sin(x[2])
            vx, vy = x[3], x[4]
            h = np.array([c * vx + s * vy, -s * vx + c * vy, x[5]])
            H = np.zeros((3, 7))
            H[0, 2], H[0, 3], H[0, 4] = -s * vx + c * vy, c, s
            H[1, 2], H[1, 3], H[1, 4] = -c * vx - s * vy, -s, c
            H[2, 5] = 1.0
            nu = ev.data - h
        R = np.diag(ev.std**2)
        S = H @ P @ H.T + R
        try:
            Sinv_nu = np.linalg.solve(S, nu)
        except np.linalg.LinAlgError:
            return x, P, False, math.inf
        d2 = float(nu @ Sinv_nu)
        if gate and not d2 <= self.params.gate_chi2:
            return x, P, False, d2
        K = np.linalg.solve(S, H @ P).T  # P Hᵀ S⁻¹ (S, P symmetric)
        xn = x + K @ nu
        xn[6] = min(max(xn[6], 0.0), self.params.load_max_kg)  # a load is >= 0 and bounded
        IKH = np.eye(7) - K @ H
        Pn = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form
        return xn, 0.5 * (Pn + Pn.T), True, d2

    def _reinit(self, x, P, ev: _Event) -> tuple[np.ndarray, np.ndarray, bool, float]:
        """Re-initialise the pose from a pose event (the filter is lost): pose = z (θ kept continuous), pose
        covariance = the camera's, velocity kept with its variance raised to at least init_vel_std², load kept."""
        xn = x.copy()
        xn[:2] = ev.data[:2]
        xn[2] = x[2] + wrap_angle(ev.data[2] - x[2])
        vel_var = np.maximum(np.diag(P)[3:6], np.square(self.params.init_vel_std))
        Pn = np.diag(np.concatenate([ev.std**2, vel_var, [P[6, 6]]]))
        return xn, Pn, True, math.nan

    # ------------------------------------------------------------------ buffer
    def _set_anchor(self, t, x, P) -> None:
        self._anchor_t, self._anchor_x, self._anchor_P = t, x, P

    def _append(self, ev: _Event) -> None:
        self._events.append(ev)
        self._times.append(ev.t_ns)

    def _trim(self) -> None:
        horizon = self._t - int(self.params.buffer_s * 1e9)
        n = 0
        while n < len(self._events) - 1 and self._events[n].t_ns < horizon:
            n += 1
        if n and self._events[n - 1].x is not None:
            last = self._events[n - 1]
            self._set_anchor(last.t_ns, last.x, last.P)
            del self._events[:n]
            del self._times[:n]

    def _covering_input(self, start: int) -> tuple[str, np.ndarray | None]:
        """The input held over the interval ending at event `start`: that of the next input event."""
        for ev in self._events[start:]:
            if ev.kind in _INPUT_KINDS:
                return ev.kind, ev.data
        return "none", None  # at the filter time itself: nothing to propagate

    def _insert(self, ev: _Event) -> bool:
        if ev.t_ns < self._anchor_t:
            self.stats.poses_stale += ev.kind == "pose"
            return False
        i = bisect.bisect_right(self._times, ev.t_ns)
        self._events.insert(i, ev)
        self._times.insert(i, ev.t_ns)
        if i == 0:
            x, P, t = self._anchor_x, self._anchor_P, self._anchor_t
        else:
            prev = self._events[i - 1]
            x, P, t = prev.x, prev.P, prev.t_ns
        # The new measurement: propagate to its stamp with the input that covers it, then fuse.
        kind, data = self._covering_input(i)
        x, P = self._propagate(x, P, ev.t_ns - t, kind, data)
        gate = self._rejects_in_row < self.params.max_consecutive_rejects
        ev.reset = not gate and ev.kind == "pose"
        x, P, ok, d2 = self._reinit(x, P, ev) if ev.reset else self._fuse(x, P, ev, gate=gate)
        ev.accepted, ev.x, ev.P = ok, x, P
        if ev.kind == "pose":
            self.stats.last_mahalanobis2 = d2
            if ok:
                self.stats.poses_accepted += 1
                self.stats.resets += not gate
                self._rejects_in_row = 0
            else:
                self.stats.poses_rejected += 1
                self._rejects_in_row += 1
        else:
            self.stats.velocities += ok
        t = ev.t_ns
        # Re-run everything after it (inputs re-propagated, measurements re-fused with their decision kept).
        for j in range(i + 1, len(self._events)):
            e = self._events[j]
            kind, data = (e.kind, e.data) if e.kind in _INPUT_KINDS else self._covering_input(j)
            x, P = self._propagate(x, P, e.t_ns - t, kind, data)
            if e.kind not in _INPUT_KINDS and e.accepted:
                x, P, _, _ = self._reinit(x, P, e) if e.reset else self._fuse(x, P, e, gate=False)
            e.x, e.P = x, P
            t = e.t_ns
            self.stats.replayed_steps += 1
        if t >= self._t:
            self._x, self._P, self._t = x, P, t
        return ok

    def _initialise_from_pose(self, s: int, z: np.ndarray, sd: np.ndarray) -> None:
        x = np.concatenate([z, np.zeros(3), [self.params.plant.m]])
        P = np.diag(np.concatenate([sd**2, np.square(self.params.init_vel_std), [self._load_var0]]))
        later = [e for e in self._events if e.t_ns > s]
        self._events, self._times = [], []
        self._set_anchor(s, x, P)
        self._x, self._P, self._t = x, P, s
        self.stats.poses_accepted += 1
        t = s
        for e in later:  # replay the inputs buffered before initialisation
            x, P = self._propagate(x, P, e.t_ns - t, e.kind, e.data)
            e.x, e.P = x, P
            t = e.t_ns
            self._append(e)
        self._x, self._P, self._t = x, P, t
        self._trim()
