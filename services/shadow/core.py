"""The shadow twin's pure core: predict the robot with eq. (1), measure the residual, learn the load.

A twin runs beside the robot, fed the forces the robot applied (`PlantState.u_applied`: the `cmd/wheels`
the plant obeyed, after its gate) and re-synchronised to the robot's measured state. The robot's states are
taken in windows of `window` states (10 at 200 Hz: 50 ms); at each window's start the shadow takes the
measured state X, Ẋ, and predicts its end by integrating eq. (1) (`services.common.model.integrate`) state by
state with the applied forces and the load the stack currently works with, m_model (the latest
`control/load`, or m_nom before any). Units: m, rad, s, kg, N.

Residual of a window of length T (s), measured minus predicted, in the world frame:
- accel = (Ẋ_meas(T) − Ẋ_pred(T)) / T  [m/s², m/s², rad/s²];
- wheel_force = B(θ)⁻¹ M0(m_model) accel  [N]: the force each wheel would have had to add to its applied
  force to explain the motion;
- unexplained [N]: the same with the load m_fit in the load range that explains the window best. The
  generalised force the motion needs is M0(m) a − G (a = ΔẊ/T the measured mean acceleration, G the mean
  generalised force B(θ) u of the window), linear in m; m_fit minimises its wheel-space norm in closed form.
  A wrong load is explained away; a jammed or slipping wheel (a force on one wheel that the applied forces do
  not account for) is not, and shows on that wheel with its size in newtons.

Time alignment: the force that acts over (t_j, t_j+1] is taken from state j − lag_steps. The motor bridge
reports in state j the torque it sends at t_j, and its Ẋ comes from encoder estimates that are 0–10 ms old
(5 ms on average, one control period): lag_steps = 1. The twin reports the force of the step that ended at
its stamp: lag_steps = −1.

Load estimate (recursive least squares with forgetting) on the translational dynamics only,
(M + m) ẍ = F_world, as ΔẊ_xy = k Φ with k = 1/(M + m) [1/kg] and Φ = Σ R(θ_j) F_body(u_j) dt_j [N·s] the
window's translational impulse: the regressor is the applied force (known), the noise is in the measured
velocity only, so k is not biased by noise in the regressor (estimating m from measured accelerations would
be). Each window gives two equations (x, y). It learns only from windows with excitation: mean translational
force |G_xy| ≥ f_min_n and measured acceleration |a_xy| ≥ a_min, valid (no e-stop, no gap, no stale odometry:
see ShadowParams.max_hold_states), and explained by some load
(|unexplained| ≤ outlier_n: a window no load explains, a jam or a jump in the measurement, teaches nothing).
The covariance is divided by `forgetting` at each such window (never without excitation, so it cannot wind
up), the noise level is the running mean square of the posterior errors (floor dv_noise), and k is kept within
the load range. m_est = 1/k − M, m_std = σ_k / k².

Load report (`control/load`): when the estimate is confident (at least min_updates windows, m_std ≤
conf_std_kg), differs from m_model by more than threshold_kg, and the last report is at least min_interval_s
old; it reports [m_est − band, m_est + band] (band = max(band_kg, 3 m_std), within the load range), and
m_model becomes m_est (so the next report needs another threshold_kg: hysteresis).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from services.common.model import B, B_inv, PlantParams, integrate

_SQRT3_2 = math.sqrt(3.0) / 2.0


@dataclass(frozen=True)
class ShadowParams:
    """The shadow's parameters (deploy/params/shadow.toml can override them; units in the names).

    window: states per window (the control rate's; 10 = 50 ms at 200 Hz); lag_steps: see the module docstring;
    max_gap_s: a window with two states further apart than this is not judged; max_hold_states: nor one whose
    measured rim speeds repeat exactly (and is not zero) over more than this many states in a row (the encoder estimates
    stopped coming: the bridge holds the last one); M, l, I0, r0: the robot
    (Table I, `services.common.model.PlantParams`); m_nom: the load assumed before any control/load (kg);
    load_range: the loads possible (kg); forgetting: RLS forgetting factor per excited window (0 < λ ≤ 1);
    f_min_n: excitation, least mean translational force (N); a_min: excitation, least measured acceleration
    (m/s²); outlier_n: windows with |unexplained| beyond this teach the estimator nothing (N); dv_noise: floor of
    the velocity-increment noise (m/s); min_updates, conf_std_kg: when the estimate is confident;
    threshold_kg: report a load that differs this much from m_model; min_interval_s: at most one report per
    this (s); band_kg: the least half-width of the reported interval (kg).
    """

    window: int = 10
    lag_steps: int = 1
    max_gap_s: float = 0.05
    max_hold_states: int = 3
    M: float = 15.0
    l: float = 0.45
    I0: float = 0.67
    r0: float = 0.1
    m_nom: float = 60.0
    load_range: tuple[float, float] = (0.0, 75.0)
    forgetting: float = 0.97
    f_min_n: float = 20.0
    a_min: float = 0.2
    outlier_n: float = 40.0
    dv_noise: float = 0.002
    min_updates: int = 4
    conf_std_kg: float = 3.0
    threshold_kg: float = 10.0
    min_interval_s: float = 1.0
    band_kg: float = 10.0

    def validate(self) -> ShadowParams:
        """Raise ValueError (one sentence) on a value the shadow cannot work with; return self."""
        if not (isinstance(self.window, int) and 2 <= self.window <= 1000):
            raise ValueError(f"window must be an integer number of states in [2, 1000], got {self.window!r}")
        if not (isinstance(self.lag_steps, int) and -1 <= self.lag_steps <= 5):
            raise ValueError(f"lag_steps must be an integer in [-1, 5], got {self.lag_steps!r}")
        if not (isinstance(self.max_hold_states, int) and self.max_hold_states >= 1):
            raise ValueError(f"max_hold_states must be an integer >= 1, got {self.max_hold_states!r}")
        if not (isinstance(self.min_updates, int) and self.min_updates >= 1):
            raise ValueError(f"min_updates must be an integer >= 1, got {self.min_updates!r}")
        lo, hi = self.load_range
        if not (0 <= lo < hi <= 500):
            raise ValueError(f"load_range must be [lo, hi] kg with 0 <= lo < hi <= 500, got {self.load_range!r}")
        if not (lo <= self.m_nom <= hi):
            raise ValueError(f"m_nom {self.m_nom} kg must lie in load_range {self.load_range}")
        if not (0 < self.forgetting <= 1):
            raise ValueError(f"forgetting must be in (0, 1], got {self.forgetting}")
        for name in ("max_gap_s", "M", "l", "I0", "f_min_n", "a_min", "outlier_n", "dv_noise", "conf_std_kg",
                     "threshold_kg", "min_interval_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        for name in ("r0", "band_kg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {v}")
        return self

    def plant(self, m: float) -> PlantParams:
        return PlantParams(M=self.M, m=float(m), l=self.l, I0=self.I0, r0=self.r0, f_max=math.inf)


@dataclass(frozen=True)
class Sample:
    """One measured robot state: stamp (ns), X [m, m, rad], Ẋ [m/s, m/s, rad/s], u [N] as reported, e-stop, and the
    encoders' rim speeds w [m/s] when the plant reports them (else Ẋ is checked for staleness)."""

    stamp_ns: int
    X: np.ndarray
    Xdot: np.ndarray
    u: np.ndarray
    estop: bool = False
    w: np.ndarray | None = None


@dataclass(frozen=True)
class Window:
    """What one window gives: the shadow's predicted state at its end and the residual (see the module docstring).

    stamp_ns: the window's last state; T: its length (s); X_pred [m, m, rad], Xdot_pred [m/s, m/s, rad/s];
    accel, wheel_force, unexplained, m_model, m_fit, and the estimate after the window (m_est, m_std kg,
    excited, updates); valid: judged (no e-stop, no gap); u_last: the newest force (N).
    """

    stamp_ns: int
    T: float
    X_pred: np.ndarray
    Xdot_pred: np.ndarray
    accel: np.ndarray
    wheel_force: np.ndarray
    unexplained: np.ndarray
    m_model: float
    m_fit: float
    m_est: float
    m_std: float
    excited: bool
    updates: int
    valid: bool
    u_last: np.ndarray

    @property
    def unexplained_max(self) -> float:
        return float(np.max(np.abs(self.unexplained)))

    @property
    def wheel(self) -> int:
        """The wheel (1–3) with the largest |unexplained|."""
        return int(np.argmax(np.abs(self.unexplained))) + 1


@dataclass(frozen=True)
class LoadReport:
    """A load to report on `control/load`: m (kg) and the interval [m_min, m_max] (kg) to be robust over."""

    stamp_ns: int
    m: float
    m_min: float
    m_max: float
    std: float


@dataclass
class LoadRLS:
    """Scalar RLS with forgetting on k = 1/(M + m) [1/kg] (see the module docstring)."""

    params: ShadowParams
    k: float = field(init=False)
    P: float = field(init=False)  # variance of k (1/kg²)
    noise2: float = field(init=False)  # mean square velocity-increment error ((m/s)²)
    updates: int = 0

    def __post_init__(self) -> None:
        p = self.params
        lo, hi = p.load_range
        self.k_lo, self.k_hi = 1.0 / (p.M + hi), 1.0 / (p.M + lo)
        self.k = 1.0 / (p.M + p.m_nom)
        self.P = (self.k_hi - self.k_lo) ** 2  # a prior as wide as the load range
        self.noise2 = p.dv_noise ** 2

    def update(self, phi: np.ndarray, y: np.ndarray) -> None:
        """One excited window: regressors phi [N·s] and measured increments y [m/s], one equation per row."""
        p = self.params
        self.P /= p.forgetting
        sigma2 = max(self.noise2, p.dv_noise ** 2)
        for f, v in zip(phi, y, strict=True):
            gain = self.P * f / (f * self.P * f + sigma2)
            self.k += gain * (v - f * self.k)
            self.P *= 1.0 - gain * f
        self.k = min(max(self.k, self.k_lo), self.k_hi)
        post = y - phi * self.k
        self.noise2 = 0.9 * self.noise2 + 0.1 * float(np.mean(post * post))
        self.updates += 1

    @property
    def m(self) -> float:
        lo, hi = self.params.load_range
        return float(min(max(1.0 / self.k - self.params.M, lo), hi))

    @property
    def m_std(self) -> float:
        return float(math.sqrt(max(self.P, 0.0)) / self.k ** 2)


def body_force(u: np.ndarray) -> np.ndarray:
    """B(0)[:2] u: the translational force in the robot's frame (N) of wheel forces u (N)."""
    return np.array([_SQRT3_2 * (u[2] - u[1]), u[0] - 0.5 * (u[1] + u[2])])


class Shadow:
    """The shadow twin: feed it every robot state (`on_state`); it returns a Window at the end of each window."""

    def __init__(self, params: ShadowParams | None = None):
        self.params = (params or ShadowParams()).validate()
        p = self.params
        self.m_model = float(p.m_nom)
        self.rls = LoadRLS(p)
        self.hist: deque[Sample] = deque(maxlen=p.window + 1 + abs(p.lag_steps))
        self.since_window = 0  # states since the last window's end
        self.last_report_ns: int | None = None
        self.counters = {"states": 0, "windows": 0, "excited": 0, "reports": 0, "out_of_order": 0, "invalid": 0,
                         "held": 0}

    # -- inputs ------------------------------------------------------------------------
    def set_load(self, m: float) -> None:
        """A control/load report (anyone's, our own included): the load the stack works with from now on (kg)."""
        lo, hi = self.params.load_range
        self.m_model = min(max(float(m), lo), hi)

    def on_state(self, s: Sample) -> Window | None:
        """One robot state, in stamp order (older or repeated stamps are dropped, counted)."""
        if self.hist and s.stamp_ns <= self.hist[-1].stamp_ns:
            self.counters["out_of_order"] += 1
            return None
        self.counters["states"] += 1
        self.hist.append(s)
        self.since_window += 1
        p = self.params
        if self.since_window < p.window or len(self.hist) < p.window + 1 + abs(p.lag_steps):
            return None
        self.since_window = 0
        return self._window()

    # -- one window ---------------------------------------------------------------------
    def _window(self) -> Window:
        p = self.params
        h = list(self.hist)
        n = p.window
        end = len(h) - 1 if p.lag_steps >= 0 else len(h) - 2  # lag −1 needs the state after the window's end
        start = end - n
        s0, s1 = h[start], h[end]
        plant = p.plant(self.m_model)
        X, V = s0.X.astype(float), s0.Xdot.astype(float)
        G = np.zeros(3)
        phi = np.zeros(2)
        valid = not any(x.estop for x in h[start:end + 1]) and not self._held(h[start:end + 1])
        for j in range(start, end):
            dt = (h[j + 1].stamp_ns - h[j].stamp_ns) / 1e9
            if dt > p.max_gap_s:
                valid = False
            u = h[j - p.lag_steps].u
            th = float(h[j].X[2]) + 0.5 * dt * float(h[j].Xdot[2])  # the heading at the step's middle
            G += B(th, p.l) @ u * dt
            fb = body_force(u)
            c, sn = math.cos(th), math.sin(th)
            phi += np.array([c * fb[0] - sn * fb[1], sn * fb[0] + c * fb[1]]) * dt
            X, V = integrate(X, V, u, dt, 1, plant)
        T = (s1.stamp_ns - s0.stamp_ns) / 1e9
        dV = s1.Xdot - s0.Xdot
        accel = (s1.Xdot - V) / T
        theta = float(s1.X[2])
        Binv = B_inv(theta, p.l)
        wheel_force = Binv @ (np.diag(plant.M0()) * accel)
        # The generalised force the measured motion needs, M0(m) a − G/T, is c0 + m d: the best load in closed form.
        a = dV / T
        c0 = Binv @ (np.array([p.M, p.M, p.I0]) * a - G / T)
        d = Binv @ np.array([a[0], a[1], p.r0 ** 2 * a[2]])
        lo, hi = p.load_range
        dd = float(d @ d)
        m_fit = self.m_model if dd < 1e-12 else min(max(-float(c0 @ d) / dd, lo), hi)
        unexplained = c0 + m_fit * d
        self.counters["windows"] += 1
        self.counters["invalid"] += not valid
        excited = bool(valid and np.hypot(*(phi / T)) >= p.f_min_n and np.hypot(*a[:2]) >= p.a_min
                       and float(np.max(np.abs(unexplained))) <= p.outlier_n)
        if excited:
            self.rls.update(phi, dV[:2])
            self.counters["excited"] += 1
        return Window(stamp_ns=s1.stamp_ns, T=T, X_pred=X, Xdot_pred=V, accel=accel, wheel_force=wheel_force,
                      unexplained=unexplained, m_model=self.m_model, m_fit=m_fit, m_est=self.rls.m,
                      m_std=self.rls.m_std, excited=excited, updates=self.rls.updates, valid=valid,
                      u_last=s1.u.astype(float))

    def _held(self, states: list[Sample]) -> bool:
        """The measured rim speeds (or Ẋ) repeat exactly, and are not zero, for more than max_hold_states states in a
        row: stale odometry (encoder frames 10 ms apart, states 5 ms: a healthy measurement changes every second
        state while the robot moves; a robot at rest reads exactly zero, and that is no staleness: a jam can hold it
        there). The rim speeds, because the bridge's Ẋ also turns with the odometry's heading."""
        run = 1
        for a, b in zip(states, states[1:], strict=False):
            va, vb = (a.w, b.w) if a.w is not None and b.w is not None else (a.Xdot, b.Xdot)
            run = run + 1 if np.array_equal(va, vb) and np.any(vb) else 1
            if run > self.params.max_hold_states:
                self.counters["held"] += 1
                return True
        return False

    # -- the load report -------------------------------------------------------------------
    @property
    def confident(self) -> bool:
        p = self.params
        return self.rls.updates >= p.min_updates and self.rls.m_std <= p.conf_std_kg

    def load_report(self, stamp_ns: int) -> LoadReport | None:
        """A load worth reporting now (and then m_model is that load), or None; see the module docstring."""
        p = self.params
        if not self.confident or abs(self.rls.m - self.m_model) <= p.threshold_kg:
            return None
        if self.last_report_ns is not None and stamp_ns - self.last_report_ns < p.min_interval_s * 1e9:
            return None
        m, std = float(self.rls.m), float(self.rls.m_std)
        band = max(p.band_kg, 3.0 * std)
        lo, hi = p.load_range
        rep = LoadReport(stamp_ns, m, float(max(lo, m - band)), float(min(hi, m + band)), std)
        self.last_report_ns = stamp_ns
        self.set_load(m)
        self.counters["reports"] += 1
        return rep
