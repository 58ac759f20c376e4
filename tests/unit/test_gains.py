"""Gain synthesis and analysis (services/gains/synthesizer.py) and `cushion gains`.

Figures these tests pin (CLARABEL, loads 0–75 kg, controller nominal 60 kg, a = π/6, 200 Hz):
- Step-designed θ axis (ξ0 = [0.649, 0], y = 0.95a, decay 0.35): kp = −0.2410, kd = −0.7909,
  certified |θ̇| ≤ 0.4681 (docs/mathematics.md: −0.27, −0.77, 0.448); eq13-step simulated 0.132–0.151.
- Rate-limited design (a_plan = 0.8a, α_plan = 1, ±0.05 rad): kp ≈ −27.0, kd ≈ −35.9 (the λ
  search leaves a few % of spread), certified |θ̇| ≤ 0.4974 = 0.95a (docs/mathematics.md: −22.6, −34.8,
  ≤ 0.497; its gains are certified at 0.4977 by `analyse`). Simulated from the boundary of
  the invariant ellipsoid: peak 0.4414–0.4516, conservatism (simulated/certified) 0.89–0.91.
- Presets: paper-safe certifies 0.699 rad/s per rad of heading step (0.454 for eq. 13, largest
  certified step 0.749 rad; simulated ≈ 1.23) and 0.597 > a on the rate-limited class;
  paper-unconstrained 2.137 per rad (1.39 for eq. 13, largest step 0.245; simulated ≈ 0.37)
  and 0.559 > a.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.common.gains import GAIN_PRESETS, Gains
from services.common.limits import A_SAFE
from services.common.model import B_inv, PlantParams
from services.common.paths import PiecewisePath
from services.gains import cli
from services.gains.bounds import load_mismatch, wheel_force_bound
from services.gains.certificate import Certificate, InfeasibleError
from services.gains.synthesizer import Analysis, GainSynthesizer, analyse
from services.runtime.errors import ConfigError
from services.sim.batch import simulate
from tests.unit.rate_limited_path import RateLimitedPath

A = A_SAFE
LOADS = (0.0, 15.0, 37.5, 60.0, 75.0)
STEP_KW = dict(a_plan=0.0, alpha_plan=0.0, init_error=(0.649, 0.0), y=0.95 * A)


@pytest.fixture(scope="module")
def synth() -> GainSynthesizer:
    return GainSynthesizer()


@pytest.fixture(scope="module")
def rate_cert() -> Certificate:
    return GainSynthesizer().solve()


@pytest.fixture(scope="module")
def step_cert() -> Certificate:
    return GainSynthesizer().solve(**STEP_KW)


@pytest.fixture(scope="module")
def analyses() -> dict[str, Analysis]:
    s = GainSynthesizer()
    return {name: s.analyse(name) for name in GAIN_PRESETS}


def peak_rate(result) -> float:
    return float(np.abs(result.Xdot[:, 2]).max())


def boundary_points(W: np.ndarray, n: int = 8) -> list[np.ndarray]:
    """n points on the boundary of {ξᵀW⁻¹ξ ≤ 1}, plus the two of largest |e2|."""
    L = np.linalg.cholesky(W)
    phis = list(np.linspace(0.0, 2 * math.pi, n, endpoint=False))
    top = math.atan2(L[1, 1], L[1, 0])
    phis += [top, top + math.pi]
    return [L @ np.array([math.cos(p), math.sin(p)]) for p in phis]


# ----------------------------------------------------------------------------- reference figures


def test_step_design_reproduces_the_reference_figures(step_cert):
    th = step_cert.axes["theta"]
    # Ours (tolerance 1 %) and docs/mathematics.md's (kp −0.27, kd −0.77, 0.448: within 15 %).
    assert th.kp == pytest.approx(-0.2410, rel=0.01)
    assert th.kd == pytest.approx(-0.7909, rel=0.01)
    assert step_cert.theta_rate_bound == pytest.approx(0.4681, abs=1e-3)
    for ours, design in ((th.kp, -0.27), (th.kd, -0.77), (step_cert.theta_rate_bound, 0.448)):
        assert ours == pytest.approx(design, rel=0.15)
    assert step_cert.theta_rate_bound <= 0.95 * A
    assert step_cert.reference.a_plan == 0.0 and step_cert.reference.init_error == (0.649, 0.0)


def test_rate_limited_design_reproduces_the_reference_figures(rate_cert):
    th = rate_cert.axes["theta"]
    assert th.kp == pytest.approx(-27.0, rel=0.06)
    assert th.kd == pytest.approx(-35.9, rel=0.06)
    assert th.kd == pytest.approx(-34.8, rel=0.1)  # docs/mathematics.md; its kp −22.6 is 20 % softer than ours
    # The output peak binds: |θ̇| ≤ a_plan + y with y = 0.95a − a_plan.
    assert 0.95 * A - 2e-3 <= rate_cert.theta_rate_bound <= 0.95 * A
    assert rate_cert.reference.a_plan == pytest.approx(0.8 * A) and rate_cert.reference.alpha_plan == 1.0
    assert rate_cert.reference.load_range == (0.0, 75.0)
    assert rate_cert.status == "optimal" and rate_cert.solver == "CLARABEL"
    assert np.all(np.diag(rate_cert.Kp) < 0) and np.all(np.diag(rate_cert.Kd) < 0)
    assert rate_cert.wheel_force_bound <= rate_cert.f_max


def test_design_reference_gains_are_certified_for_the_rate_limited_class(rate_cert):
    g = Gains(kp=(rate_cert.gains.kp[0], rate_cert.gains.kp[1], -22.6),
              kd=(rate_cert.gains.kd[0], rate_cert.gains.kd[1], -34.8), source="docs/mathematics.md reference")
    an = analyse(g)
    assert an.rate_limited.theta_rate_bound == pytest.approx(0.497, abs=2e-3)
    assert an.rate_limited.certified


# ----------------------------------------------------------------------------- synthesis


def test_scs_agrees_with_clarabel(rate_cert):
    scs = GainSynthesizer(solver="scs").solve()
    assert scs.solver == "SCS" and scs.status in ("optimal", "optimal_inaccurate")
    # SCS solves with a 1e-2 strictness margin (its accuracy), so a few % apart.
    np.testing.assert_allclose(scs.gains.kp, rate_cert.gains.kp, rtol=0.06)
    np.testing.assert_allclose(scs.gains.kd, rate_cert.gains.kd, rtol=0.06)
    assert scs.theta_rate_bound == pytest.approx(rate_cert.theta_rate_bound, abs=3e-3)


def test_infeasible_request_names_the_binding_constraint(synth):
    with pytest.raises(InfeasibleError) as ei:
        synth.solve(y=1e-3)
    e = ei.value
    assert e.axis == "theta" and e.binding == ("output-peak",) and e.status == "infeasible"
    assert "velocity-error peak" in str(e) and "raise a or lower a_plan" in str(e)
    with pytest.raises(InfeasibleError) as ei:
        synth.solve(decay=150.0)
    assert "decay" in ei.value.binding and "lower the decay rate" in str(ei.value)
    with pytest.raises(InfeasibleError) as ei:
        synth.solve(alpha_plan=40.0)
    assert "invariance" in ei.value.binding and "lower alpha_plan" in str(ei.value)


def test_bad_requests_are_value_errors(synth):
    for kw in (dict(load_range=(50.0, 10.0)), dict(a_plan=0.95 * A), dict(load_range=(-1.0, 5.0)),
               dict(decay=math.nan), dict(solver="osqp"), dict(f_max=20.0)):
        with pytest.raises(ValueError):
            synth.solve(**kw)


def test_resolve_reuses_the_compiled_problem(synth):
    synth.solve()
    n = synth.compiled
    c = synth.solve((10.0, 20.0))
    assert synth.compiled == n  # re-solved with new Parameter values, nothing recompiled
    assert all(p.prob.is_dpp() for p in synth._synth.values())
    assert c.reference.load_range == (10.0, 20.0)
    b = load_mismatch(PlantParams(), 60.0, (10.0, 20.0))["theta"]
    assert (c.axes["theta"].b_min, c.axes["theta"].b_max) == pytest.approx(b)


def test_wheel_force_bound_is_the_worst_case_of_B_inverse_over_theta():
    p = PlantParams()
    M0 = PlantParams(m=60.0).M0()
    acc = (0.7, 0.4, 2.0)
    worst = 0.0
    for th in np.linspace(0, 2 * math.pi, 721):
        for sx in (-1, 1):
            for sy in (-1, 1):
                u = B_inv(th, p.l) @ M0 @ np.array([sx * acc[0], sy * acc[1], acc[2]])
                worst = max(worst, float(np.abs(u).max()))
    bound = wheel_force_bound(p, 60.0, *acc)
    assert worst <= bound * (1 + 1e-12)
    assert worst == pytest.approx(bound, rel=1e-4)  # attained (to the θ grid)


# ----------------------------------------------------------------------------- the presets


def test_presets_analysis_certifies_bounds_for_each(analyses):
    safe, unc = analyses["paper-safe"], analyses["paper-unconstrained"]
    for an in (safe, unc):  # analyse re-checks every ellipsoid; raising would fail here
        assert all(v > 0 for v in an.decay.values())
        assert an.step.max_safe_step == pytest.approx(A / an.step.rate_per_rad)
        assert not an.rate_limited.certified
        assert an.rate_limited.max_a_plan == pytest.approx(A - an.rate_limited.axes["theta"].y_bound)
    assert safe.step.rate_per_rad == pytest.approx(0.699, abs=0.005)
    assert safe.step.theta_rate_bound == pytest.approx(0.454, abs=0.005) and safe.step.theta_rate_bound <= A
    assert safe.rate_limited.theta_rate_bound == pytest.approx(0.597, abs=0.005)
    assert unc.step.rate_per_rad == pytest.approx(2.137, abs=0.01)
    assert unc.step.theta_rate_bound > A  # eq. (13)'s step is not certified for the hand-tuned gains
    assert unc.rate_limited.theta_rate_bound == pytest.approx(0.559, abs=0.005)
    # The certified largest steps are below the simulated ones (docs/mathematics.md: ≈ 1.23 and ≈ 0.37 rad).
    assert safe.step.max_safe_step < 1.23 and unc.step.max_safe_step < 0.37


@pytest.mark.parametrize("preset", sorted(GAIN_PRESETS))
def test_simulation_respects_the_preset_bounds(analyses, preset):
    an = analyses[preset]
    step = an.step.max_safe_step
    path = PiecewisePath(start=(0.0, 0.0), headings=(0.0, -step), durations=(1.0, 6.0), v=0.5, name="step")
    ramp = RateLimitedPath(0.0, 1.0, an.reference.a_plan, an.reference.alpha_plan, grid_s=0.005)
    for m in (0.0, 75.0):
        assert peak_rate(simulate(path, preset, true_load_kg=m)) <= an.step.rate_per_rad * step <= A * (1 + 1e-9)
        assert peak_rate(simulate(ramp, preset, true_load_kg=m, ref_period_s=0.005)) \
            <= an.rate_limited.theta_rate_bound


# ----------------------------------------------------------------------------- simulation confirms


def test_rate_limited_path_is_in_the_class():
    p = RateLimitedPath(0.2, -0.8, 0.8 * A, 1.0, v=0.5, acc=0.6, travel=0.7, grid_s=0.005)
    ts = np.arange(-0.1, p.duration + 0.1, 0.001)
    S = [p.sample(t) for t in ts]
    w = np.array([s[1][2] for s in S])
    al = np.array([s[2][2] for s in S])
    assert np.abs(w).max() <= 0.8 * A + 1e-12 and np.abs(al).max() <= 1.0 + 1e-12
    assert np.abs(w).max() >= 0.99 * 0.8 * A and np.abs(al).max() >= 0.99  # close to the worst case
    lin = np.array([s[2][:2] for s in S])
    assert np.abs(lin).max() <= 0.6 + 1e-12
    assert p.sample(p.duration)[0][2] == pytest.approx(-0.8) and p.sample(p.duration)[3] == "arrived"
    assert np.all(p.sample(p.t_move)[1] == 0.0)  # at rest before it arrives: no velocity step
    # θ_d is the integral of θ̇_d (1 ms grid, trapezoid; tolerance 1e-6 rad).
    th = np.array([s[0][2] for s in S])
    assert th[-1] - th[0] == pytest.approx(np.trapezoid(w, ts), abs=1e-6)


def test_simulation_confirms_the_rate_limited_certificate(rate_cert):
    c = rate_cert
    th, xy = c.axes["theta"], c.axes["x"]
    path = RateLimitedPath(0.0, 1.0, c.a_plan, c.alpha_plan, v=0.5, acc=c.reference.acc_plan, travel=0.7,
                              grid_s=0.005)
    Xd, Vd, _, _ = path.sample(0.0)
    ratios = []
    for m in LOADS:
        for et, ex in zip(boundary_points(th.W), boundary_points(xy.W), strict=True):
            r = simulate(path, c.gains, true_load_kg=m, nominal_load_kg=c.reference.m_nom, ref_period_s=0.005,
                         X0=Xd + np.array([ex[0], ex[0], et[0]]), Xdot0=Vd + np.array([ex[1], ex[1], et[1]]))
            pk = peak_rate(r)
            assert pk <= c.theta_rate_bound <= A
            vd = np.array([path.sample(t)[1] for t in r.t])
            # |e2| ≤ √W22 (1e-9 relative for rounding: the start is ON the ellipsoid's boundary).
            assert np.abs(r.Xdot[:, 2] - vd[:, 2]).max() <= th.y_bound * (1 + 1e-9)
            assert np.abs(r.Xdot[:, :2] - vd[:, :2]).max() <= xy.y_bound * (1 + 1e-9)
            assert np.abs(r.u).max() <= c.wheel_force_bound and not r.saturated.any()
            ratios.append(pk / c.theta_rate_bound)
    # Conservatism (simulated / certified): 0.89–0.91 over this grid.
    assert 0.85 <= max(ratios) <= 0.95


def test_simulation_confirms_the_step_certificate(step_cert):
    c = step_cert
    W = c.axes["theta"].W
    hold = RateLimitedPath(0.0, 0.0, 0.1, 0.1, t_hold=0.0, t_settle=4.0)  # θ_d at rest: the step class
    for m in (0.0, 37.5, 75.0):
        assert peak_rate(simulate("eq13-step", c.gains, true_load_kg=m)) <= c.theta_rate_bound
        for e in boundary_points(W, 4):
            r = simulate(hold, c.gains, true_load_kg=m, ref_period_s=0.005, X0=np.array([0.0, 0.0, e[0]]),
                         Xdot0=np.array([0.0, 0.0, e[1]]))
            assert peak_rate(r) <= c.theta_rate_bound * (1 + 1e-9)
    # The step design covers steps only: under the rate-limited reference at m = 0 it exceeds a.
    ramp = RateLimitedPath(0.0, 1.0, 0.8 * A, 1.0)
    assert peak_rate(simulate(ramp, c.gains, true_load_kg=0.0, ref_period_s=0.005)) > A


# ----------------------------------------------------------------------------- CLI


def test_cli_prints_gains_and_certificate(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert "certified: |θ̇|" in out and "theta" in out and "re-checked" in out
    assert cli.main(["--json", "--load-range", "10,20", "--solver", "clarabel"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["reference"]["load_range"] == [10.0, 20.0] and d["theta_rate_bound"] <= d["a"]
    assert all(k < 0 for k in d["kp"] + d["kd"])


def test_cli_check_analyses_a_preset(capsys):
    assert cli.main(["--check", "paper-safe", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["name"] == "paper-safe" and d["step"]["certified"] and not d["rate_limited"]["certified"]
    assert cli.main(["--check", "paper-unconstrained"]) == 0
    assert "NOT certified" in capsys.readouterr().out


def test_cli_infeasible_exits_1_with_the_binding_constraint(capsys):
    assert cli.main(["--alpha-plan", "40"]) == 1
    err = capsys.readouterr().err
    assert "infeasible" in err and "relax" in err and err.count("\n") == 1


@pytest.mark.parametrize("argv", [["--load-range", "5"], ["--load-range", "a,b"], ["--solver", "osqp"],
                                  ["--load-kg", "5", "--load-range", "1,2"], ["--a-plan", "0.6"],
                                  ["--load-range", "20,10"], ["--check", "nope"], ["--a", "nan"]])
def test_cli_bad_arguments_raise_config_error(argv):
    with pytest.raises(ConfigError):
        cli.main(argv)
