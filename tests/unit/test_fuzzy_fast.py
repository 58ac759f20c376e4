"""The closed-form scalar engine of `FuzzySystem.infer` (services/planner/fuzzy.py, `_FastPath`)
against the vectorised kink-locating engine (`infer_reference` / `infer_many`), to 1e-9 deg.

Property tests over random inputs (with the corners where memberships and clip levels meet),
over random output chains and rule tables (the shapes the fast path claims to handle), and a
non-chain file, which must fall back to the vectorised engine.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner.fuzzy import FuzzyInputError, FuzzySystem

TOL = 1e-9  # deg
SYSTEM = FuzzySystem.default()

# Distances and angles where terms start, peak, end or cross, plus the universes' ends and beyond.
_D_SPECIAL = [-1.0, 0.0, 1.4, 1.8, 2.2, 5.0, 9.0]
_A_SPECIAL = [-540.0, -270.0, -180.0, -135.0, -90.0, -45.0, 0.0, 45.0, 90.0, 135.0, 179.999999, 180.0, 360.0]
distance = st.one_of(st.sampled_from(_D_SPECIAL), st.floats(-0.5, 5.5, allow_nan=False))
angle = st.one_of(st.sampled_from(_A_SPECIAL), st.floats(-720.0, 720.0, allow_nan=False))


def test_default_system_uses_the_fast_path():
    assert SYSTEM._fast is not None
    assert SYSTEM.with_method("sampled")._fast is None  # "sampled" is the grid centroid, not this


@settings(max_examples=400, deadline=None)
@given(distance, distance, distance, angle)
def test_fast_centroid_equals_the_vectorised_engine(d_l, d_f, d_r, a_f):
    fast = SYSTEM.infer(d_l, d_f, d_r, a_f)
    ref = SYSTEM.infer_reference(d_l, d_f, d_r, a_f)
    assert fast == pytest.approx(ref, abs=TOL)
    assert -45.0 <= fast <= 45.0


def test_fast_centroid_on_a_dense_random_batch():
    rng = np.random.default_rng(15)
    x = rng.uniform([-0.5, -0.5, -0.5, -200.0], [5.5, 5.5, 5.5, 200.0], size=(3000, 4))
    fast = np.array([SYSTEM.infer(*row) for row in x])
    np.testing.assert_allclose(fast, SYSTEM.infer_many(x), rtol=0, atol=TOL)


def test_fast_path_keeps_the_worked_example_and_the_wrap():
    assert SYSTEM.infer(1.1, 2.3, 3.0, 15.0) == pytest.approx(255.0 / 29.0, abs=TOL)
    assert SYSTEM.infer(5.0, 5.0, 5.0, 180.0) == SYSTEM.infer(5.0, 5.0, 5.0, -180.0)
    # numpy scalars and ints are taken as floats, as the vectorised engine takes them.
    assert SYSTEM.infer(np.float64(1.1), 2, 3, np.float32(15.0)) == pytest.approx(
        SYSTEM.infer_reference(1.1, 2.0, 3.0, 15.0), abs=TOL)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_fast_path_rejects_non_finite_inputs(bad):
    with pytest.raises(FuzzyInputError, match="finite"):
        SYSTEM.infer(1.0, 1.0, bad, 0.0)


def _chain_system(seed: int) -> FuzzySystem:
    """The default inputs and rule conditions with a random output chain and random consequents."""
    rng = np.random.default_rng(seed)
    data = tomllib.loads(FuzzySystem.default_text())
    k = int(rng.integers(2, 8))
    peaks = np.sort(rng.uniform(-60.0, 60.0, k))
    while np.min(np.diff(peaks)) < 2.0:  # keep every term wider than the grid step
        peaks = np.sort(rng.uniform(-60.0, 60.0, k))
    lefts, rights = np.empty(k), np.empty(k)
    for j in range(k):
        lo_j = peaks[j - 1] if j else peaks[0] - 40.0
        lefts[j] = rng.uniform(lo_j, peaks[j] - 0.5)
        if j and rng.random() < 0.3:  # sometimes the default's shape: starts at the previous peak
            lefts[j] = peaks[j - 1]
    for j in range(k):
        hi_j = peaks[j + 1] if j + 1 < k else peaks[-1] + 40.0
        # Overlap the next term's start, so no point between two peaks is uncovered.
        lo_r = max(peaks[j] + 0.5, lefts[j + 1] + 0.25) if j + 1 < k else peaks[j] + 0.5
        rights[j] = rng.uniform(lo_r, hi_j) if lo_r < hi_j else hi_j
        if j + 1 < k and rng.random() < 0.3:  # sometimes the default's shape: ends at the next peak
            rights[j] = hi_j
    # A universe inside the chain's support, sometimes cutting the shoulders (as the default does).
    # Every term keeps at least 0.5 deg inside it (the loader's grid check).
    lo = float(rng.uniform(lefts[0] + 0.1, min(peaks[0] + (peaks[1] - peaks[0]) * 0.4, rights[0] - 0.5)))
    hi = float(rng.uniform(max(peaks[-1] - (peaks[-1] - peaks[-2]) * 0.4, lefts[-1] + 0.5), rights[-1] - 0.1))
    order = rng.permutation(k)  # file order need not be chain order
    names = [f"T{j}" for j in range(k)]
    data["output"]["A_D"] = {"universe": [lo, hi], "terms": {
        names[j]: [float(lefts[j]), float(peaks[j]), float(rights[j])] for j in order}}
    data["rules"]["table"] = [row[:5] + [names[int(rng.integers(k))]] for row in data["rules"]["table"]]
    return FuzzySystem.from_mapping(data, f"<chain {seed}>")


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fast_centroid_on_random_output_chains(seed):
    system = _chain_system(seed)
    assert system._fast is not None
    rng = np.random.default_rng(seed + 1)
    x = rng.uniform([-0.5, -0.5, -0.5, -200.0], [5.5, 5.5, 5.5, 200.0], size=(60, 4))
    x[:8, :3] = rng.choice(_D_SPECIAL, size=(8, 3))
    x[:8, 3] = rng.choice(_A_SPECIAL, size=8)
    fast = np.array([system.infer(*row) for row in x])
    np.testing.assert_allclose(fast, system.infer_many(x), rtol=0, atol=TOL)


def test_non_chain_output_terms_fall_back_to_the_vectorised_engine():
    data = tomllib.loads(FuzzySystem.default_text())
    # TZ widened past both neighbours' peaks: three terms overlap, not a chain.
    data["output"]["A_D"]["terms"]["TZ"] = [-40.0, 0.0, 40.0]
    system = FuzzySystem.from_mapping(data, "<wide TZ>")
    assert system._fast is None
    x = np.array([[1.1, 2.3, 3.0, 15.0], [5.0, 5.0, 5.0, 60.0]])
    assert [system.infer(*row) for row in x] == list(system.infer_many(x))
