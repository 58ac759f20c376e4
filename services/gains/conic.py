"""The synthesis SDP of services/gains/sdp.py assembled in numpy and handed to Clarabel directly.

Same problem, same scaled coordinates, same strictness margins as `sdp.SynthesisSDP` (the
cvxpy formulation, kept as the reference and for SCS); only the route to the solver differs.
Through cvxpy one re-solve of this 6-variable SDP costs about 4× the solver's own time
(parameter stuffing, then recovering every dual variable into full matrices); here the conic
data (A, b, cones) is filled from the Parameter values with a few numpy operations on
precomputed basis stacks (about 50 µs) and the solution is read straight off Clarabel's x
and z.

Variables x = [W̃11, W̃12, W̃22, Ỹ1, Ỹ2, μ]. Each constraint is an affine matrix function
M(x) = M0 + Σ x_i M_i ⪰ 0 (a PSD cone, or the nonnegative cone for scalars); it is evaluated
once on the stack [0, e_1, …, e_6] (index 0 = the constant term), and Clarabel gets
s = b − A x = svec(M(x)) with b = svec(M0), A = −[svec(M_1) … svec(M_6)], svec the upper
triangle column by column with off-diagonals scaled by √2 (Clarabel's PSDTriangleConeT).

The derivative of the optimal μ in λ (envelope theorem, from the duals z of the two
invariance LMIs G_i = −(L_i + λW̃ + (w̃_i²/λ) E22) − δI): dμ/dλ = −Σ_i ⟨Z_i, ∂G_i/∂λ⟩
= Σ_i ⟨Z_i, W̃ − (w̃_i²/λ²) E22⟩; the λ line search uses it to bracket and refine the
optimum in far fewer solves than golden section.

Units: as in sdp.py (solver-scaled, dimensionless). Pure: numpy, scipy.sparse, clarabel; no I/O.
"""

from __future__ import annotations

import math

import clarabel
import numpy as np
import scipy.sparse as sp

from services.gains.certificate import A_ERR, B_V

#: Clarabel's status → the cvxpy status names the synthesizer already speaks (cvxpy's own mapping).
_STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
           "AlmostPrimalInfeasible": "infeasible_inaccurate", "DualInfeasible": "unbounded",
           "AlmostDualInfeasible": "unbounded_inaccurate", "MaxIterations": "user_limit", "MaxTime": "user_limit"}
_ACCEPT = ("optimal", "optimal_inaccurate")

#: Weight of W̃22 (≤ 1 in scaled units) in the objective. Where μ* does not fix W (no disturbance, or the
#: flat region where the decay rate binds) the solver's pick among the optimal W is arbitrary and with it
#: the certified |θ̇| bound (seen: 5e-6 rad/s either way with other solver settings); this tie-break makes
#: it the smallest, at a cost in μ below 1e-6 absolute (scaled units: μ is 0.003–50 on the requests measured).
TIE = 1e-6

#: Extra relative margin on the output peak y² (only here): where it binds, the solver lands within ~1e-10
#: of the constraint either way, so without it the certified bound could come out looser than the cvxpy
#: route's by that much; with it the bound is tighter by about y·5e-9 (4e-10 rad/s on θ), never looser.
PEAK_EXTRA = 1e-8

_NX = 6
_I2 = np.eye(2)
_E22 = np.array([[0.0, 0.0], [0.0, 1.0]])


def _stacks() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Basis stacks over [0, e_1, …, e_6]: the constant 1, W̃ (7×2×2), Ỹ (7×1×2), μ (7×1×1)."""
    one = np.zeros((_NX + 1, 1, 1))
    one[0] = 1.0
    W = np.zeros((_NX + 1, 2, 2))
    W[1, 0, 0] = 1.0
    W[2, 0, 1] = W[2, 1, 0] = 1.0
    W[3, 1, 1] = 1.0
    Y = np.zeros((_NX + 1, 1, 2))
    Y[4, 0, 0] = 1.0
    Y[5, 0, 1] = 1.0
    mu = np.zeros((_NX + 1, 1, 1))
    mu[6] = 1.0
    return one, W, Y, mu


_ONE, _W, _Y, _MU = _stacks()
_AW_A = A_ERR @ _W  # A W̃ on the stack (times r per solve)
_AW_B = B_V @ _Y  # B_v Ỹ on the stack (times g_i per solve)


def _svec_index(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns and scale of Clarabel's triangle: upper part column by column, off-diagonals ×√2."""
    ii, jj = zip(*[(i, j) for j in range(n) for i in range(j + 1)], strict=True)
    i, j = np.array(ii), np.array(jj)
    return i, j, np.where(i == j, 1.0, math.sqrt(2.0))


_SVEC = {n: _svec_index(n) for n in (1, 2, 3, 4)}


def _bmat(blocks: list[list[np.ndarray]]) -> np.ndarray:
    """Block matrix of stacks (the leading axis is the basis)."""
    return np.concatenate([np.concatenate(row, axis=2) for row in blocks], axis=1)


class _Value:
    """A settable parameter value (the `.value` interface of cp.Parameter, without cvxpy)."""

    __slots__ = ("value",)

    def __init__(self, value) -> None:
        self.value = value


class ConicSynthesisSDP:
    """`sdp.SynthesisSDP` for CLARABEL without cvxpy: same Parameters (plain `.value` holders),
    same constraints in the same scaled coordinates; `solve` returns a sdp.Point, and
    `dmu_dlam` the derivative of the last optimal μ in λ (None without a solution)."""

    def __init__(self, n_vertices: int, groups: frozenset[str]) -> None:
        self.groups = groups
        self.r, self.al2, self.lam, self.q = _Value(1.0), _Value(0.0), _Value(1.0), _Value(1.0)
        self.g = (_Value(1.0), _Value(1.0))
        self.wl = (_Value(0.0), _Value(0.0))
        self.delta, self.y2, self.u2 = _Value(1e-6), _Value(1.0), _Value(1.0)
        self.xi0 = tuple(_Value(np.zeros(2)) for _ in range(n_vertices))
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        # Clarabel's defaults, as cvxpy passes them: without presolve and chordal decomposition the solver
        # could be updated in place (0.14 ms less per solve), but it then lands elsewhere on a degenerate
        # optimal face (no disturbance: μ* does not fix W) and the |θ̇| bound came out 3e-6 looser.
        self._update = self._settings.presolve_enable is False and not self._settings.chordal_decomposition_enable
        self._P = sp.csc_matrix((_NX, _NX))
        self._q = np.zeros(_NX)
        self._q[5] = 1.0  # minimise μ ...
        self._q[2] = TIE  # ... and, among (nearly) equal μ, the smaller W̃22: the tighter certified bound
        self.last: tuple[np.ndarray, np.ndarray] | None = None
        self._solver = None
        self._tensor()

    def _scalars(self) -> list[tuple[_Value, int | None]]:
        """Every parameter entry (holder, index in a vector or None): the data is affine in these."""
        out: list[tuple[_Value, int | None]] = [(v, None) for v in (self.r, *self.g, self.al2, self.lam, self.q,
                                                                      self.delta, *self.wl, self.y2, self.u2)]
        return out + [(v, i) for v in self.xi0 for i in range(2)]

    def _tensor(self) -> None:
        """Precompute the data as an affine map of the parameter entries: S(p) = S0 + Σ_k p_k S_k, S the 7 × m
        stack of `_stack` (row 0 = b, rows 1.. = −Aᵀ), and the fixed sparsity pattern of A over all p."""
        ents = self._scalars()
        saved = [v.value.copy() if i is not None else v.value for v, i in ents]
        for v, i in ents:
            if i is None:
                v.value = 0.0
            else:
                v.value = np.zeros(2)
        S0, sizes, inv = self._stack()
        T = []
        for v, i in ents:
            if i is None:
                v.value = 1.0
            else:
                v.value = np.eye(2)[i]
            T.append(self._stack()[0] - S0)
            v.value = 0.0 if i is None else np.zeros(2)
        for (v, _i), old in zip(ents, saved, strict=True):
            v.value = old
        self._S0, self._T = S0, np.stack(T)  # (7, m), (n_p, 7, m)
        self.sizes, self._inv_rows = sizes, inv
        nz = (np.abs(S0[1:]) + np.abs(self._T[:, 1:]).sum(axis=0)) > 0  # 6 × m: A's columns, transposed
        cols, rows = np.nonzero(nz)  # column-major order of A (m × 6): by column, then row
        self._pat_rows, self._pat_cols = rows, cols
        m = S0.shape[1]
        self._indptr = np.searchsorted(cols, np.arange(_NX + 1)).astype(np.int64)
        self._shape = (m, _NX)
        self._cones_list = [clarabel.NonnegativeConeT(sizes[0])] + [clarabel.PSDTriangleConeT(n) for n in sizes[1:]]

    def _pvec(self) -> np.ndarray:
        return np.array([float(v.value) if i is None else float(np.asarray(v.value, dtype=float)[i])
                         for v, i in self._scalars()])

    def _blocks(self) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
        """The constraint stacks M (PSD, each 7×n×n, M(x) ⪰ 0) and scalars (7-vectors, ≥ 0)."""
        one, W, Y, mu = _ONE, _W, _Y, _MU
        d = self.delta.value
        dI2 = d * one * _I2
        psd = [W - dI2, _bmat([[mu, Y], [Y.transpose(0, 2, 1), W]])]
        nonneg = [mu[:, 0, 0]]
        inv = []
        for g, wl in zip(self.g, self.wl, strict=True):
            AW = self.r.value * _AW_A + g.value * _AW_B
            L = AW + AW.transpose(0, 2, 1)
            if "decay" in self.groups:
                psd.append(-(L + self.al2.value * W) - dI2)
            if "invariance" in self.groups:
                inv.append(len(psd))
                psd.append(-(L + self.lam.value * W + wl.value * one * _E22) - dI2)
            if "pole-region" in self.groups:
                qW = self.q.value * W
                AWt = AW.transpose(0, 2, 1)
                psd.append(-_bmat([[-qW, qW + AW], [qW + AWt, -qW]]) - d * one * np.eye(4))
        if "initial-set" in self.groups:
            for x0 in self.xi0:
                z = np.asarray(x0.value, dtype=float).reshape(1, 2) * one
                psd.append(_bmat([[(1.0 - d) * one, z], [z.transpose(0, 2, 1), W]]))
        if "output-peak" in self.groups:
            CW = W[:, 1:2, :]  # c W̃ with c = [0, 1]
            y2 = self.y2.value * (1.0 - PEAK_EXTRA)
            psd.append(_bmat([[(y2 - d) * one, CW], [CW.transpose(0, 2, 1), W]]))
        if "wheel-force" in self.groups:
            nonneg.append(self.u2.value * one[:, 0, 0] - mu[:, 0, 0])
        return psd, nonneg, inv

    def _stack(self) -> tuple[np.ndarray, list[int], list[tuple[int, int]]]:
        """The data from the constraint stacks directly: (S 7 × m, cone sizes, rows of the invariance LMIs)."""
        psd, nonneg, inv = self._blocks()
        rows = [np.stack(nonneg, axis=1)]  # 7 × n_nonneg
        sizes = [len(nonneg)]
        inv_rows = []
        off = len(nonneg)
        for k, M in enumerate(psd):
            i, j, s = _SVEC[M.shape[1]]
            rows.append(M[:, i, j] * s)
            if k in inv:
                inv_rows.append((off, off + len(i)))
            off += len(i)
            sizes.append(M.shape[1])
        return np.concatenate(rows, axis=1), sizes, inv_rows

    def _assemble(self) -> tuple[np.ndarray, np.ndarray]:
        """(A's nonzeros in the fixed pattern, b) for the current parameter values."""
        S = self._S0 + np.tensordot(self._pvec(), self._T, axes=1)
        return -S[1:][self._pat_cols, self._pat_rows], S[0]

    def solve(self, solver: str = "CLARABEL"):
        from services.gains.sdp import Point  # sdp imports cvxpy; this module must not at import time

        if solver != "CLARABEL":
            raise ValueError(f"ConicSynthesisSDP solves with CLARABEL only, got {solver!r}.")
        data, b = self._assemble()
        try:
            if self._solver is None or not self._update:
                A = sp.csc_matrix((data, self._pat_rows, self._indptr), shape=self._shape)
                self._solver = clarabel.DefaultSolver(self._P, self._q, A, b, self._cones_list, self._settings)
            else:
                self._solver.update(A=data, b=b)
            res = self._solver.solve()
        except Exception:  # noqa: BLE001 - a solver failure is a status here, as cvxpy's SolverError is
            self._solver = None
            self.last = None
            return Point("solver_error", math.inf)
        st = _STATUS.get(str(res.status), "solver_error")
        x = np.asarray(res.x, dtype=float)
        if st not in _ACCEPT or x.shape != (_NX,) or not np.all(np.isfinite(x)):
            self.last = None
            return Point(st, math.inf)
        self.last = (x, np.asarray(res.z, dtype=float))
        Wt = np.array([[x[0], x[1]], [x[1], x[2]]])
        return Point(st, float(x[5] + TIE * x[2]), (Wt, x[3:5].reshape(1, 2)), float(self.lam.value))

    def dmu_dlam(self) -> float | None:
        """dμ*/dλ at the last solution (envelope theorem on the invariance duals); None without one."""
        if self.last is None or not self._inv_rows:
            return None
        x, z = self.last
        lam = self.lam.value
        Wt = np.array([[x[0], x[1]], [x[1], x[2]]])
        i, j, s = _SVEC[2]
        total = 0.0
        for (a, b), wl in zip(self._inv_rows, self.wl, strict=True):
            dG = Wt - (wl.value / lam) * _E22  # wl = w̃²/λ, so w̃²/λ² = wl/λ
            total += float(z[a:b] @ (dG[i, j] * s))
        return total
