"""The paper's LMIs (14) and (20) as printed, and why they can neither select nor certify gains.

Erratum. LMI (14) as printed is not symmetric and contains the block [[0, a/2], [a/2, 0]],
whose eigenvalue +a/2 makes its symmetric part indefinite for every P, Q, S, R: it is
infeasible (`paper_lmi14_feasible`). LMI (20) contains no gains, and with the robot starting
on the path (V(0) = 0, θ̇(0) = 0) it holds for any Kp, Kd (`paper_lmi20_holds`). So neither
can select or certify gains; the gain manager uses the sound formulation of
services/gains/sdp.py and services/gains/certificate.py instead.
"""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np

from services.common.limits import A_SAFE
from services.gains.certificate import eigmax
from services.gains.sdp import solver_name


def paper_lmi14_feasible(solver: str = "clarabel", a: float = A_SAFE, n: int = 3, eps: float = 1e-6) -> str:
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
                       a: float = A_SAFE) -> np.ndarray:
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
                      a: float = A_SAFE) -> bool:
    """True if LMI (20) holds (max eigenvalue ≤ 0). For P, Q ≻ 0 and a robot starting on the path
    (e1(0) = e2(0) = 0, θ̇(0) = 0) it holds for every Kp, Kd: it certifies nothing about them."""
    return eigmax(paper_lmi20_matrix(P, Q, e1_0, e2_0, theta_dot0, a)) <= 0.0
