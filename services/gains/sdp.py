"""The cvxpy problems behind the gains: per-axis synthesis and analysis SDPs, and the λ line search.

The error system and the certificate they produce are defined in services/gains/certificate.py
(ξ̇ = A ξ + B_v (b K ξ + w), b in [b_min, b_max], |w| ≤ w̄(b) = |b − 1| r̈_max).

Synthesis (one SDP per axis for a fixed S-procedure multiplier λ, `SynthesisSDP`),
variables W = Wᵀ ≻ 0, Y = K W, μ; every LMI is affine in b, so imposing it at the two
vertices b_min, b_max imposes it on the whole interval ("robustness over the load interval"):
- decay: A W + W Aᵀ + b (B_v Y + Yᵀ B_vᵀ) + 2αW ⪯ 0 at both vertices;
- invariance (only when w̄ > 0 at a vertex), S-procedure: V = ξᵀ W⁻¹ ξ, V̇ ≤ −λ (V − 1) whenever
  |w| ≤ w̄(b), i.e. [[A_cl W + W A_clᵀ + λW, B_v], [B_vᵀ, −λ/w̄(b)²]] ⪯ 0. λ is fixed per
  solve (it multiplies W) and found by a line search in log λ (`line_search`: a coarse grid,
  then golden section; re-solves start from the previous λ). The SDP imposes the equivalent
  Schur form F(b) = A_cl W + W A_clᵀ + λW + ((b − 1)² r̈_max²/λ) B_v B_vᵀ ⪯ 0, which SCS
  solves to `optimal` where the 3×3 form left it at `optimal_inaccurate` (the numpy check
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
  (services.gains.bounds.axis_budgets);
- pole region (sampling robustness): every closed-loop pole inside the disc |s + q| ≤ q,
  q = pole_max/2, via [[−qW, qW + A_cl W], [qW + W A_clᵀ, −qW]] ⪯ 0; the synthesizer's
  default pole_max = the control rate in rad/s (|s|·T ≤ 1 at T = 1/control_hz), so the
  continuous-time certificate stays meaningful for the 200 Hz zero-order-hold loop.

Objective: minimise μ (the certified peak feedback acceleration: the gentlest gains, and
the lowest wheel forces, that meet every constraint), and over λ minimise the optimal μ.
The SDPs are solved in coordinates scaled by D = diag(ē1, y), so W̃ = O(1) and the
strictness margins (`SDP_MARGIN`) are relative.

Analysis (`AnalysisSDP`): for FIXED gains W is the only variable; the smallest √W22 of an
invariant ellipsoid containing the initial errors, or whether a common Lyapunov function
with a given decay exists.

Only solver status OPTIMAL is taken as is; OPTIMAL_INACCURATE (SCS) is accepted only when
the numpy check passes (the synthesizer's job); anything else counts as infeasible.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from services.gains.certificate import A_ERR, B_V

#: Constraint groups of the synthesis SDP, as named in InfeasibleError.
GROUPS = ("decay", "initial-set", "output-peak", "wheel-force", "invariance", "pole-region")

#: Strictness imposed in the SDP (solver-scaled units): LMIs ⪯ −δI, W ⪰ δI, bounds tightened
#: by δ. SCS is a first-order method: with δ = 1e-3 some of its `optimal` points still failed
#: the numpy check by ~1e-3, so it gets 1e-2 (its gains then differ from CLARABEL's by a few %).
SDP_MARGIN = {"CLARABEL": 1e-6, "SCS": 1e-2}
#: SCS without warm start: warm-started from the previous λ's solution it reported `optimal` for
#: points that violate an LMI by ~0.1 (seen on load-interval re-solves).
_SOLVER_OPTS = {"CLARABEL": {}, "SCS": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20000, "warm_start": False}}

#: λ line search: log grid of LAM_GRID points on [LAM_LO, LAM_HI] (1/s), then golden section
#: until the bracket is narrower than a factor LAM_TOL (at most LAM_ITERS steps). The optimal μ
#: varies by a few % across such a bracket; any λ in it gives a valid certificate.
LAM_LO, LAM_HI, LAM_GRID, LAM_ITERS, LAM_TOL = 1e-2, 1e2, 9, 10, 1.1
_LAM_HINT_STEP = 1.3
_GOLD = (math.sqrt(5.0) - 1.0) / 2.0

_C = np.array([[0.0, 1.0]])
_E22 = np.array([[0.0, 0.0], [0.0, 1.0]])
_I2 = np.eye(2)
_ACCEPT = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


def solver_name(solver: str) -> str:
    """'clarabel' | 'scs' (any case) → the cvxpy solver name; ValueError otherwise."""
    s = str(solver).upper()
    if s not in SDP_MARGIN:
        raise ValueError(f"solver must be clarabel or scs, got {solver!r}.")
    return s


@dataclass
class Point:
    """One SDP solve: status, objective value (inf unless accepted), solution, the λ it was solved at (1/s)."""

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


class SynthesisSDP:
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
        self._inv: list[tuple[cp.Constraint, cp.Parameter]] = []
        cons = [W >> dI2, cp.bmat([[cp.reshape(mu, (1, 1), order="C"), Y], [Y.T, W]]) >> 0]
        for g, wl in zip(self.g, self.wl, strict=True):
            AW = self.r * (A_ERR @ W) + g * (B_V @ Y)
            L = AW + AW.T
            if "decay" in groups:
                cons.append(L + self.al2 * W << -dI2)
            if "invariance" in groups:
                cons.append(L + self.lam * W + wl * _E22 << -dI2)
                self._inv.append((cons[-1], wl))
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

    def solve(self, solver: str) -> Point:
        st = _run(self.prob, solver)
        if st in _ACCEPT and self.W.value is not None and self.Y.value is not None:
            return Point(st, float(self.mu.value), (self.W.value.copy(), self.Y.value.copy()), float(self.lam.value))
        return Point(st, math.inf)

    def dmu_dlam(self) -> float | None:
        """dμ*/dλ at the last solution from the invariance duals Z_i (envelope theorem, as in
        services/gains/conic.py): Σ_i ⟨Z_i, W̃ − (w̃_i²/λ²) E22⟩; None without duals."""
        if not self._inv or self.W.value is None:
            return None
        lam = float(self.lam.value)
        total = 0.0
        for con, wl in self._inv:
            Z = con.dual_value
            if Z is None:
                return None
            total += float(np.sum(np.asarray(Z) * (self.W.value - (float(wl.value) / lam) * _E22)))
        return total


class AnalysisSDP:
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
            AW = self.r * (A_ERR @ W) + B_V @ (kb @ W)
            L = AW + AW.T
            if dist:
                cons.append(L + self.lam * W + wl * _E22 << -dI2)
            else:
                cons.append(L + self.al2 * W << -dI2)
        one = cp.reshape(1.0 - self.delta, (1, 1), order="C")
        for x0 in self.xi0:
            cons.append(_containment(one, x0, W))
        self.prob = cp.Problem(cp.Minimize(0 if feasibility else W[1, 1]), cons)

    def solve(self, solver: str) -> Point:
        st = _run(self.prob, solver)
        if st in _ACCEPT and self.W.value is not None:
            return Point(st, float(self.W.value[1, 1]), (self.W.value.copy(),), float(self.lam.value))
        return Point(st, math.inf)


def _canon(lam: float) -> float:
    """λ rounded in log so a golden-section probe equal to an earlier point hits the cache."""
    return math.exp(round(math.log(lam), 9))


def line_search(evaluate: Callable[[float], Point], hint: float | None = None) -> tuple[Point | None, int]:
    """Minimise evaluate(λ).value over λ > 0 (inf = infeasible) in log λ; returns (best point, evaluations).

    From a hint (the last optimum): λ·{1/1.3, 1, 1.3}, walking downhill while the best is at an
    end, the stride squared at each step (at most 4 steps, inside [LAM_LO, LAM_HI]). Otherwise
    a log grid of LAM_GRID points on [LAM_LO, LAM_HI], refined once by the geometric midpoints
    if none is feasible. Then golden section on the bracket around the best point until it is
    narrower than a factor LAM_TOL (two infeasible probes keep the side holding the best
    point). None if no λ was feasible.
    """
    cache: dict[float, Point] = {}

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
