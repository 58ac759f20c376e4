"""Gain certificates, what they claim, and their independent numpy check.

The error system, per axis (x, y, θ): ξ = [e1, e2], ξ̇ = A ξ + B_v (b K ξ + w) with
A = [[0, 1], [0, 0]] (`A_ERR`), B_v = [0, 1]ᵀ (`B_V`), K = [kp, kd] (eq. 6/7 convention:
kp, kd < 0); b is the input-gain mismatch of the true load and |w| ≤ |b − 1| r̈_max the
feedforward disturbance (services/gains/bounds.py), b in [b_min, b_max] over the load interval.

Certificate. With ξ(0) in the initial-error set, ξ(t) stays in the ellipsoid
{ξᵀ W⁻¹ ξ ≤ 1} for every load in the interval and every reference in the class
(|θ̇_d| ≤ a_plan, |θ̈_d| ≤ α_plan, |ẍ_d|, |ÿ_d| ≤ acc_plan), so
|θ̇| ≤ |θ̇_d| + |e2,θ| ≤ a_plan + √(W22,θ) ≤ a. A heading step is the class
a_plan = α_plan = 0 with the step as the initial error. The ellipsoid is invariant by the
S-procedure: V = ξᵀ W⁻¹ ξ, V̇ ≤ −λ (V − 1) whenever |w| ≤ w̄(b), i.e.
[[A_cl W + W A_clᵀ + λW, B_v], [B_vᵀ, −λ/w̄(b)²]] ⪯ 0 at both vertices b_min, b_max (the
synthesis SDPs in services/gains/sdp.py impose the equivalent Schur form).

The check (`check_axis`, `check_certificate`) needs only numpy: eigenvalues of every LMI at
the solution, in the original 3×3 S-procedure form, with a margin (decay, invariance, pole
region, initial-error containment, effort); closed loop Hurwitz and inside the pole region
at both vertices; the sampled loop at control_hz stable over the interval; and the stated
bounds recomputed from W and K. A failure raises CertificateError. The synthesizer
re-checks every certificate with it before returning one, so nothing it returns is
unchecked.

Units: m, rad, s, kg, N; gains kp in 1/s², kd in 1/s; per-axis quantities carry the
axis's unit (x, y: m, m/s, m/s²; θ: rad, rad/s, rad/s²). Pure numpy, no cvxpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.gains import Gains
from services.common.model import PlantParams
from services.gains.bounds import AXES, load_mismatch, wheel_force_bound

#: The numpy check demands every LMI hold with this margin (eigenvalues of the LMI in
#: coordinates normalised by √diag(W)), and bounds to hold exactly.
CHECK_MARGIN = 1e-9

#: The per-axis error system ξ̇ = A_ERR ξ + B_V (b K ξ + w).
A_ERR = np.array([[0.0, 1.0], [0.0, 0.0]])
B_V = np.array([[0.0], [1.0]])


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
    status: str = "optimal"  # cvxpy.OPTIMAL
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


def sym(M: np.ndarray) -> np.ndarray:
    """The symmetric part (M + Mᵀ)/2."""
    return 0.5 * (M + M.T)


def eigmax(M: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric part of M."""
    return float(np.linalg.eigvalsh(sym(M))[-1])


def eigmin(M: np.ndarray) -> float:
    """Smallest eigenvalue of the symmetric part of M."""
    return float(np.linalg.eigvalsh(sym(M))[0])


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
    Every test is written so that a NaN (overflow of a received, hostile certificate) fails it.

    The items are first evaluated all at once (`_axis_passes`: the same matrices, stacked by
    size, one eigvalsh per size, the same comparisons); only when one fails are they gone
    through one by one (`_axis_failures`) to name every failure.
    """
    try:
        with np.errstate(all="ignore"):
            if _axes_pass([ac], control_hz):
                return []
    except (ArithmeticError, ValueError, TypeError, np.linalg.LinAlgError):
        pass  # the item-by-item check names what is wrong
    return _axis_failures(ac, control_hz)



def _axes_pass(acs: list[AxisCertificate], control_hz: float | None) -> bool:
    """True iff every item of `_axis_failures` holds for every axis in acs (False on any doubt).

    The same matrices as there, built for all axes and both vertices at once (items that do not
    apply to an axis are masked), one eigvalsh per matrix size and one eigvals for the closed
    and the sampled loops: about 0.1 ms for a certificate instead of 1–2 ms one by one.
    """
    n = len(acs)
    W = np.array([np.asarray(a.W, dtype=float) for a in acs])
    K = np.array([[float(a.kp), float(a.kd)] for a in acs])
    if W.shape != (n, 2, 2) or not (np.isfinite(W).all() and np.isfinite(K).all()):
        return False
    big = np.maximum(1.0, np.abs(W).reshape(n, 4).max(axis=1))
    if not bool((np.abs(W[:, 0, 1] - W[:, 1, 0]) <= 1e-12 * big).all()):
        return False
    if not bool((K < 0).all() and (W[:, 0, 0] > 0).all() and (W[:, 1, 1] > 0).all()):
        return False
    d = np.sqrt(np.stack([W[:, 0, 0], W[:, 1, 1]], axis=1))  # n × 2
    di = 1.0 / d
    Wn = W * di[:, :, None] * di[:, None, :]
    Wn = 0.5 * (Wn + Wn.transpose(0, 2, 1))
    bs = np.array([[a.b_min, a.b_max] for a in acs])  # n × 2
    alpha = np.array([a.alpha for a in acs])
    lam = np.array([a.lam for a in acs])
    Acl = np.zeros((n, 2, 2, 2))  # axis, vertex, 2 × 2
    Acl[:, :, 0, 1] = 1.0
    Acl[:, :, 1, 0] = bs * K[:, None, 0]
    Acl[:, :, 1, 1] = bs * K[:, None, 1]
    An = Acl * di[:, None, :, None] * d[:, None, None, :]
    AW = An @ Wn[:, None]
    L = AW + AW.transpose(0, 1, 3, 2)
    neg2 = [(L + 2.0 * alpha[:, None, None, None] * Wn[:, None]).reshape(-1, 2, 2)]
    neg2_on = [np.ones(2 * n, dtype=bool)]
    wmax = np.array([a.w_max for a in acs])
    wb = np.abs(bs - 1.0) * np.array([a.ref_accel for a in acs])[:, None]
    dist = wmax > 0
    if bool((dist & ~(lam > 0)).any()):
        return False
    Llam = L + lam[:, None, None, None] * Wn[:, None]
    neg2.append(Llam.reshape(-1, 2, 2))
    neg2_on.append((dist[:, None] & ~(wb > 0)).reshape(-1))
    S = np.zeros((n, 2, 3, 3))
    S[:, :, :2, :2] = Llam
    S[:, :, 1, 2] = S[:, :, 2, 1] = di[:, None, 1] * wb
    S[:, :, 2, 2] = -lam[:, None]
    neg3, neg3_on = S.reshape(-1, 3, 3), (dist[:, None] & (wb > 0)).reshape(-1)
    has_pole = np.array([a.pole_max is not None for a in acs])
    pmax = np.array([a.pole_max if a.pole_max is not None else 0.0 for a in acs])
    qW = (pmax / 2.0)[:, None, None, None] * Wn[:, None]
    P4 = np.zeros((n, 2, 4, 4))
    P4[:, :, :2, :2] = -qW
    P4[:, :, 2:, 2:] = -qW
    P4[:, :, :2, 2:] = qW + AW
    P4[:, :, 2:, :2] = qW + AW.transpose(0, 1, 3, 2)
    neg4, neg4_on = P4.reshape(-1, 4, 4), np.repeat(has_pole, 2)
    nv = max((len(a.vertices) for a in acs), default=0)
    pos3, pos3_on = [], []
    if nv:
        V = np.zeros((n, nv, 2))
        von = np.zeros((n, nv), dtype=bool)
        for i, a in enumerate(acs):
            if a.vertices:
                V[i, :len(a.vertices)] = np.array(a.vertices, dtype=float).reshape(-1, 2)
                von[i, :len(a.vertices)] = True
        z = V * di[:, None, :]
        M = np.zeros((n, nv, 3, 3))
        M[:, :, 0, 0] = 1.0
        M[:, :, 0, 1:] = M[:, :, 1:, 0] = z
        M[:, :, 1:, 1:] = Wn[:, None]
        pos3.append(M.reshape(-1, 3, 3))
        pos3_on.append(von.reshape(-1))
    if not bool((W[:, 1, 1] <= np.array([a.y_req for a in acs]) ** 2).all()):
        return False
    has_u = np.array([a.u_max is not None for a in acs])
    if has_u.any():
        u = np.array([a.u_max if a.u_max is not None else 1.0 for a in acs])
        z = ((K[:, None, :] @ W)[:, 0, :] * di) / u[:, None]
        M = np.zeros((n, 3, 3))
        M[:, 0, 0] = 1.0
        M[:, 0, 1:] = M[:, 1:, 0] = z
        M[:, 1:, 1:] = Wn
        pos3.append(M)
        pos3_on.append(has_u)
    m3 = np.concatenate([neg3, *pos3])
    e2 = np.linalg.eigvalsh(np.concatenate([*neg2, Wn]))
    e3 = np.linalg.eigvalsh(0.5 * (m3 + m3.transpose(0, 2, 1)))
    e4 = np.linalg.eigvalsh(neg4)
    k2 = sum(len(x) for x in neg2)
    ok = (bool((e2[:k2, -1] < -CHECK_MARGIN)[np.concatenate(neg2_on)].all())
          and bool((e2[k2:, 0] > CHECK_MARGIN).all())
          and bool((e3[:len(neg3), -1] < -CHECK_MARGIN)[neg3_on].all())
          and bool((e3[len(neg3):, 0] >= CHECK_MARGIN)[np.concatenate(pos3_on)].all() if pos3 else True)
          and bool((e4[:, -1] < -CHECK_MARGIN)[neg4_on].all()))
    if not ok:
        return False
    mats = [Acl.reshape(-1, 2, 2)]
    if control_hz is not None:
        T = 1.0 / control_hz
        bb = np.array([np.linspace(a.b_min, a.b_max, 9) for a in acs])  # n × 9
        Ad = np.zeros((n, 9, 2, 2))
        Ad[:, :, 0, 0] = 1.0 + bb * (T * T / 2.0) * K[:, None, 0]
        Ad[:, :, 0, 1] = T + bb * (T * T / 2.0) * K[:, None, 1]
        Ad[:, :, 1, 0] = bb * T * K[:, None, 0]
        Ad[:, :, 1, 1] = 1.0 + bb * T * K[:, None, 1]
        mats.append(Ad.reshape(-1, 2, 2))
    ev = np.linalg.eigvals(np.concatenate(mats))
    ec = ev[:2 * n]
    re = ec.real.max(axis=1)
    if not bool(((re < 0) & (re <= -np.repeat(alpha, 2) * (1.0 - 1e-6))).all()):
        return False
    if has_pole.any() and not bool((np.abs(ec).max(axis=1) <= np.repeat(pmax, 2) * (1.0 + 1e-9))[
            np.repeat(has_pole, 2)].all()):
        return False
    return not (control_hz is not None and not bool((np.abs(ev[2 * n:]).max(axis=1) < 1.0).all()))


def _axis_failures(ac: AxisCertificate, control_hz: float | None = None) -> list[str]:
    """`check_axis` item by item: every failed item, named."""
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
    Wn = sym(Di @ W @ Di)
    lmin = eigmin(Wn)
    if not lmin > CHECK_MARGIN:
        return f + [f"W is not positive definite (normalised min eigenvalue {lmin:.3g})"]
    for b in (ac.b_min, ac.b_max):
        Acl = A_ERR + b * B_V @ K
        An = Di @ Acl @ D
        L = An @ Wn + Wn @ An.T
        e = eigmax(L + 2.0 * ac.alpha * Wn)
        if not e < -CHECK_MARGIN:
            f.append(f"decay LMI (α = {ac.alpha:.4g}) fails at b = {b:.4g} (max eigenvalue {e:.3g})")
        wb = ac.w_bound(b)
        if ac.w_max > 0:  # else the decay LMI already makes the ellipsoid invariant
            if not ac.lam > 0:
                f.append(f"S-procedure multiplier λ must be > 0, got {ac.lam}")
            elif wb > 0:
                g = Di @ B_V * wb  # congruence diag(D⁻¹, w̄) of [[..., B_v], [B_vᵀ, −λ/w̄²]]
                S = np.block([[L + ac.lam * Wn, g], [g.T, -ac.lam * np.ones((1, 1))]])
                e = eigmax(S)
                if not e < -CHECK_MARGIN:
                    f.append(f"invariance LMI (S-procedure, λ = {ac.lam:.4g}, w̄ = {wb:.4g}) fails at "
                             f"b = {b:.4g} (max eigenvalue {e:.3g})")
            else:
                e = eigmax(L + ac.lam * Wn)
                if not e < -CHECK_MARGIN:
                    f.append(f"invariance LMI (λ = {ac.lam:.4g}, w̄ = 0) fails at b = {b:.4g} (max eigenvalue {e:.3g})")
        if ac.pole_max is not None:
            q = ac.pole_max / 2.0
            AW = An @ Wn
            disc = np.block([[-q * Wn, q * Wn + AW], [q * Wn + AW.T, -q * Wn]])
            e = eigmax(disc)
            if not e < -CHECK_MARGIN:
                f.append(f"pole-region LMI (|s| ≤ {ac.pole_max:.4g}) fails at b = {b:.4g} (max eigenvalue {e:.3g})")
        ev = np.linalg.eigvals(Acl)
        if not (float(ev.real.max()) < 0 and float(ev.real.max()) <= -ac.alpha * (1.0 - 1e-6)):
            f.append(f"closed loop at b = {b:.4g} is not Hurwitz with decay {ac.alpha:.4g} (poles {ev})")
        if ac.pole_max is not None and not float(np.abs(ev).max()) <= ac.pole_max * (1.0 + 1e-9):
            f.append(f"closed-loop pole |s| = {np.abs(ev).max():.4g} beyond {ac.pole_max:.4g} rad/s at b = {b:.4g}")
    for v in ac.vertices:
        z = Di @ np.array(v, dtype=float)
        M = np.block([[np.ones((1, 1)), z[None, :]], [z[:, None], Wn]])
        e = eigmin(M)
        if not e >= CHECK_MARGIN:
            f.append(f"initial error {v} is not inside the ellipsoid (min eigenvalue {e:.3g})")
    if not W[1, 1] <= ac.y_req**2:
        f.append(f"velocity-error bound √W22 = {ac.y_bound:.6g} exceeds the required y = {ac.y_req:.6g}")
    if ac.u_max is not None:
        z = (K @ W @ Di) / ac.u_max  # congruence diag(1/u, D⁻¹) of [[u², Y], [Yᵀ, W]], Y = K W
        M = np.block([[np.ones((1, 1)), z], [z.T, Wn]])
        e = eigmin(M)
        if not e >= CHECK_MARGIN:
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
    try:
        with np.errstate(all="ignore"):
            axes_ok = _axes_pass([cert.axes[name] for name in AXES], cert.control_hz)
    except (ArithmeticError, ValueError, TypeError, np.linalg.LinAlgError):
        axes_ok = False
    for i, name in enumerate(AXES):
        ac = cert.axes[name]
        if not axes_ok:
            f += [f"{name}: {m}" for m in _axis_failures(ac, cert.control_hz)]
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
        if not cert.axes[name].ref_accel >= acc:
            f.append(f"{name}: reference-acceleration bound {cert.axes[name].ref_accel:.4g} is below the "
                     f"class's {acc:.4g}")
    fw = certified_wheel_force(cert.plant, r, cert.axes)
    if not math.isclose(fw, cert.wheel_force_bound, rel_tol=1e-9):
        f.append(f"stated wheel-force bound {cert.wheel_force_bound:.6g} N differs from the recomputed {fw:.6g} N")
    if cert.f_max is not None and not fw <= cert.f_max:
        f.append(f"certified wheel force {fw:.6g} N exceeds f_max = {cert.f_max:.6g} N")
    if f:
        raise CertificateError(f)
    return cert


def certified_wheel_force(plant: PlantParams, r: ReferenceClass, axes: dict[str, AxisCertificate]) -> float:
    """Peak wheel force (N): `wheel_force_bound` at the class's reference accelerations plus each axis's
    certified peak feedback acceleration."""
    return wheel_force_bound(plant, r.m_nom, r.acc_plan + axes["x"].effort, r.acc_plan + axes["y"].effort,
                             r.alpha_plan + axes["theta"].effort)
