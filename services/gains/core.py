"""LMI gain manager core: robust per-axis gain synthesis with a checked |θ̇| certificate (DESIGN §5a).

Why not the paper's LMIs. LMI (14) as printed is not symmetric and contains the block
[[0, a/2], [a/2, 0]], whose eigenvalue +a/2 makes its symmetric part indefinite for every
P, Q, S, R: it is infeasible (`paper_lmi14_feasible`). LMI (20) contains no gains, and with
the robot starting on the path (V(0) = 0, θ̇(0) = 0) it holds for any Kp, Kd
(`paper_lmi20_holds`). So neither can select or certify gains; this module implements the
sound formulation of DESIGN §5a instead.

The error system, per axis (x, y, θ): ξ = [e1, e2], ξ̇ = A ξ + B_v (b K ξ + w) with
A = [[0, 1], [0, 0]], B_v = [0, 1]ᵀ, K = [kp, kd] (eq. 6/7 convention: kp, kd < 0). The
controller knows a nominal inertia (load m_nom); the true load m gives the input-gain
mismatch b = M0,nom / M0,true, b = (M + m_nom)/(M + m) on x and y and
(I0 + m_nom r0²)/(I0 + m r0²) on θ, and the feedforward through the nominal model leaves
w = (b − 1) r̈ with r̈ the reference acceleration (θ̈_d on θ). For a load interval
[m_lo, m_hi], b lies in [b_min, b_max] and, for a given b, |w| ≤ w̄(b) = |b − 1| · r̈_max.

Synthesis (one SDP per axis for a fixed S-procedure multiplier λ), variables W = Wᵀ ≻ 0,
Y = K W, μ; every LMI is affine in b, so imposing it at the two vertices b_min, b_max
imposes it on the whole interval ("robustness over the load interval"):
- decay: A W + W Aᵀ + b (B_v Y + Yᵀ B_vᵀ) + 2αW ⪯ 0 at both vertices;
- invariance (only when w̄ > 0 at a vertex), S-procedure: V = ξᵀ W⁻¹ ξ, V̇ ≤ −λ (V − 1) whenever
  |w| ≤ w̄(b), i.e. [[A_cl W + W A_clᵀ + λW, B_v], [B_vᵀ, −λ/w̄(b)²]] ⪯ 0. λ is fixed per
  solve (it multiplies W) and found by a line search in log λ (a coarse grid, then golden
  section; re-solves start from the previous λ). The SDP imposes the equivalent Schur
  form F(b) = A_cl W + W A_clᵀ + λW + ((b − 1)² r̈_max²/λ) B_v B_vᵀ ⪯ 0, which SCS solves
  to `optimal` where the 3×3 form left it at `optimal_inaccurate` (the numpy check
  verifies the 3×3 form itself). F is affine plus convex in b, so zᵀF(b)z is convex in b
  and F ⪯ 0 at the two vertices gives it on the whole interval: each vertex is imposed
  with its own bound w̄(b_i) = |b_i − 1| r̈_max, not the uniform max|b − 1| r̈_max (which
  would also be sound, but needs about twice the gains on θ: at b_min = 0.894 the
  mismatch is 0.11, at b_max = 1.896 it is 0.90);
- initial-error containment: [[1, ξ0ᵀ], [ξ0, W]] ⪰ 0 for each vertex ξ0 of the initial
  error box |e1| ≤ ē1, |e2| ≤ ē2 (the ellipsoid is symmetric, so (ē1, ±ē2) suffice);
- output peak: [[y², c W], [W cᵀ, W]] ⪰ 0 with c = [0, 1], so |e2(t)| ≤ √(W22) ≤ y
  while ξ stays in the ellipsoid {ξᵀ W⁻¹ ξ ≤ 1}; y² is a cvxpy Parameter (DPP);
- effort (always built, it defines the objective): [[μ, Y], [Yᵀ, W]] ⪰ 0, i.e.
  μ ≥ K W Kᵀ = max over the ellipsoid of (K ξ)², the squared peak feedback acceleration;
  the optional wheel-force bound adds μ ≤ u², u the axis's share of the wheel budget
  (see `axis_budgets`);
- pole region (sampling robustness, not in DESIGN §5a): every closed-loop pole inside the
  disc |s + q| ≤ q, q = pole_max/2, via [[−qW, qW + A_cl W], [qW + W A_clᵀ, −qW]] ⪯ 0;
  default pole_max = the control rate in rad/s (|s|·T ≤ 1 at T = 1/control_hz), so the
  continuous-time certificate stays meaningful for the 200 Hz zero-order-hold loop.

Objective: minimise μ (the certified peak feedback acceleration: the gentlest gains, and
the lowest wheel forces, that meet every constraint), and over λ minimise the optimal μ.
With the defaults (α = 0.35 1/s on θ, 1.0 on x, y) the decay rate binds on the
step-designed θ problem and the output peak y on the rate-limited one. The SDPs are solved in coordinates
scaled by D = diag(ē1, y) (`_SynthesisSDP`), so W̃ = O(1) and the strictness margins are
relative. x and y have the same M + m, class and budget: the y problem is the x problem
and is solved once.

Reference figures (loads 0–75 kg, nominal 60 kg, θ axis; DESIGN §5a in brackets): step
design ξ0 = [0.649, 0], y = 0.95a: kp = −0.241, kd = −0.791, |θ̇| ≤ 0.468 [−0.27, −0.77,
0.448]; rate-limited design a_plan = 0.8a, α_plan = 1 rad/s², ē1 = 0.05 rad: kp ≈ −27.0,
kd ≈ −35.9, |θ̇| ≤ 0.4974 = 0.95a [−22.6, −34.8, ≤ 0.497]. DESIGN's rate-limited gains
are certified at 0.4977 by `analyse` with the per-vertex disturbance bound, at 0.535 (> a)
with the uniform one; that is how its reference solve must have bounded w.

Wheel forces: the controller sends u = B⁻¹(θ) M0,nom Ẍ_cmd with B⁻¹ = Bᵀ diag(2/3, 2/3,
1/(3l²)) (corrected B); the worst case over θ of max_i |u_i| for per-axis acceleration
bounds is `wheel_force_bound`, and `axis_budgets` splits a wheel limit f_max (default the
twin's 750 N, so the certified set never saturates) into per-axis feedback budgets u after
the reference feedforward has taken its share.

Certificate. With ξ(0) in the initial-error set, ξ(t) stays in the ellipsoid for every
load in the interval and every reference in the class (|θ̇_d| ≤ a_plan, |θ̈_d| ≤ α_plan,
|ẍ_d|, |ÿ_d| ≤ acc_plan), so |θ̇| ≤ |θ̇_d| + |e2,θ| ≤ a_plan + √(W22,θ) ≤ a. A heading step
is the class a_plan = α_plan = 0 with the step as the initial error. Every certificate is
re-checked in numpy before it is returned (`check_certificate`: eigenvalues of every LMI
at the solution, in the original 3×3 S-procedure form, with a margin; closed loop Hurwitz
and inside the pole region at both vertices; the sampled loop at control_hz stable over
the interval): a failure raises CertificateError, never returns. Only solver status
OPTIMAL is taken as is; OPTIMAL_INACCURATE (SCS) is accepted only when the check passes;
anything else counts as infeasible, and InfeasibleError names the constraint group whose
removal makes the problem feasible and what to relax.

Units: m, rad, s, kg, N; gains kp in 1/s², kd in 1/s; per-axis quantities carry the
axis's unit (x, y: m, m/s, m/s²; θ: rad, rad/s, rad/s²). Pure: numpy and cvxpy, no I/O.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np

from services.common.gains import GAIN_PRESETS, Gains
from services.common.limits import A_SAFE
from services.common.model import CONTROL_HZ, DEFAULT_F_MAX, PlantParams

#: Safe angular velocity a (rad/s), DESIGN §1.
SAFE_RATE = A_SAFE
AXES = ("x", "y", "theta")
#: Constraint groups of the synthesis SDP, as named in InfeasibleError.
GROUPS = ("decay", "initial-set", "output-peak", "wheel-force", "invariance", "pole-region")

#: Defaults of the reference class and the requirements (see GainSynthesizer.solve).
DEFAULT_LOAD_RANGE = (0.0, 75.0)
DEFAULT_M_NOM = 60.0
DEFAULT_MARGIN = 0.95
DEFAULT_DECAY = 0.35
#: x/y decay rate (1/s): with the minimum-effort objective a narrow load interval around the
#: nominal (b ≈ 1, hence w ≈ 0) leaves only the decay rate to set the gains; 0.35 gave a
#: position loop of kp ≈ −0.18 at 60–60 kg, 1.0 settles position errors in ≈ 3 s.
DEFAULT_DECAY_LIN = 1.0
DEFAULT_ALPHA_PLAN = 1.0
DEFAULT_ACC_PLAN = 0.6
DEFAULT_Y_LIN = 0.25
DEFAULT_INIT_ERROR = (0.05, 0.0)
DEFAULT_THETA_SHARE = 0.2
#: Heading step of eq. (13) (π/4 → 0.136 rad), the default step of `analyse`.
EQ13_STEP = math.pi / 4 - 0.136

#: Strictness imposed in the SDP (solver-scaled units): LMIs ⪯ −δI, W ⪰ δI, bounds tightened
#: by δ. SCS is a first-order method: with δ = 1e-3 some of its `optimal` points still failed
#: the numpy check by ~1e-3, so it gets 1e-2 (its gains then differ from CLARABEL's by a few %).
SDP_MARGIN = {"CLARABEL": 1e-6, "SCS": 1e-2}
#: The numpy check demands every LMI hold with this margin (eigenvalues of the LMI in
#: coordinates normalised by √diag(W)), and bounds to hold exactly.
CHECK_MARGIN = 1e-9
#: SCS without warm start: warm-started from the previous λ's solution it reported `optimal` for
#: points that violate an LMI by ~0.1 (seen on load-interval re-solves).
_SOLVER_OPTS = {"CLARABEL": {}, "SCS": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20000, "warm_start": False}}

#: λ line search: log grid of LAM_GRID points on [LAM_LO, LAM_HI] (1/s), then golden section
#: until the bracket is narrower than a factor LAM_TOL (at most LAM_ITERS steps). The optimal μ
#: varies by a few % across such a bracket; any λ in it gives a valid certificate.
LAM_LO, LAM_HI, LAM_GRID, LAM_ITERS, LAM_TOL = 1e-2, 1e2, 9, 10, 1.1
_LAM_HINT_STEP = 1.3
_GOLD = (math.sqrt(5.0) - 1.0) / 2.0

_A = np.array([[0.0, 1.0], [0.0, 0.0]])
_BV = np.array([[0.0], [1.0]])
_C = np.array([[0.0, 1.0]])
_E22 = np.array([[0.0, 0.0], [0.0, 1.0]])
_I2 = np.eye(2)
_ACCEPT = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


class GainsError(RuntimeError):
    """Base of the gain manager's run-time failures."""


class InfeasibleError(GainsError):
    """No gains meet the request; names the constraint group that binds and what to relax.

    axis: "x" | "y" | "theta"; binding: groups whose removal alone makes the problem
    feasible (empty if none does); relax: one piece of advice per binding group; status:
    the solver's status of the full problem.
    """

    def __init__(self, axis: str, status: str, binding: tuple[str, ...], described: tuple[str, ...],
                 relax: tuple[str, ...]) -> None:
        self.axis, self.status, self.binding, self.relax = axis, status, binding, relax
        if len(binding) == 1:
            msg = (f"{axis}-axis gain synthesis is infeasible (solver status {status}): {described[0]} binds "
                   f"(the problem is feasible without it); relax: {relax[0]}.")
        elif binding:
            msg = (f"{axis}-axis gain synthesis is infeasible (solver status {status}): {', or '.join(described)} "
                   f"binds (dropping any one of them makes it feasible); relax: {'; or '.join(relax)}.")
        else:
            msg = (f"{axis}-axis gain synthesis is infeasible (solver status {status}) and no single "
                   f"constraint group explains it; relax several of: {', '.join(described)}.")
        super().__init__(msg)


class CertificateError(GainsError):
    """A certificate failed its numpy re-check; `failures` lists every failed item."""

    def __init__(self, failures: list[str]) -> None:
        self.failures = list(failures)
        more = f" (and {len(failures) - 1} more: {'; '.join(failures[1:])})" if len(failures) > 1 else ""
        super().__init__(f"certificate check failed: {failures[0]}{more}.")


def solver_name(solver: str) -> str:
    """'clarabel' | 'scs' (any case) → the cvxpy solver name; ValueError otherwise."""
    s = str(solver).upper()
    if s not in SDP_MARGIN:
        raise ValueError(f"solver must be clarabel or scs, got {solver!r}.")
    return s


# ----------------------------------------------------------------------------- plant maps


def load_mismatch(plant: PlantParams, m_nom: float, load_range: tuple[float, float]) -> dict[str, tuple[float, float]]:
    """Input-gain mismatch interval (b_min, b_max) per axis, b = M0,nom/M0,true (dimensionless).

    x, y: (M + m_nom)/(M + m); θ: (I0 + m_nom r0²)/(I0 + m r0²); m over load_range (kg).
    b_min is reached at the heaviest load, b_max at the lightest.
    """
    lo, hi = load_range
    lin = (plant.M + m_nom) / (plant.M + hi), (plant.M + m_nom) / (plant.M + lo)
    ang = ((plant.I0 + m_nom * plant.r0**2) / (plant.I0 + hi * plant.r0**2),
           (plant.I0 + m_nom * plant.r0**2) / (plant.I0 + lo * plant.r0**2))
    return {"x": lin, "y": lin, "theta": ang}


def wheel_force_bound(plant: PlantParams, m_nom: float, acc_x: float, acc_y: float, acc_theta: float) -> float:
    """Worst case over θ of max_i |f_i| (N) for |Ẍ_cmd| ≤ (acc_x, acc_y, acc_theta) per axis.

    The controller sends u = B⁻¹(θ) M0,nom Ẍ_cmd with B⁻¹ = Bᵀ diag(2/3, 2/3, 1/(3l²)) (the
    corrected B), i.e. f_i = (2/3)(−sin φ_i F_x + cos φ_i F_y) + F_θ/(3l), F = M0,nom Ẍ_cmd,
    φ_i = θ + 2π(i−1)/3. Over θ the first term reaches (2/3)·|(F_x, F_y)|, so
    |f_i| ≤ (2/3)(M + m_nom)·hypot(acc_x, acc_y) + (I0 + m_nom r0²)·acc_theta/(3l), attained
    for some θ and signs. Accelerations in m/s² (x, y) and rad/s² (θ).
    """
    m_t = plant.M + m_nom
    i_t = plant.I0 + m_nom * plant.r0**2
    return (2.0 / 3.0) * m_t * math.hypot(acc_x, acc_y) + i_t * acc_theta / (3.0 * plant.l)


def axis_budgets(plant: PlantParams, m_nom: float, f_max: float, acc_plan: float, alpha_plan: float,
                 theta_share: float) -> dict[str, float]:
    """Per-axis feedback-acceleration budgets u (m/s², m/s², rad/s²) from a wheel-force limit f_max (N).

    The feedforward M0,nom Ẍ_d of the reference class takes f_ff = wheel_force_bound(acc_plan,
    acc_plan, alpha_plan) of every wheel; θ gets theta_share of the rest and x, y (equal
    budgets) the remainder, so by the triangle inequality on `wheel_force_bound`
    f_ff + (2/3)(M+m_nom)·hypot(u_x, u_y) + I_nom u_θ/(3l) = f_max. ValueError if the
    feedforward alone reaches f_max.
    """
    f_ff = wheel_force_bound(plant, m_nom, acc_plan, acc_plan, alpha_plan)
    budget = f_max - f_ff
    if budget <= 0:
        raise ValueError(f"the reference feedforward alone needs {f_ff:.1f} N per wheel, at or above f_max = "
                         f"{f_max} N; lower acc_plan/alpha_plan or raise f_max.")
    i_t = plant.I0 + m_nom * plant.r0**2
    u_th = theta_share * budget * 3.0 * plant.l / i_t
    u_lin = (1.0 - theta_share) * budget * 3.0 / (2.0 * math.sqrt(2.0) * (plant.M + m_nom))
    return {"x": u_lin, "y": u_lin, "theta": u_th}


def box_vertices(init_error: tuple[float, float]) -> tuple[tuple[float, float], ...]:
    """Vertices of the initial-error box |e1| ≤ ē1, |e2| ≤ ē2 that a symmetric ellipsoid must contain."""
    e1, e2 = abs(float(init_error[0])), abs(float(init_error[1]))
    if e1 == 0.0 and e2 == 0.0:
        return ()
    if e1 == 0.0 or e2 == 0.0:
        return ((e1, e2),)
    return ((e1, e2), (e1, -e2))


# ----------------------------------------------------------------------------- certificates


@dataclass(frozen=True)
class ReferenceClass:
    """What a certificate covers.

    a_plan (rad/s), alpha_plan (rad/s²): bounds on |θ̇_d|, |θ̈_d| (0, 0 for a heading step);
    acc_plan (m/s²): bound on |ẍ_d| and |ÿ_d|; init_error, init_error_lin: half-widths
    (ē1, ē2) of the initial-error box on θ (rad, rad/s) and on x, y (m, m/s); load_range
    (kg): the true loads covered; m_nom (kg): the load the controller's M0 assumes.
    """

    a_plan: float
    alpha_plan: float
    acc_plan: float
    init_error: tuple[float, float]
    init_error_lin: tuple[float, float]
    load_range: tuple[float, float]
    m_nom: float

    def describe(self) -> str:
        return (f"|θ̇_d| ≤ {self.a_plan:.4g} rad/s, |θ̈_d| ≤ {self.alpha_plan:.4g} rad/s², "
                f"|ẍ_d|, |ÿ_d| ≤ {self.acc_plan:.4g} m/s², initial |e_θ| ≤ {self.init_error[0]:.4g} rad, "
                f"|ė_θ| ≤ {self.init_error[1]:.4g} rad/s, |e_xy| ≤ {self.init_error_lin[0]:.4g} m, "
                f"|ė_xy| ≤ {self.init_error_lin[1]:.4g} m/s, loads {self.load_range[0]:g}–{self.load_range[1]:g} kg "
                f"(controller nominal {self.m_nom:g} kg)")


@dataclass(frozen=True, eq=False)
class AxisCertificate:
    """One axis: gains, invariant ellipsoid and the data it was certified against.

    kp (1/s²), kd (1/s); W (2×2: [e1, e2] units², the ellipsoid ξᵀW⁻¹ξ ≤ 1); alpha: decay
    rate (1/s) imposed at both vertices; lam: S-procedure multiplier (1/s; 0 = no
    disturbance); b_min, b_max: input-gain interval; vertices: initial errors (e1, e2) the
    ellipsoid contains; ref_accel: bound on the reference acceleration |r̈| (axis units/s²;
    the disturbance at b is |w| ≤ |b − 1|·ref_accel); y_req: required bound on
    |e2|; u_max: feedback-acceleration cap (None = none); pole_max: pole-region radius
    (rad/s, None = none); status: solver status; solves: SDP solves spent on this axis.
    """

    axis: str
    kp: float
    kd: float
    W: np.ndarray
    alpha: float
    lam: float
    b_min: float
    b_max: float
    vertices: tuple[tuple[float, float], ...]
    ref_accel: float
    y_req: float
    u_max: float | None = None
    pole_max: float | None = None
    status: str = cp.OPTIMAL
    solves: int = 0

    def w_bound(self, b: float) -> float:
        """Disturbance bound |w| ≤ |b − 1|·ref_accel at input gain b (axis units/s²)."""
        return abs(b - 1.0) * self.ref_accel

    @property
    def w_max(self) -> float:
        """Largest disturbance bound over the interval (at a vertex)."""
        return max(self.w_bound(self.b_min), self.w_bound(self.b_max))

    @property
    def K(self) -> np.ndarray:
        """[kp, kd] as a 1×2 array."""
        return np.array([[self.kp, self.kd]])

    @property
    def y_bound(self) -> float:
        """Certified bound on |e2| = √W22 (axis units/s)."""
        return math.sqrt(max(float(self.W[1, 1]), 0.0))

    @property
    def e1_bound(self) -> float:
        """Certified bound on |e1| = √W11 (axis units)."""
        return math.sqrt(max(float(self.W[0, 0]), 0.0))

    @property
    def effort(self) -> float:
        """Certified peak feedback acceleration |K ξ| = √(K W Kᵀ) (axis units/s²)."""
        return math.sqrt(max(float((self.K @ self.W @ self.K.T)[0, 0]), 0.0))

    def to_dict(self) -> dict:
        return {"axis": self.axis, "kp": self.kp, "kd": self.kd, "W": self.W.tolist(), "alpha": self.alpha,
                "lam": self.lam, "b_range": [self.b_min, self.b_max], "init_vertices": [list(v) for v in self.vertices],
                "ref_accel": self.ref_accel, "w_max": self.w_max, "y_required": self.y_req, "y_bound": self.y_bound,
                "e1_bound": self.e1_bound, "effort": self.effort, "u_max": self.u_max, "pole_max": self.pole_max,
                "status": self.status, "solves": self.solves}


@dataclass(frozen=True, eq=False)
class Certificate:
    """Gains with what they are proven to do (see the module docstring).

    gains: the Gains to hand the controller (negative diagonals, eq. 6); axes: the three
    AxisCertificates; reference: the class covered; a: the safe rate (rad/s);
    theta_rate_bound: certified bound on |θ̇| = a_plan + √W22,θ (rad/s); wheel_force_bound:
    certified peak wheel force (N) from feedforward plus feedback; f_max: the wheel-force
    limit imposed (N, None = none); plant: the nominal robot parameters (M, l, I0, r0; its
    load is not used); control_hz: rate the sampled loop was checked at (None = not);
    solver, status ("optimal", or "optimal_inaccurate" accepted by the check), solve_time_s:
    wall time of the synthesis (s), solves: SDP solves.
    """

    gains: Gains
    axes: dict[str, AxisCertificate]
    reference: ReferenceClass
    a: float
    theta_rate_bound: float
    wheel_force_bound: float
    f_max: float | None
    plant: PlantParams
    control_hz: int | None
    solver: str
    status: str
    solve_time_s: float
    solves: int

    @property
    def Kp(self) -> np.ndarray:
        return self.gains.Kp

    @property
    def Kd(self) -> np.ndarray:
        return self.gains.Kd

    @property
    def W(self) -> dict[str, np.ndarray]:
        return {k: v.W for k, v in self.axes.items()}

    @property
    def alpha(self) -> dict[str, float]:
        return {k: v.alpha for k, v in self.axes.items()}

    @property
    def y(self) -> dict[str, float]:
        """Certified velocity-error bounds per axis (m/s, m/s, rad/s)."""
        return {k: v.y_bound for k, v in self.axes.items()}

    @property
    def a_plan(self) -> float:
        return self.reference.a_plan

    @property
    def alpha_plan(self) -> float:
        return self.reference.alpha_plan

    def to_dict(self) -> dict:
        r = self.reference
        return {
            "kp": list(self.gains.kp), "kd": list(self.gains.kd), "source": self.gains.source,
            "a": self.a, "theta_rate_bound": self.theta_rate_bound, "wheel_force_bound": self.wheel_force_bound,
            "f_max": self.f_max, "control_hz": self.control_hz,
            "reference": {"a_plan": r.a_plan, "alpha_plan": r.alpha_plan, "acc_plan": r.acc_plan,
                          "init_error": list(r.init_error), "init_error_lin": list(r.init_error_lin),
                          "load_range": list(r.load_range), "m_nom": r.m_nom},
            "axes": {k: v.to_dict() for k, v in self.axes.items()},
            "solver": self.solver, "status": self.status, "solve_time_s": self.solve_time_s, "solves": self.solves,
        }


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _eigmax(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(_sym(M))[-1])


def _eigmin(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(_sym(M))[0])


def sampled_matrix(kp: float, kd: float, b: float, control_hz: float) -> np.ndarray:
    """Closed-loop error map over one control period T = 1/control_hz with the command held (ZOH).

    ξ[k+1] = (Φ + b Γ K) ξ[k], Φ = [[1, T], [0, 1]], Γ = [T²/2, T]ᵀ: exact for the θ axis of
    the twin (the torque, hence θ̈, is constant over a hold).
    """
    T = 1.0 / control_hz
    return np.array([[1.0, T], [0.0, 1.0]]) + b * np.array([[T * T / 2.0], [T]]) @ np.array([[kp, kd]])


def check_axis(ac: AxisCertificate, control_hz: float | None = None) -> list[str]:
    """Re-check one axis in numpy; returns the failed items (empty = valid).

    All LMIs are evaluated in coordinates normalised by D = diag(√W11, √W22) (a congruence,
    so definiteness is unchanged) and must hold with CHECK_MARGIN; bounds must hold exactly.
    """
    f: list[str] = []
    W = np.asarray(ac.W, dtype=float)
    K = ac.K
    if W.shape != (2, 2) or not np.all(np.isfinite(W)) or not all(math.isfinite(v) for v in (ac.kp, ac.kd)):
        return ["W and K must be finite (W 2×2)"]
    if abs(W[0, 1] - W[1, 0]) > 1e-12 * max(1.0, float(np.abs(W).max())):
        f.append("W is not symmetric")
    if not (ac.kp < 0 and ac.kd < 0):
        f.append(f"gains must be negative (eq. 6), got kp = {ac.kp:.6g}, kd = {ac.kd:.6g}")
    if not (W[0, 0] > 0 and W[1, 1] > 0):
        return f + ["W is not positive definite (non-positive diagonal)"]
    d = np.sqrt(np.diag(W))
    D, Di = np.diag(d), np.diag(1.0 / d)
    Wn = _sym(Di @ W @ Di)
    lmin = _eigmin(Wn)
    if lmin <= CHECK_MARGIN:
        return f + [f"W is not positive definite (normalised min eigenvalue {lmin:.3g})"]
    for b in (ac.b_min, ac.b_max):
        Acl = _A + b * _BV @ K
        An = Di @ Acl @ D
        L = An @ Wn + Wn @ An.T
        e = _eigmax(L + 2.0 * ac.alpha * Wn)
        if e > -CHECK_MARGIN:
            f.append(f"decay LMI (α = {ac.alpha:.4g}) fails at b = {b:.4g} (max eigenvalue {e:.3g})")
        wb = ac.w_bound(b)
        if ac.w_max > 0:  # else the decay LMI already makes the ellipsoid invariant
            if not ac.lam > 0:
                f.append(f"S-procedure multiplier λ must be > 0, got {ac.lam}")
            elif wb > 0:
                g = Di @ _BV * wb  # congruence diag(D⁻¹, w̄) of [[..., B_v], [B_vᵀ, −λ/w̄²]]
                S = np.block([[L + ac.lam * Wn, g], [g.T, -ac.lam * np.ones((1, 1))]])
                e = _eigmax(S)
                if e > -CHECK_MARGIN:
                    f.append(f"invariance LMI (S-procedure, λ = {ac.lam:.4g}, w̄ = {wb:.4g}) fails at "
                             f"b = {b:.4g} (max eigenvalue {e:.3g})")
            else:
                e = _eigmax(L + ac.lam * Wn)
                if e > -CHECK_MARGIN:
                    f.append(f"invariance LMI (λ = {ac.lam:.4g}, w̄ = 0) fails at b = {b:.4g} (max eigenvalue {e:.3g})")
        if ac.pole_max is not None:
            q = ac.pole_max / 2.0
            AW = An @ Wn
            disc = np.block([[-q * Wn, q * Wn + AW], [q * Wn + AW.T, -q * Wn]])
            e = _eigmax(disc)
            if e > -CHECK_MARGIN:
                f.append(f"pole-region LMI (|s| ≤ {ac.pole_max:.4g}) fails at b = {b:.4g} (max eigenvalue {e:.3g})")
        ev = np.linalg.eigvals(Acl)
        if not float(ev.real.max()) < 0 or float(ev.real.max()) > -ac.alpha * (1.0 - 1e-6):
            f.append(f"closed loop at b = {b:.4g} is not Hurwitz with decay {ac.alpha:.4g} (poles {ev})")
        if ac.pole_max is not None and float(np.abs(ev).max()) > ac.pole_max * (1.0 + 1e-9):
            f.append(f"closed-loop pole |s| = {np.abs(ev).max():.4g} beyond {ac.pole_max:.4g} rad/s at b = {b:.4g}")
    for v in ac.vertices:
        z = Di @ np.array(v, dtype=float)
        M = np.block([[np.ones((1, 1)), z[None, :]], [z[:, None], Wn]])
        e = _eigmin(M)
        if e < CHECK_MARGIN:
            f.append(f"initial error {v} is not inside the ellipsoid (min eigenvalue {e:.3g})")
    if not W[1, 1] <= ac.y_req**2:
        f.append(f"velocity-error bound √W22 = {ac.y_bound:.6g} exceeds the required y = {ac.y_req:.6g}")
    if ac.u_max is not None:
        z = (K @ W @ Di) / ac.u_max  # congruence diag(1/u, D⁻¹) of [[u², Y], [Yᵀ, W]], Y = K W
        M = np.block([[np.ones((1, 1)), z], [z.T, Wn]])
        e = _eigmin(M)
        if e < CHECK_MARGIN:
            f.append(f"effort LMI fails: peak feedback acceleration {ac.effort:.4g} vs cap {ac.u_max:.4g}")
    if control_hz is not None:
        for b in np.linspace(ac.b_min, ac.b_max, 9):
            rho = float(np.abs(np.linalg.eigvals(sampled_matrix(ac.kp, ac.kd, float(b), control_hz))).max())
            if not rho < 1.0:
                f.append(f"sampled loop at {control_hz:g} Hz unstable at b = {b:.4g} (spectral radius {rho:.4g})")
                break
    return f


def check_certificate(cert: Certificate) -> Certificate:
    """Re-check a certificate in numpy; return it, or raise CertificateError listing every failure.

    Per axis `check_axis`; then consistency: the gains are the axes' gains, the b intervals
    follow from the load interval, the stored |θ̇| and wheel-force bounds are recomputed from
    W and K, |θ̇| ≤ a_plan + √W22,θ ≤ a, and the wheel-force bound ≤ f_max when imposed.
    """
    f: list[str] = []
    if set(cert.axes) != set(AXES):
        raise CertificateError([f"axes must be {AXES}, got {tuple(cert.axes)}"])
    for i, name in enumerate(AXES):
        ac = cert.axes[name]
        f += [f"{name}: {m}" for m in check_axis(ac, cert.control_hz)]
        if cert.gains.kp[i] != ac.kp or cert.gains.kd[i] != ac.kd:
            f.append(f"{name}: published gains differ from the certified ones")
    r = cert.reference
    b = load_mismatch(cert.plant, r.m_nom, r.load_range)
    for name in AXES:
        ac = cert.axes[name]
        if not (ac.b_min <= b[name][0] * (1 + 1e-12) and ac.b_max >= b[name][1] * (1 - 1e-12)):
            f.append(f"{name}: b interval [{ac.b_min:.4g}, {ac.b_max:.4g}] does not cover the loads {r.load_range} kg")
    th = cert.axes["theta"]
    bound = r.a_plan + th.y_bound
    if not math.isclose(bound, cert.theta_rate_bound, rel_tol=1e-9, abs_tol=1e-12):
        f.append(f"stated |θ̇| bound {cert.theta_rate_bound:.6g} differs from a_plan + √W22 = {bound:.6g}")
    if not bound <= cert.a:
        f.append(f"certified |θ̇| ≤ {bound:.6g} exceeds a = {cert.a:.6g}")
    for name, acc in (("x", r.acc_plan), ("y", r.acc_plan), ("theta", r.alpha_plan)):
        if cert.axes[name].ref_accel < acc:
            f.append(f"{name}: reference-acceleration bound {cert.axes[name].ref_accel:.4g} is below the "
                     f"class's {acc:.4g}")
    fw = _wheel_force_of(cert.plant, r, cert.axes)
    if not math.isclose(fw, cert.wheel_force_bound, rel_tol=1e-9):
        f.append(f"stated wheel-force bound {cert.wheel_force_bound:.6g} N differs from the recomputed {fw:.6g} N")
    if cert.f_max is not None and not fw <= cert.f_max:
        f.append(f"certified wheel force {fw:.6g} N exceeds f_max = {cert.f_max:.6g} N")
    if f:
        raise CertificateError(f)
    return cert


def _wheel_force_of(plant: PlantParams, r: ReferenceClass, axes: dict[str, AxisCertificate]) -> float:
    return wheel_force_bound(plant, r.m_nom, r.acc_plan + axes["x"].effort, r.acc_plan + axes["y"].effort,
                             r.alpha_plan + axes["theta"].effort)


# ----------------------------------------------------------------------------- SDPs


@dataclass
class _Point:
    """One SDP solve: status, objective value (inf unless accepted), solution, solver time (s)."""

    status: str
    value: float
    sol: tuple = ()
    lam: float = 0.0


def _run(prob: cp.Problem, solver: str) -> str:
    """Solve `prob` with `solver` (its options from _SOLVER_OPTS), solver warnings silenced; the status, or
    "solver_error" when the solver itself fails (the caller then has no point)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            prob.solve(solver=solver, **_SOLVER_OPTS[solver])
        except cp.error.SolverError:
            return "solver_error"
    return prob.status


def _containment(corner, x0, W) -> cp.Constraint:
    """[[corner, x0ᵀ], [x0, W]] ⪰ 0, i.e. x0ᵀ W⁻¹ x0 ≤ corner (corner a 1×1 expression)."""
    return cp.bmat([[corner, cp.reshape(x0, (1, 2), order="C")], [cp.reshape(x0, (2, 1), order="C"), W]]) >> 0


class _SynthesisSDP:
    """The per-axis synthesis SDP in solver-scaled coordinates, compiled once (DPP), re-solved.

    Scaled state ξ̃ = D⁻¹ξ, D = diag(d1, d2): Ã = r N (r = d2/d1), B̃ = B_v/d2, so with
    W̃ = D⁻¹WD⁻¹ and Ỹ = K D W̃ every term is O(1). Parameters: r, g_i = b_i/d2 (vertices),
    al2 = 2α, lam = λ, wl_i = (w̄(b_i)/d2)²/λ, q = pole_max/2, xi0 = D⁻¹ξ0, y2 = (y/d2)², u2 = u²
    (physical: Ỹ W̃⁻¹ Ỹᵀ = K W Kᵀ), delta = margin.
    """

    def __init__(self, n_vertices: int, groups: frozenset[str]) -> None:
        self.groups = groups
        W = self.W = cp.Variable((2, 2), symmetric=True)
        Y = self.Y = cp.Variable((1, 2))
        mu = self.mu = cp.Variable(nonneg=True)
        self.r = cp.Parameter(nonneg=True, value=1.0)
        self.g = (cp.Parameter(nonneg=True, value=1.0), cp.Parameter(nonneg=True, value=1.0))
        self.al2 = cp.Parameter(nonneg=True, value=0.0)
        self.lam = cp.Parameter(nonneg=True, value=1.0)
        self.wl = (cp.Parameter(nonneg=True, value=0.0), cp.Parameter(nonneg=True, value=0.0))
        self.q = cp.Parameter(nonneg=True, value=1.0)
        self.delta = cp.Parameter(nonneg=True, value=1e-6)
        self.y2 = cp.Parameter(pos=True, value=1.0)
        self.u2 = cp.Parameter(pos=True, value=1.0)
        self.xi0 = tuple(cp.Parameter(2, value=np.zeros(2)) for _ in range(n_vertices))
        dI2 = self.delta * _I2
        cons = [W >> dI2, cp.bmat([[cp.reshape(mu, (1, 1), order="C"), Y], [Y.T, W]]) >> 0]
        for g, wl in zip(self.g, self.wl, strict=True):
            AW = self.r * (_A @ W) + g * (_BV @ Y)
            L = AW + AW.T
            if "decay" in groups:
                cons.append(L + self.al2 * W << -dI2)
            if "invariance" in groups:
                cons.append(L + self.lam * W + wl * _E22 << -dI2)
            if "pole-region" in groups:
                qW = self.q * W
                cons.append(cp.bmat([[-qW, qW + AW], [qW + AW.T, -qW]]) << -self.delta * np.eye(4))
        if "initial-set" in groups:
            one = cp.reshape(1.0 - self.delta, (1, 1), order="C")
            for x0 in self.xi0:
                cons.append(_containment(one, x0, W))
        if "output-peak" in groups:
            cons.append(cp.bmat([[cp.reshape(self.y2 - self.delta, (1, 1), order="C"), _C @ W], [W @ _C.T, W]]) >> 0)
        if "wheel-force" in groups:
            cons.append(mu <= self.u2)
        self.prob = cp.Problem(cp.Minimize(mu), cons)

    def solve(self, solver: str) -> _Point:
        st = _run(self.prob, solver)
        if st in _ACCEPT and self.W.value is not None and self.Y.value is not None:
            return _Point(st, float(self.mu.value), (self.W.value.copy(), self.Y.value.copy()), float(self.lam.value))
        return _Point(st, math.inf)


class _AnalysisSDP:
    """For FIXED gains: W̃ only. Minimise W̃22 (the velocity-error peak) subject to the Lyapunov or
    S-procedure invariance LMI at both vertices and containment; or (feasibility=True) decide
    whether a common Lyapunov function with decay α exists (W̃ ⪰ I, homogeneous).

    Parameters: r = d2/d1, kb_i = b_i·[kp d1/d2, kd] (scaled gains times the vertex), al2,
    lam, wl_i = (w̄(b_i)/d2)²/λ, xi0, delta.
    """

    def __init__(self, n_vertices: int, dist: bool, feasibility: bool = False) -> None:
        W = self.W = cp.Variable((2, 2), symmetric=True)
        self.r = cp.Parameter(nonneg=True, value=1.0)
        self.kb = (cp.Parameter((1, 2), value=-np.ones((1, 2))), cp.Parameter((1, 2), value=-np.ones((1, 2))))
        self.al2 = cp.Parameter(nonneg=True, value=0.0)
        self.lam = cp.Parameter(nonneg=True, value=1.0)
        self.wl = (cp.Parameter(nonneg=True, value=0.0), cp.Parameter(nonneg=True, value=0.0))
        self.delta = cp.Parameter(nonneg=True, value=1e-6)
        self.xi0 = tuple(cp.Parameter(2, value=np.zeros(2)) for _ in range(n_vertices))
        dI2 = self.delta * _I2
        cons = [W >> (_I2 if feasibility else dI2)]
        for kb, wl in zip(self.kb, self.wl, strict=True):
            AW = self.r * (_A @ W) + _BV @ (kb @ W)
            L = AW + AW.T
            if dist:
                cons.append(L + self.lam * W + wl * _E22 << -dI2)
            else:
                cons.append(L + self.al2 * W << -dI2)
        one = cp.reshape(1.0 - self.delta, (1, 1), order="C")
        for x0 in self.xi0:
            cons.append(_containment(one, x0, W))
        self.prob = cp.Problem(cp.Minimize(0 if feasibility else W[1, 1]), cons)

    def solve(self, solver: str) -> _Point:
        st = _run(self.prob, solver)
        if st in _ACCEPT and self.W.value is not None:
            return _Point(st, float(self.W.value[1, 1]), (self.W.value.copy(),), float(self.lam.value))
        return _Point(st, math.inf)


def _canon(lam: float) -> float:
    """λ rounded in log so a golden-section probe equal to an earlier point hits the cache."""
    return math.exp(round(math.log(lam), 9))


def _line_search(evaluate: Callable[[float], _Point], hint: float | None = None) -> tuple[_Point | None, int]:
    """Minimise evaluate(λ).value over λ > 0 (inf = infeasible) in log λ; returns (best point, evaluations).

    From a hint (the last optimum): λ·{1/1.3, 1, 1.3}, walking downhill while the best is at an
    end, the stride squared at each step (at most 4 steps, inside [LAM_LO, LAM_HI]). Otherwise
    a log grid of LAM_GRID points on [LAM_LO, LAM_HI], refined once by the geometric midpoints
    if none is feasible. Then golden section on the bracket around the best point until it is
    narrower than a factor LAM_TOL (two infeasible probes keep the side holding the best
    point). None if no λ was feasible.
    """
    cache: dict[float, _Point] = {}

    def f(lam: float) -> float:
        lam = _canon(lam)
        if lam not in cache:
            cache[lam] = evaluate(lam)
        return cache[lam].value

    def best() -> float:
        return min(cache, key=lambda k: cache[k].value)

    bracket = None
    if hint is not None and math.isfinite(hint) and hint > 0:
        step = _LAM_HINT_STEP
        pts = [hint / step, hint, hint * step]
        vals = [f(p) for p in pts]
        for _ in range(4):
            i = int(np.argmin(vals))
            if not math.isfinite(vals[i]):
                break
            if i == 1:
                bracket = (pts[0], pts[2])
                break
            step = step * step  # the optimum moved (a new load interval): widen the stride
            pts = [pts[0] / step, pts[0], pts[1]] if i == 0 else [pts[1], pts[2], pts[2] * step]
            if not LAM_LO <= pts[0 if i == 0 else 2] <= LAM_HI:
                break
            vals = [f(p) for p in pts]
    if bracket is None:
        grid = list(np.geomspace(LAM_LO, LAM_HI, LAM_GRID))
        vals = [f(g) for g in grid]
        if not any(math.isfinite(v) for v in vals):
            mids = [math.sqrt(grid[i] * grid[i + 1]) for i in range(len(grid) - 1)]
            for m in mids:
                f(m)
            grid = sorted(grid + mids)
        if not math.isfinite(cache[best()].value):
            return None, len(cache)
        grid = sorted({_canon(g) for g in grid} | set(cache))
        i = grid.index(best())
        bracket = (grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)])
    lo, hi = math.log(bracket[0]), math.log(bracket[1])
    c, d = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
    for _ in range(LAM_ITERS):
        if hi - lo <= math.log(LAM_TOL):
            break
        fc, fd = f(math.exp(c)), f(math.exp(d))
        if not (math.isfinite(fc) or math.isfinite(fd)):
            lb = math.log(best())
            if lb < c:
                hi = d
            elif lb > d:
                lo = c
            else:
                lo, hi = c, d
        elif fc <= fd:
            hi = d
        else:
            lo = c
        c, d = hi - _GOLD * (hi - lo), lo + _GOLD * (hi - lo)
    p = cache[best()]
    return (p if math.isfinite(p.value) else None), len(cache)


@dataclass(frozen=True)
class _AxisSpec:
    """One axis's synthesis request (physical units); groups: the constraint groups imposed."""

    axis: str
    b_min: float
    b_max: float
    vertices: tuple[tuple[float, float], ...]
    y: float
    ref_accel: float
    alpha: float
    u_max: float | None
    pole_max: float | None

    @property
    def groups(self) -> frozenset[str]:
        g = {"decay", "output-peak"}
        if self.vertices:
            g.add("initial-set")
        if max(self.w) > 0:
            g.add("invariance")
        if self.u_max is not None:
            g.add("wheel-force")
        if self.pole_max is not None:
            g.add("pole-region")
        return frozenset(g)

    @property
    def w(self) -> tuple[float, float]:
        """Disturbance bounds |b_i − 1|·ref_accel at the two vertices."""
        return abs(self.b_min - 1.0) * self.ref_accel, abs(self.b_max - 1.0) * self.ref_accel

    def scaling(self) -> tuple[float, float]:
        e1 = max((abs(v[0]) for v in self.vertices), default=0.0)
        return (e1 if e1 > 0 else self.y * 1.0), self.y


# ----------------------------------------------------------------------------- analysis results


@dataclass(frozen=True, eq=False)
class StepAnalysis:
    """Heading steps (reference at rest after the step, robot at rest on the old heading).

    rate_per_rad: certified peak |θ̇| per rad of step (1/s; the bound is linear in the
    step); step: the step analysed (rad) and theta_rate_bound its bound (rad/s);
    max_safe_step: the largest step certified to keep |θ̇| ≤ a (rad); certificate: the
    θ-axis certificate for a unit step (W scales with step²).
    """

    rate_per_rad: float
    step: float
    theta_rate_bound: float
    max_safe_step: float
    certificate: AxisCertificate


@dataclass(frozen=True, eq=False)
class RateLimitedAnalysis:
    """The rate-limited class: per axis the smallest certifiable velocity-error bound.

    axes: AxisCertificates (y_bound = smallest √W22 found); theta_rate_bound = a_plan + y_θ
    (rad/s); certified: theta_rate_bound ≤ a; max_a_plan: the largest a_plan this would still
    certify, a − y_θ (rad/s; y_θ does not depend on a_plan).
    """

    axes: dict[str, AxisCertificate]
    theta_rate_bound: float
    certified: bool
    max_a_plan: float


@dataclass(frozen=True, eq=False)
class Analysis:
    """What the sound analysis certifies for GIVEN gains (e.g. the paper presets).

    decay: per axis the largest decay rate (1/s) with one quadratic Lyapunov function over
    the whole load interval; step, rate_limited: see their classes; solve_time_s, solves.
    """

    name: str
    gains: Gains
    a: float
    reference: ReferenceClass
    decay: dict[str, float]
    step: StepAnalysis
    rate_limited: RateLimitedAnalysis
    solver: str
    solve_time_s: float
    solves: int

    def to_dict(self) -> dict:
        r, s, rl = self.reference, self.step, self.rate_limited
        return {
            "name": self.name, "kp": list(self.gains.kp), "kd": list(self.gains.kd), "a": self.a,
            "load_range": list(r.load_range), "m_nom": r.m_nom, "decay": self.decay,
            "step": {"rate_per_rad": s.rate_per_rad, "step": s.step, "theta_rate_bound": s.theta_rate_bound,
                     "max_safe_step": s.max_safe_step, "certified": s.theta_rate_bound <= self.a},
            "rate_limited": {"a_plan": r.a_plan, "alpha_plan": r.alpha_plan, "acc_plan": r.acc_plan,
                             "init_error": list(r.init_error), "init_error_lin": list(r.init_error_lin),
                             "y": {k: v.y_bound for k, v in rl.axes.items()},
                             "lam": {k: v.lam for k, v in rl.axes.items()},
                             "theta_rate_bound": rl.theta_rate_bound, "certified": rl.certified,
                             "max_a_plan": rl.max_a_plan},
            "solver": self.solver, "solve_time_s": self.solve_time_s, "solves": self.solves,
        }


# ----------------------------------------------------------------------------- synthesizer


def _finite(name: str, v: float, lo: float | None = None, strict: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}.")
    if lo is not None and (v < lo or (strict and v == lo)):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {lo}, got {v!r}.")
    return float(v)


def _pair(name: str, v) -> tuple[float, float]:
    try:
        t = tuple(float(x) for x in v)
    except TypeError as exc:
        raise ValueError(f"{name} must be two numbers, got {v!r}.") from exc
    if len(t) != 2 or not all(math.isfinite(x) and x >= 0 for x in t):
        raise ValueError(f"{name} must be two finite numbers >= 0, got {v!r}.")
    return t  # type: ignore[return-value]


class GainSynthesizer:
    """Per-axis robust gain synthesis with parameterised SDPs built once and re-solved.

    plant: the robot (M, l, I0, r0; its load is ignored, loads come per call); m_nom: the
    load (kg) the controller's nominal M0 assumes; solver: "clarabel" (default) or "scs";
    control_hz: the control rate the sampled loop is checked at and the default pole bound
    (rad/s) derives from. Each problem structure (number of initial-error vertices, groups)
    is compiled on first use and then re-solved with new Parameter values; the last optimal
    λ per axis seeds the next line search. Not thread-safe.
    """

    def __init__(self, plant: PlantParams | None = None, m_nom: float = DEFAULT_M_NOM, solver: str = "clarabel",
                 control_hz: int = CONTROL_HZ) -> None:
        self.plant = (plant or PlantParams()).validate()
        self.m_nom = _finite("m_nom (kg)", m_nom, 0.0)
        self.solver = solver_name(solver)
        self.control_hz = int(control_hz)
        if self.control_hz <= 0:
            raise ValueError(f"control_hz must be > 0, got {control_hz!r}.")
        self._synth: dict[tuple, _SynthesisSDP] = {}
        self._anal: dict[tuple, _AnalysisSDP] = {}
        self._lam_hint: dict[tuple, float] = {}

    @property
    def compiled(self) -> int:
        """Number of distinct SDPs compiled so far (re-solves do not add any)."""
        return len(self._synth) + len(self._anal)

    # -- synthesis --------------------------------------------------------------------

    def _sdp(self, nv: int, groups: frozenset[str]) -> _SynthesisSDP:
        key = (nv, groups)
        if key not in self._synth:
            self._synth[key] = _SynthesisSDP(nv, groups)
        return self._synth[key]

    def _solve_axis(self, spec: _AxisSpec, solver: str, groups: frozenset[str] | None = None,
                    use_hint: bool = True) -> tuple[_Point | None, int, str]:
        """Best point for spec with the given groups (default: all of spec's); (point, solves, status)."""
        groups = spec.groups if groups is None else groups
        sdp = self._sdp(len(spec.vertices), groups)
        d1, d2 = spec.scaling()
        delta = SDP_MARGIN[solver]
        sdp.r.value = d2 / d1
        sdp.g[0].value, sdp.g[1].value = spec.b_min / d2, spec.b_max / d2
        sdp.al2.value = 2.0 * spec.alpha
        sdp.delta.value = delta
        sdp.y2.value = (spec.y / d2) ** 2
        sdp.u2.value = (spec.u_max**2 * (1.0 - delta)) if spec.u_max is not None else 1.0
        sdp.q.value = spec.pole_max / 2.0 if spec.pole_max is not None else 1.0
        for p, v in zip(sdp.xi0, spec.vertices, strict=True):
            p.value = np.array([v[0] / d1, v[1] / d2])
        w_s = [w / d2 for w in spec.w]
        if "invariance" not in groups:
            pt = sdp.solve(solver)
            return (pt if math.isfinite(pt.value) else None), 1, pt.status

        last_status = {"s": ""}
        rejected: list[str] = []
        verify = groups == spec.groups

        def evaluate(lam: float) -> _Point:
            sdp.lam.value = lam
            sdp.wl[0].value, sdp.wl[1].value = w_s[0] ** 2 / lam, w_s[1] ** 2 / lam
            pt = sdp.solve(solver)
            last_status["s"] = pt.status
            if verify and math.isfinite(pt.value) and (solver == "SCS" or pt.status != cp.OPTIMAL):
                # Only points that pass the numpy check compete (SCS can report optimal or
                # optimal_inaccurate for a point that violates an LMI). CLARABEL's optimal points
                # (margin 1e-6, interior point) are checked once, in check_certificate: 0.35 ms each.
                bad = check_axis(self._axis_certificate(spec, pt, 0), self.control_hz)
                if bad:
                    rejected[:] = bad
                    return _Point(pt.status, math.inf)
            return pt

        hkey = (spec.axis, groups)
        best, n = _line_search(evaluate, self._lam_hint.get(hkey) if use_hint else None)
        if best is not None:
            self._lam_hint[hkey] = best.lam
            return best, n, best.status
        if rejected:
            raise CertificateError([f"{spec.axis}: every solver-accepted λ failed the check, e.g. {rejected[0]}"])
        return None, n, last_status["s"] or cp.INFEASIBLE

    def _axis_certificate(self, spec: _AxisSpec, pt: _Point, solves: int) -> AxisCertificate:
        d1, d2 = spec.scaling()
        D = np.diag([d1, d2])
        Wt, Yt = pt.sol
        Wt = _sym(Wt)
        K = (Yt @ np.linalg.inv(Wt)) @ np.diag([1.0 / d1, 1.0 / d2])
        return AxisCertificate(
            axis=spec.axis, kp=float(K[0, 0]), kd=float(K[0, 1]), W=_sym(D @ Wt @ D), alpha=spec.alpha,
            lam=pt.lam if "invariance" in spec.groups else 0.0, b_min=spec.b_min, b_max=spec.b_max,
            vertices=spec.vertices, ref_accel=spec.ref_accel, y_req=spec.y, u_max=spec.u_max, pole_max=spec.pole_max,
            status=pt.status, solves=solves)

    def _describe(self, spec: _AxisSpec, group: str, unit: str) -> tuple[str, str]:
        """(what the group demands, how to relax it) for InfeasibleError."""
        th = spec.axis == "theta"
        e = spec.vertices[0] if spec.vertices else (0.0, 0.0)
        return {
            "decay": (f"the decay rate α = {spec.alpha:.4g} 1/s", "lower the decay rate (decay)"),
            "initial-set": (f"the initial-error containment (|e1| ≤ {abs(e[0]):.4g} {unit}, |e2| ≤ {abs(e[1]):.4g} "
                            f"{unit}/s)", "shrink the initial-error set (init_error)"),
            "output-peak": (f"the velocity-error peak |e2| ≤ y = {spec.y:.4g} {unit}/s",
                            "raise a or lower a_plan (y = margin·a − a_plan)" if th else "raise y_lin"),
            "wheel-force": (f"the wheel-force budget |Kξ| ≤ {spec.u_max or 0:.4g} {unit}/s²",
                            "raise f_max, lower acc_plan/alpha_plan or change theta_share"),
            "invariance": (f"invariance under the feedforward mismatch |w| ≤ {max(spec.w):.4g} {unit}/s²",
                           ("lower alpha_plan" if th else "lower acc_plan") + " or narrow the load interval"),
            "pole-region": (f"the pole region |s| ≤ {spec.pole_max or 0:.4g} rad/s",
                            "raise pole_max (needs a faster control rate)"),
        }[group]

    def _infeasible(self, spec: _AxisSpec, solver: str, status: str) -> InfeasibleError:
        unit = "rad" if spec.axis == "theta" else "m"
        binding = []
        for g in GROUPS:
            if g in spec.groups:
                pt, _, _ = self._solve_axis(spec, solver, spec.groups - {g}, use_hint=False)
                if pt is not None:
                    binding.append(g)
        groups = binding or [g for g in GROUPS if g in spec.groups]
        desc = tuple(self._describe(spec, g, unit)[0] for g in groups)
        relax = tuple(self._describe(spec, g, unit)[1] for g in binding)
        return InfeasibleError(spec.axis, status, tuple(binding), desc, relax)

    def solve(
        self,
        load_range: tuple[float, float] = DEFAULT_LOAD_RANGE,
        *,
        m_nom: float | None = None,
        a: float = SAFE_RATE,
        a_plan: float | None = None,
        alpha_plan: float = DEFAULT_ALPHA_PLAN,
        init_error: tuple[float, float] = DEFAULT_INIT_ERROR,
        y: float | None = None,
        margin: float = DEFAULT_MARGIN,
        decay: float = DEFAULT_DECAY,
        decay_lin: float = DEFAULT_DECAY_LIN,
        acc_plan: float = DEFAULT_ACC_PLAN,
        y_lin: float = DEFAULT_Y_LIN,
        init_error_lin: tuple[float, float] = DEFAULT_INIT_ERROR,
        f_max: float | None = DEFAULT_F_MAX,
        theta_share: float = DEFAULT_THETA_SHARE,
        pole_max: float | str | None = "auto",
        solver: str | None = None,
    ) -> Certificate:
        """Synthesise Kp, Kd for true loads in load_range (kg) and return the checked Certificate.

        m_nom: controller's nominal load (kg), default the synthesizer's; a: safe |θ̇| (rad/s);
        a_plan (rad/s, default 0.8 a), alpha_plan (rad/s²): the rate-limited heading class
        (0, 0 = a heading step, given as init_error); init_error: θ initial-error box
        (ē1 rad, ē2 rad/s); y: θ velocity-error bound (rad/s), default margin·a − a_plan;
        decay, decay_lin: α (1/s) on θ and on x, y; acc_plan (m/s²), y_lin (m/s), init_error_lin (m, m/s):
        the x/y class and bound; f_max: wheel-force limit (N) split by `axis_budgets` with
        theta_share (None = no bound); pole_max: pole-region radius (rad/s), "auto" = the
        control rate in rad/s, None = none; solver: override ("clarabel" | "scs").
        ValueError for a bad request; InfeasibleError; CertificateError (never returned).
        """
        t0 = time.perf_counter()
        solver = self.solver if solver is None else solver_name(solver)
        a = _finite("a (rad/s)", a, 0.0, strict=True)
        a_plan = 0.8 * a if a_plan is None else _finite("a_plan (rad/s)", a_plan, 0.0)
        alpha_plan = _finite("alpha_plan (rad/s²)", alpha_plan, 0.0)
        margin = _finite("margin", margin, 0.0, strict=True)
        if margin > 1.0:
            raise ValueError(f"margin must be in (0, 1], got {margin!r}.")
        y_th = margin * a - a_plan if y is None else _finite("y (rad/s)", y, 0.0, strict=True)
        if y_th <= 0:
            raise ValueError(f"a_plan = {a_plan:.4g} rad/s leaves no room for the tracking error under "
                             f"margin·a = {margin * a:.4g} rad/s; lower a_plan.")
        if a_plan + y_th > a * (1 + 1e-12):
            raise ValueError(f"a_plan + y = {a_plan + y_th:.4g} rad/s exceeds a = {a:.4g} rad/s.")
        decay = _finite("decay (1/s)", decay, 0.0)
        decay_lin = _finite("decay_lin (1/s)", decay_lin, 0.0)
        acc_plan = _finite("acc_plan (m/s²)", acc_plan, 0.0)
        y_lin = _finite("y_lin (m/s)", y_lin, 0.0, strict=True)
        init_error = _pair("init_error (rad, rad/s)", init_error)
        init_error_lin = _pair("init_error_lin (m, m/s)", init_error_lin)
        theta_share = _finite("theta_share", theta_share, 0.0, strict=True)
        if theta_share >= 1.0:
            raise ValueError(f"theta_share must be in (0, 1), got {theta_share!r}.")
        m_nom = self.m_nom if m_nom is None else _finite("m_nom (kg)", m_nom, 0.0)
        lo, hi = _pair("load_range (kg)", load_range)
        if lo > hi:
            raise ValueError(f"load_range must be (lo, hi) with lo <= hi, got {load_range!r}.")
        if pole_max == "auto":
            pole_max = float(self.control_hz)
        elif pole_max is not None:
            pole_max = _finite("pole_max (rad/s)", pole_max, 0.0, strict=True)
        budgets = None
        if f_max is not None:
            f_max = _finite("f_max (N)", f_max, 0.0, strict=True)
            budgets = axis_budgets(self.plant, m_nom, f_max, acc_plan, alpha_plan, theta_share)

        bmap = load_mismatch(self.plant, m_nom, (lo, hi))
        specs = {}
        for axis in ("x", "theta"):
            b_min, b_max = bmap[axis]
            th = axis == "theta"
            specs[axis] = _AxisSpec(
                axis=axis, b_min=b_min, b_max=b_max, vertices=box_vertices(init_error if th else init_error_lin),
                y=y_th if th else y_lin, ref_accel=alpha_plan if th else acc_plan,
                alpha=decay if th else decay_lin,
                u_max=budgets[axis] if budgets else None, pole_max=pole_max)
        axes: dict[str, AxisCertificate] = {}
        solves = 0
        for axis, spec in specs.items():
            pt, n, status = self._solve_axis(spec, solver)
            solves += n
            if pt is None:
                raise self._infeasible(spec, solver, status)
            axes[axis] = self._axis_certificate(spec, pt, n)
        # x and y share M + m, the budget and the class: the y problem is the x problem.
        axes["y"] = replace(axes["x"], axis="y", W=axes["x"].W.copy())
        axes = {k: axes[k] for k in AXES}
        ref = ReferenceClass(a_plan=a_plan, alpha_plan=alpha_plan, acc_plan=acc_plan, init_error=init_error,
                             init_error_lin=init_error_lin, load_range=(lo, hi), m_nom=m_nom)
        gains = Gains(kp=tuple(axes[k].kp for k in AXES), kd=tuple(axes[k].kd for k in AXES),  # type: ignore[arg-type]
                      source=f"LMI (DESIGN 5a): loads {lo:g}-{hi:g} kg, nominal {m_nom:g} kg, "
                             f"|θ̇| ≤ {a_plan + axes['theta'].y_bound:.4f} rad/s for |θ̇_d| ≤ {a_plan:.4g}, "
                             f"|θ̈_d| ≤ {alpha_plan:.4g}")
        status = cp.OPTIMAL if all(v.status == cp.OPTIMAL for v in axes.values()) else cp.OPTIMAL_INACCURATE
        cert = Certificate(
            gains=gains, axes=axes, reference=ref, a=a, theta_rate_bound=a_plan + axes["theta"].y_bound,
            wheel_force_bound=_wheel_force_of(self.plant, ref, axes), f_max=f_max, plant=self.plant,
            control_hz=self.control_hz, solver=solver, status=status, solve_time_s=0.0, solves=solves)
        check_certificate(cert)
        return replace(cert, solve_time_s=time.perf_counter() - t0)

    # -- analysis of given gains ------------------------------------------------------

    def _asdp(self, nv: int, dist: bool, feasibility: bool = False) -> _AnalysisSDP:
        key = (nv, dist, feasibility)
        if key not in self._anal:
            self._anal[key] = _AnalysisSDP(nv, dist, feasibility)
        return self._anal[key]

    def _set_fixed(self, sdp: _AnalysisSDP, kp: float, kd: float, b: tuple[float, float], d1: float, d2: float,
                   vertices: tuple[tuple[float, float], ...], delta: float) -> None:
        sdp.r.value = d2 / d1
        k = np.array([[kp * d1 / d2, kd]])
        sdp.kb[0].value, sdp.kb[1].value = b[0] * k, b[1] * k
        sdp.delta.value = delta
        for p, v in zip(sdp.xi0, vertices, strict=True):
            p.value = np.array([v[0] / d1, v[1] / d2])

    def _decay_rate(self, kp: float, kd: float, b: tuple[float, float], solver: str) -> tuple[float, int]:
        """Largest α (1/s) with one W: A_cl W + W A_clᵀ + 2αW ≺ 0 at both vertices (bisection, each
        accepted W re-checked in numpy)."""
        hi = min(-float(np.linalg.eigvals(_A + bi * _BV @ np.array([[kp, kd]])).real.max()) for bi in b)
        if not hi > 0:
            return 0.0, 0
        sdp = self._asdp(0, False, feasibility=True)
        d1 = 1.0
        d2 = math.sqrt(b[1] * abs(kp)) or 1.0
        self._set_fixed(sdp, kp, kd, b, d1, d2, (), SDP_MARGIN[solver])
        lo_a, hi_a, n = 0.0, hi, 0
        for _ in range(14):
            mid = 0.5 * (lo_a + hi_a)
            sdp.al2.value = 2.0 * mid
            n += 1
            pt = sdp.solve(solver)
            ok = False
            if math.isfinite(pt.value):
                W = pt.sol[0]
                ok = _eigmin(W) > 0 and all(
                    _eigmax(An @ W + W @ An.T + 2.0 * mid * W) < 0
                    for An in (np.array([[0.0, d2 / d1], [bi * kp * d1 / d2, bi * kd]]) for bi in b))
            if ok:
                lo_a = mid
            else:
                hi_a = mid
        return lo_a, n

    def _fixed_axis(self, axis: str, kp: float, kd: float, b: tuple[float, float],
                    vertices: tuple[tuple[float, float], ...], ref_accel: float, solver: str) -> AxisCertificate:
        """Smallest-√W22 invariant ellipsoid for fixed gains; InfeasibleError if none (unstable gains)."""
        e1 = max((abs(v[0]) for v in vertices), default=0.0) or 1.0
        w = (abs(b[0] - 1.0) * ref_accel, abs(b[1] - 1.0) * ref_accel)
        d2 = max(math.sqrt(b[1] * abs(kp)) * e1, max(wi / (bi * abs(kd)) for wi, bi in zip(w, b, strict=True)), 1e-9)
        dist = max(w) > 0
        sdp = self._asdp(len(vertices), dist)
        self._set_fixed(sdp, kp, kd, b, e1, d2, vertices, SDP_MARGIN[solver])
        sdp.al2.value = 0.0
        if dist:
            def evaluate(lam: float) -> _Point:
                sdp.lam.value = lam
                sdp.wl[0].value, sdp.wl[1].value = (w[0] / d2) ** 2 / lam, (w[1] / d2) ** 2 / lam
                return sdp.solve(solver)

            pt, n = _line_search(evaluate, self._lam_hint.get(("fixed", axis, kp, kd)))
        else:
            pt, n = sdp.solve(solver), 1
            pt = pt if math.isfinite(pt.value) else None
        if pt is None:
            raise GainsError(f"no invariant ellipsoid found for the {axis} gains kp = {kp:.6g}, kd = {kd:.6g} "
                             f"(λ searched over [{LAM_LO:g}, {LAM_HI:g}] 1/s).")
        if dist:
            self._lam_hint[("fixed", axis, kp, kd)] = pt.lam
        D = np.diag([e1, d2])
        W = _sym(D @ _sym(pt.sol[0]) @ D)
        return AxisCertificate(axis=axis, kp=kp, kd=kd, W=W, alpha=0.0, lam=pt.lam if dist else 0.0,
                               b_min=b[0], b_max=b[1], vertices=vertices, ref_accel=ref_accel,
                               y_req=math.sqrt(W[1, 1]) * (1.0 + 1e-12), status=pt.status, solves=n)

    def analyse(
        self,
        gains: Gains | str,
        load_range: tuple[float, float] = DEFAULT_LOAD_RANGE,
        *,
        m_nom: float | None = None,
        a: float = SAFE_RATE,
        step: float = EQ13_STEP,
        a_plan: float | None = None,
        alpha_plan: float = DEFAULT_ALPHA_PLAN,
        init_error: tuple[float, float] = DEFAULT_INIT_ERROR,
        acc_plan: float = DEFAULT_ACC_PLAN,
        init_error_lin: tuple[float, float] = DEFAULT_INIT_ERROR,
        solver: str | None = None,
    ) -> Analysis:
        """What can be certified for given gains (Gains or preset name) over true loads in load_range (kg).

        Steps (θ): the smallest velocity-error bound of an invariant ellipsoid containing
        ξ0 = [1 rad, 0] (W is the only variable, min W22 directly), scaled by the step (rad);
        the largest safe step is a divided by that rate. Rate-limited class (a_plan default
        0.8 a, alpha_plan, init_error; x/y: acc_plan, init_error_lin): per axis the smallest
        y with an invariant ellipsoid (λ line search), |θ̇| ≤ a_plan + y_θ. Decay: largest
        common-Lyapunov decay rate. Every ellipsoid is re-checked (`check_axis`).
        """
        t0 = time.perf_counter()
        solver = self.solver if solver is None else solver_name(solver)
        if isinstance(gains, str):
            if gains not in GAIN_PRESETS:
                raise ValueError(f"unknown gain preset {gains!r}; known: {', '.join(sorted(GAIN_PRESETS))}.")
            name, g = gains, GAIN_PRESETS[gains]
        else:
            name, g = (gains.source or "custom"), gains.validate()
        a = _finite("a (rad/s)", a, 0.0, strict=True)
        a_plan = 0.8 * a if a_plan is None else _finite("a_plan (rad/s)", a_plan, 0.0)
        alpha_plan = _finite("alpha_plan (rad/s²)", alpha_plan, 0.0)
        acc_plan = _finite("acc_plan (m/s²)", acc_plan, 0.0)
        step = _finite("step (rad)", step, 0.0)
        init_error = _pair("init_error (rad, rad/s)", init_error)
        init_error_lin = _pair("init_error_lin (m, m/s)", init_error_lin)
        m_nom = self.m_nom if m_nom is None else _finite("m_nom (kg)", m_nom, 0.0)
        lo, hi = _pair("load_range (kg)", load_range)
        if lo > hi:
            raise ValueError(f"load_range must be (lo, hi) with lo <= hi, got {load_range!r}.")
        bmap = load_mismatch(self.plant, m_nom, (lo, hi))
        solves = 0
        decay: dict[str, float] = {}
        for i, axis in enumerate(AXES):
            if axis == "y" and g.kp[1] == g.kp[0] and g.kd[1] == g.kd[0]:
                decay["y"] = decay["x"]
                continue
            decay[axis], n = self._decay_rate(g.kp[i], g.kd[i], bmap[axis], solver)
            solves += n
        failures: list[str] = []
        unit = self._fixed_axis("theta", g.kp[2], g.kd[2], bmap["theta"], ((1.0, 0.0),), 0.0, solver)
        solves += unit.solves
        failures += [f"theta (step): {m}" for m in check_axis(unit, self.control_hz)]
        rate = unit.y_bound
        step_res = StepAnalysis(rate_per_rad=rate, step=step, theta_rate_bound=rate * step,
                                max_safe_step=a / rate, certificate=unit)
        rl: dict[str, AxisCertificate] = {}
        for i, axis in enumerate(AXES):
            if axis == "y" and g.kp[1] == g.kp[0] and g.kd[1] == g.kd[0]:
                rl["y"] = replace(rl["x"], axis="y", W=rl["x"].W.copy())
                continue
            th = axis == "theta"
            ac = self._fixed_axis(axis, g.kp[i], g.kd[i], bmap[axis],
                                  box_vertices(init_error if th else init_error_lin),
                                  alpha_plan if th else acc_plan, solver)
            solves += ac.solves
            failures += [f"{axis} (rate-limited): {m}" for m in check_axis(ac, self.control_hz)]
            rl[axis] = ac
        if failures:
            raise CertificateError(failures)
        bound = a_plan + rl["theta"].y_bound
        rl_res = RateLimitedAnalysis(axes=rl, theta_rate_bound=bound, certified=bound <= a,
                                     max_a_plan=a - rl["theta"].y_bound)
        ref = ReferenceClass(a_plan=a_plan, alpha_plan=alpha_plan, acc_plan=acc_plan, init_error=init_error,
                             init_error_lin=init_error_lin, load_range=(lo, hi), m_nom=m_nom)
        return Analysis(name=name, gains=g, a=a, reference=ref, decay=decay, step=step_res, rate_limited=rl_res,
                        solver=solver, solve_time_s=time.perf_counter() - t0, solves=solves)


def analyse(gains: Gains | str, load_range: tuple[float, float] = DEFAULT_LOAD_RANGE, *, solver: str = "clarabel",
            **kw) -> Analysis:
    """`GainSynthesizer(solver=solver).analyse(gains, load_range, **kw)` (see there)."""
    return GainSynthesizer(solver=solver).analyse(gains, load_range, **kw)


# ----------------------------------------------------------------------------- the paper's LMIs


def paper_lmi14_feasible(solver: str = "clarabel", a: float = SAFE_RATE, n: int = 3, eps: float = 1e-6) -> str:
    """Solve the paper's LMI (14) exactly as printed and return the solver status ('infeasible').

    Variables: P, Q symmetric with P, Q ⪰ eps·I ("symmetric positive"), S, R free n×n
    (n = 3: e1, e2 ∈ R³), and the printed 4-block matrix
        M = [[S, R, 0, 0], [P, 0, 0, 0], [0, 0, 0, a/2], [0, 0, a/2, 0]]
    (the last two blocks are the scalars |θ̇| and 1 of x(t) = [e2, e1, |θ̇|, 1]). M is not
    symmetric (S is free, and P sits below R), so "M ≤ 0" can only be read as a quadratic-
    form condition xᵀMx ≤ 0 for all x, i.e. its symmetric part (M + Mᵀ)/2 ⪯ 0; cvxpy needs a
    symmetric expression (it would constrain the symmetric part anyway). Erratum: that
    symmetric part has the principal 2×2 block [[0, a/2], [a/2, 0]] with eigenvalue +a/2 > 0,
    so no P, Q, S, R satisfy (14); the solver must report infeasible.
    """
    s = solver_name(solver)
    P = cp.Variable((n, n), symmetric=True)
    Q = cp.Variable((n, n), symmetric=True)
    S = cp.Variable((n, n))
    R = cp.Variable((n, n))
    Z, z = np.zeros((n, n)), np.zeros((n, 1))
    M = cp.bmat([
        [S, R, z, z],
        [P, Z, z, z],
        [z.T, z.T, np.zeros((1, 1)), np.full((1, 1), a / 2)],
        [z.T, z.T, np.full((1, 1), a / 2), np.zeros((1, 1))],
    ])
    prob = cp.Problem(cp.Minimize(0), [P >> eps * np.eye(n), Q >> eps * np.eye(n), (M + M.T) / 2 << 0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob.solve(solver=s)
    return str(prob.status)


def paper_lmi20_matrix(P: np.ndarray, Q: np.ndarray, e1_0: np.ndarray, e2_0: np.ndarray, theta_dot0: float,
                       a: float = SAFE_RATE) -> np.ndarray:
    """The matrix of LMI (20): blockdiag(−Q/2, −P/2, V(0) + a|θ̇(0)| − a²), V(0) = ½e1ᵀPe1 + ½e2ᵀQe2.

    No gain appears in it: it constrains only P, Q and the initial condition.
    """
    P, Q = np.asarray(P, dtype=float), np.asarray(Q, dtype=float)
    e1, e2 = np.asarray(e1_0, dtype=float), np.asarray(e2_0, dtype=float)
    v0 = 0.5 * e1 @ P @ e1 + 0.5 * e2 @ Q @ e2
    n, m = Q.shape[0], P.shape[0]
    out = np.zeros((n + m + 1, n + m + 1))
    out[:n, :n] = -Q / 2
    out[n:n + m, n:n + m] = -P / 2
    out[-1, -1] = v0 + a * abs(theta_dot0) - a * a
    return out


def paper_lmi20_holds(P: np.ndarray, Q: np.ndarray, e1_0: np.ndarray, e2_0: np.ndarray, theta_dot0: float,
                      a: float = SAFE_RATE) -> bool:
    """True if LMI (20) holds (max eigenvalue ≤ 0). For P, Q ≻ 0 and a robot starting on the path
    (e1(0) = e2(0) = 0, θ̇(0) = 0) it holds for every Kp, Kd: it certifies nothing about them."""
    return _eigmax(paper_lmi20_matrix(P, Q, e1_0, e2_0, theta_dot0, a)) <= 0.0


# ----------------------------------------------------------------------------- a reference in the class


@dataclass(frozen=True)
class RateLimitedPath:
    """A reference in the rate-limited class: heading θ0 → θ1 with |θ̇_d| ≤ a_plan, |θ̈_d| ≤ alpha_plan.

    Duck-compatible with services.reference.core.PiecewisePath (`sample(t)`, `duration`,
    `name`), so services.sim.batch.simulate and ReferenceSource can run it. The reference holds for
    t_hold (s); then the heading follows a trapezoidal (for short moves triangular) rate
    profile while, if v > 0, the position moves from `start` along the fixed direction
    `travel` (rad; the robot is holonomic) with the speed ramping 0 → v (m/s) → 0 at acc
    (m/s²), so |ẍ_d|, |ÿ_d| ≤ acc; both end at rest by `t_move` and the pose then holds for
    t_settle (s). Every switching time lies on a grid of grid_s (s), so a 2nd-order
    extrapolation from samples on that grid (the controller's `reference_at`) is exact;
    to keep that the rate and accelerations used (`rate`, `accel`, `lin_accel`) are at most
    the bounds. After `duration` the final pose is held ("arrived").
    """

    theta0: float
    theta1: float
    a_plan: float
    alpha_plan: float
    t_hold: float = 0.5
    t_settle: float = 1.0
    start: tuple[float, float] = (0.0, 0.0)
    travel: float = 0.0
    v: float = 0.0
    acc: float = 0.5
    grid_s: float = 0.005
    name: str = "rate-limited"
    _profile: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for nm in ("theta0", "theta1", "travel"):
            _finite(nm, getattr(self, nm))
        for nm in ("a_plan", "alpha_plan", "grid_s", "acc"):
            _finite(nm, getattr(self, nm), 0.0, strict=True)
        for nm in ("t_hold", "t_settle", "v"):
            _finite(nm, getattr(self, nm), 0.0)
        g = self.grid_s

        def up(t: float) -> float:
            return math.ceil(t / g - 1e-9) * g

        dist = abs(self.theta1 - self.theta0)
        t0 = up(self.t_hold)
        if dist == 0.0:
            ta = tc = rate = accel = 0.0
        elif dist >= self.a_plan**2 / self.alpha_plan:
            ta = up(self.a_plan / self.alpha_plan)
            tc = up(dist / self.a_plan - ta)
            rate = dist / (ta + tc)
            accel = rate / ta
        else:
            ta, tc = up(math.sqrt(dist / self.alpha_plan)), 0.0
            accel = dist / (ta * ta)
            rate = accel * ta
        tv = up(self.v / self.acc) if self.v > 0 else 0.0
        lin = self.v / tv if tv > 0 else 0.0
        t_move = max(2 * ta + tc, 2 * tv)
        object.__setattr__(self, "_profile", (t0, ta, tc, rate, accel, tv, lin, t_move))

    @property
    def rate(self) -> float:
        """Peak |θ̇_d| used (rad/s), ≤ a_plan."""
        return self._profile[3]

    @property
    def accel(self) -> float:
        """|θ̈_d| used (rad/s²), ≤ alpha_plan."""
        return self._profile[4]

    @property
    def lin_accel(self) -> float:
        """Speed change rate used (m/s²), ≤ acc."""
        return self._profile[6]

    @property
    def t_move(self) -> float:
        """Path time (s) by which heading and position are at rest."""
        return self._profile[0] + self._profile[7]

    @property
    def duration(self) -> float:
        return self.t_move + self.t_settle

    def _heading(self, u: float) -> tuple[float, float, float]:
        _, ta, tc, rate, accel = self._profile[:5]
        if u <= 0 or ta == 0:  # ta == 0 only for θ1 == θ0
            return 0.0, 0.0, 0.0
        if u < ta:
            return 0.5 * accel * u * u, accel * u, accel
        if u < ta + tc:
            return 0.5 * accel * ta * ta + rate * (u - ta), rate, 0.0
        if u < 2 * ta + tc:
            v = u - ta - tc
            return 0.5 * accel * ta * ta + rate * tc + rate * v - 0.5 * accel * v * v, rate - accel * v, -accel
        return accel * ta * ta + rate * tc, 0.0, 0.0

    def _position(self, u: float) -> tuple[float, float, float]:
        tv, lin, T = self._profile[5], self._profile[6], self._profile[7]
        if tv == 0 or u <= 0:
            return 0.0, 0.0, 0.0
        if u < tv:
            return 0.5 * lin * u * u, lin * u, lin
        if u < T - tv:
            return 0.5 * lin * tv * tv + self.v * (u - tv), self.v, 0.0
        total = self.v * (T - tv)
        if u < T:
            r = T - u
            return total - 0.5 * lin * r * r, lin * r, -lin
        return total, 0.0, 0.0

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(X_d, Ẋ_d, Ẍ_d, mode) at path time t (s), like PiecewisePath.sample."""
        mode = "hold" if t < 0 else ("arrived" if t >= self.duration else "track")
        u = min(t, self.duration) - self._profile[0]
        h, w, al = self._heading(u)
        sgn = math.copysign(1.0, self.theta1 - self.theta0)
        s, sd, sdd = self._position(u)
        c, sn = math.cos(self.travel), math.sin(self.travel)
        Xd = np.array([self.start[0] + c * s, self.start[1] + sn * s, self.theta0 + sgn * h])
        return Xd, np.array([c * sd, sn * sd, sgn * w]), np.array([c * sdd, sn * sdd, sgn * al]), mode
