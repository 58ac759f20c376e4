"""The fast synthesis route (issue 15): the numpy-assembled Clarabel SDP, the λ search with derivatives and the
vectorised certificate check, each against what it replaces (kept as `method="golden"` and `_axis_failures`).

What must hold: the conic SDP is the cvxpy SDP (same optimum at the same parameters, its dμ/dλ the finite
difference); the fast synthesis certifies a |θ̇| bound never looser and a wheel-force bound never looser (to
the solver's tolerance) than the golden one, with fewer SDP solves; the vectorised check says "valid" exactly
when the item-by-item check finds nothing; an infeasible search spends the golden grid's coverage.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from services.gains.certificate import AxisCertificate, CertificateError, _axes_pass, _axis_failures, check_certificate
from services.gains.conic import ConicSynthesisSDP
from services.gains.sdp import SynthesisSDP
from services.gains.search import GRID_POINTS, Probe, derivative_search
from services.gains.synthesizer import GainSynthesizer

GROUPS = frozenset({"decay", "initial-set", "invariance", "output-peak", "pole-region", "wheel-force"})
#: The θ axis of the default request (loads 0–75 kg, nominal 60) in the SDP's scaled coordinates.
THETA = dict(r=0.0785398 / 0.05, g=(0.894366 / 0.0785398, 1.895522 / 0.0785398), al2=0.7, delta=1e-6, y2=1.0,
             u2=30.0, q=100.0, xi0=np.array([1.0, 0.0]), w=(0.105634 / 0.0785398, 0.895522 / 0.0785398))


def _set(sdp, lam: float, p=THETA) -> None:
    sdp.r.value, sdp.al2.value, sdp.delta.value, sdp.y2.value, sdp.u2.value, sdp.q.value = (
        p["r"], p["al2"], p["delta"], p["y2"], p["u2"], p["q"])
    sdp.g[0].value, sdp.g[1].value = p["g"]
    sdp.xi0[0].value = p["xi0"]
    sdp.lam.value = lam
    sdp.wl[0].value, sdp.wl[1].value = p["w"][0] ** 2 / lam, p["w"][1] ** 2 / lam


def test_conic_sdp_is_the_cvxpy_sdp():
    ref, new = SynthesisSDP(1, GROUPS), ConicSynthesisSDP(1, GROUPS)
    for lam in (0.2, 0.6, 1.0, 1.4, 3.0):
        _set(ref, lam)
        _set(new, lam)
        a, b = ref.solve("CLARABEL"), new.solve()
        assert (math.isfinite(a.value), a.status) == (math.isfinite(b.value), b.status)
        if math.isfinite(a.value):
            assert b.value == pytest.approx(a.value, rel=1e-5)  # μ (+ the 1e-6 tie-break on W̃22)
            np.testing.assert_allclose(b.sol[1], a.sol[1], rtol=1e-3)  # Ỹ: the gains
            # dμ/dλ from the duals is the central difference of μ, and the cvxpy duals give the same
            g, h = new.dmu_dlam(), 1e-4
            vals = []
            for f in (1 + h, 1 - h):
                _set(new, lam * f)
                vals.append(new.solve().value)
            assert g == pytest.approx((vals[0] - vals[1]) / (2 * lam * h), rel=1e-3, abs=1e-6)
            assert ref.dmu_dlam() == pytest.approx(g, rel=1e-3, abs=1e-6)
    assert not math.isfinite(_solved(new, 3.0).value)  # beyond the edge (λ < y/ē1 = 1.571): infeasible


def _solved(sdp, lam):
    _set(sdp, lam)
    return sdp.solve()


REQUESTS = [dict(load_range=(0.0, 75.0)), dict(load_range=(55.0, 65.0)), dict(load_range=(10.0, 20.0)),
            dict(load_range=(60.0, 60.0)),
            dict(a_plan=0.0, alpha_plan=0.0, init_error=(0.649, 0.0), y=0.95 * math.pi / 6)]  # the step design


@pytest.fixture(scope="module")
def both():
    g, f = GainSynthesizer(method="golden"), GainSynthesizer()
    return [(g.solve(**kw), f.solve(**kw)) for kw in REQUESTS]


def test_fast_synthesis_is_never_looser_and_solves_fewer_sdps(both):
    for golden, fast in both:
        assert fast.theta_rate_bound <= golden.theta_rate_bound  # only tighter (measured: 0 to 1.7e-3 rad/s)
        assert fast.wheel_force_bound <= golden.wheel_force_bound * (1 + 1e-7)
        assert fast.solves <= golden.solves
        check_certificate(fast)
        for ax in ("x", "theta"):
            # the same effort to 0.1 % (μ is flat near its optimum, so the gains may move by a few %)
            assert fast.axes[ax].effort <= golden.axes[ax].effort * (1 + 1e-3)
    assert sum(f.solves for _, f in both) <= 0.6 * sum(g.solves for g, _ in both)


def test_cold_narrow_interval_is_not_looser():
    """55–65 kg from a fresh synthesizer: the output peak does not bind and μ is nearly flat in λ, so the bound
    depends on where the search stops (a start near λ = 0.9 y/ē1 stopped where it was 6e-3 rad/s looser)."""
    g, f = GainSynthesizer(method="golden").solve((55.0, 65.0)), GainSynthesizer().solve((55.0, 65.0))
    assert f.theta_rate_bound <= g.theta_rate_bound and f.solves < g.solves
    assert f.axes["theta"].effort <= g.axes["theta"].effort * (1 + 1e-6)


def test_unknown_method_is_a_value_error():
    with pytest.raises(ValueError):
        GainSynthesizer(method="bisection")


def test_resolve_builds_nothing_new():
    s = GainSynthesizer()
    s.solve()
    n = s.compiled
    s.solve((10.0, 20.0))
    assert s.compiled == n and len(s._conic) == 1 and not s._synth  # the conic route only, built once


# ----------------------------------------------------------------------------- the λ search


def _fn(mu, lo=None, hi=None):
    """evaluate(λ) for μ(t), t = log λ, infeasible outside (lo, hi); the derivative by central difference."""
    calls = []

    def ev(lam):
        calls.append(lam)
        t = math.log(lam)
        if (lo is not None and t <= lo) or (hi is not None and t >= hi):
            return Probe(lam, math.inf, None, None)
        h = 1e-6
        return Probe(lam, mu(t), (mu(t + h) - mu(t - h)) / (2 * h), lam)
    return ev, calls


def test_search_finds_an_interior_minimum_in_few_solves():
    ev, calls = _fn(lambda t: (t - 0.7) ** 2 + 1.0)
    p, n = derivative_search(ev)
    assert p.lam == pytest.approx(math.exp(0.7), rel=0.02) and n == len(calls) <= 8


def test_search_stops_near_an_infeasible_edge_and_warm_starts():
    mu = lambda t: 5.0 - t  # noqa: E731 - falls until the problem turns infeasible at t = 0.45
    ev, _ = _fn(mu, hi=0.45)
    p, n = derivative_search(ev)
    assert math.exp(0.45) / 1.02 <= p.lam < math.exp(0.45) and n <= 12  # bisection: the worst case
    ev, _ = _fn(mu, hi=0.45)
    p2, n2 = derivative_search(ev, hint=p.lam)
    assert p2.lam >= p.lam / 1.001 and n2 <= 4


def test_search_declares_infeasible_after_the_golden_grid_coverage():
    ev, calls = _fn(lambda t: 1.0, lo=10.0)  # nowhere feasible in [1e-2, 1e2]
    p, n = derivative_search(ev)
    assert p is None and n == GRID_POINTS == 17
    lams = sorted(calls)
    assert lams[0] == pytest.approx(1e-2) and lams[-1] == pytest.approx(1e2)


def test_search_returns_the_best_point_that_passes_the_check():
    ev, _ = _fn(lambda t: (t - 0.7) ** 2 + 1.0)
    p, _ = derivative_search(ev, accept=lambda q: abs(math.log(q.lam) - 0.7) > 0.05)
    assert p is not None and abs(math.log(p.lam) - 0.7) > 0.05
    ev, _ = _fn(lambda t: (t - 0.7) ** 2 + 1.0)
    assert derivative_search(ev, accept=lambda q: False)[0] is None


# ----------------------------------------------------------------------------- the vectorised check


@pytest.fixture(scope="module")
def cert():
    return GainSynthesizer().solve()


def _perturbed(ac: AxisCertificate, rng) -> AxisCertificate:
    """ac with each field perturbed with probability about 0.12 (so about a third stay valid)."""
    def some() -> bool:
        return rng.random() < 0.12

    kw: dict = {}
    if some():
        W = ac.W * (1 + rng.normal(0, 0.02, (2, 2)))
        kw["W"] = 0.5 * (W + W.T) if rng.random() < 0.8 else W
    if some():
        kw["W"] = ac.W * 0.9  # smaller: may still hold, or lose the initial set
    if some():
        kw["kp"] = ac.kp * (1 + rng.normal(0, 0.05))
    if some():
        kw["kd"] = ac.kd * (1 + rng.normal(0, 0.05))
    if some():
        kw["b_max"] = ac.b_max * (1 + abs(rng.normal(0, 0.1)))
    if some():
        kw["lam"] = ac.lam * (1 + rng.normal(0, 0.2))
    if some():
        kw["vertices"] = ac.vertices + ((ac.vertices[0][0] * (1 + rng.normal(0, 0.1)), rng.normal(0, 0.01)),)
    if some():
        kw["pole_max"] = None if rng.random() < 0.5 else ac.pole_max * (1 + rng.normal(0, 0.5))
    if some():
        kw["u_max"] = None if rng.random() < 0.5 else ac.u_max * (1 + rng.normal(0, 0.05))
    if some():
        kw["y_req"] = ac.y_req * (1 + rng.normal(0, 0.01))
    if some():
        kw["ref_accel"] = 0.0
    if some():
        kw["alpha"] = ac.alpha * (1 + rng.normal(0, 0.5))
    return replace(ac, **kw)


def test_vectorised_check_agrees_with_the_item_by_item_check(cert):
    rng = np.random.default_rng(15)
    verdicts = []
    for k in range(400):
        ac = _perturbed(cert.axes["theta" if k % 2 else "x"], rng)
        for hz in (200, None):
            fast = _axes_pass([ac], hz)
            assert fast == (not _axis_failures(ac, hz)), (k, hz, _axis_failures(ac, hz))
            verdicts.append(fast)
    assert 0.1 < np.mean(verdicts) < 0.9  # both verdicts well represented
    # several axes at once: valid only if each is
    acs = [_perturbed(cert.axes[a], rng) for a in ("x", "y", "theta")]
    assert _axes_pass(acs, 200) == all(not _axis_failures(a, 200) for a in acs)


def test_check_certificate_still_names_every_failure(cert):
    check_certificate(cert)
    bad = replace(cert, axes={**cert.axes, "theta": replace(cert.axes["theta"], kd=-1e-3)})
    with pytest.raises(CertificateError) as ei:
        check_certificate(bad)
    assert ei.value.failures[:len(_axis_failures(bad.axes["theta"], 200))] == \
        [f"theta: {m}" for m in _axis_failures(bad.axes["theta"], 200)]
    nan = replace(cert, axes={**cert.axes, "x": replace(cert.axes["x"], W=np.full((2, 2), np.nan))})
    with pytest.raises(CertificateError, match="finite"):
        check_certificate(nan)
