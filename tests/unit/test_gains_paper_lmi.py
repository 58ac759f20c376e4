"""The paper's LMIs (14) and (20) as printed (services/gains/paper_lmi.py).

Figures these tests pin (a = π/6): LMI (14) as printed is infeasible (CLARABEL and SCS);
LMI (20) holds for any P, Q ≻ 0 from rest on the path, while paper-unconstrained still
exceeds a on the eq. (13) step.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.common.limits import A_SAFE
from services.gains.paper_lmi import paper_lmi14_feasible, paper_lmi20_holds, paper_lmi20_matrix
from services.sim.batch import simulate

A = A_SAFE


def peak_rate(result) -> float:
    return float(np.abs(result.Xdot[:, 2]).max())


# ----------------------------------------------------------------------------- the paper's LMIs


@pytest.mark.parametrize("solver", ["clarabel", "scs"])
def test_lmi14_as_printed_is_reported_infeasible(solver):
    # Erratum (services/gains/paper_lmi.py): the symmetric part of (14) contains [[0, a/2], [a/2, 0]].
    assert paper_lmi14_feasible(solver) == "infeasible"


def test_lmi14_symmetric_part_always_has_eigenvalue_at_least_a_over_2():
    rng = np.random.default_rng(0)
    n = 3
    for _ in range(20):
        S, R, P = (rng.normal(size=(n, n)) * 10 for _ in range(3))
        P = P @ P.T
        Z, z = np.zeros((n, n)), np.zeros((n, 1))
        o, h = np.zeros((1, 1)), np.full((1, 1), A / 2)
        M = np.block([[S, R, z, z], [P, Z, z, z], [z.T, z.T, o, h], [z.T, z.T, h, o]])
        assert np.linalg.eigvalsh((M + M.T) / 2)[-1] >= A / 2 - 1e-12  # interlacing: ≥ the block's a/2


def test_lmi20_holds_for_any_gains_from_rest_on_the_path_and_certifies_nothing():
    rng = np.random.default_rng(1)
    zero = np.zeros(3)
    for _ in range(20):
        P, Q = (m @ m.T + 1e-3 * np.eye(3) for m in rng.normal(size=(2, 3, 3)))
        # No gain appears in (20); with V(0) = 0 and θ̇(0) = 0 its corner is −a² < 0.
        assert paper_lmi20_holds(P, Q, zero, zero, 0.0)
        assert paper_lmi20_matrix(P, Q, zero, zero, 0.0)[-1, -1] == pytest.approx(-A * A, abs=1e-15)
    # ... yet the paper's unconstrained gains, started on the path, exceed a on eq. (13).
    assert peak_rate(simulate("eq13-step", "paper-unconstrained", true_load_kg=60.0)) > A
