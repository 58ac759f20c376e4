"""Plant model of eq. (1): B(θ) erratum, inverse, saturation, RK4 integration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from services.common.model import (
    CONTROL_HZ,
    DEFAULT_F_MAX,
    PHYSICS_HZ,
    B,
    B_inv,
    B_printed,
    PlantParams,
    accel,
    integrate,
    rk4_step,
    saturate,
)

angles = st.floats(min_value=-4 * math.pi, max_value=4 * math.pi, allow_nan=False)
lengths = st.floats(min_value=0.05, max_value=2.0)


def test_defaults_are_table_I():
    p = PlantParams().validate()
    assert (p.M, p.m, p.l, p.I0, p.r0) == (15.0, 60.0, 0.45, 0.67, 0.1)
    np.testing.assert_allclose(np.diag(p.M0()), [75.0, 75.0, 0.67 + 60 * 0.01], rtol=0, atol=1e-12)
    assert np.count_nonzero(p.M0() - np.diag(np.diag(p.M0()))) == 0
    assert p.with_load(0).M0()[2, 2] == pytest.approx(0.67, abs=1e-12)
    assert PHYSICS_HZ >= 1000 and PHYSICS_HZ % CONTROL_HZ == 0
    assert DEFAULT_F_MAX > 0


@pytest.mark.parametrize(
    "kwargs",
    [{"m": -1.0}, {"l": 0.0}, {"l": -0.45}, {"f_max": 0.0}, {"f_max": -5.0}, {"M": 0.0}, {"I0": 0.0},
     {"r0": -0.1}, {"m": math.nan}, {"l": math.inf}, {"f_max": math.nan}],
)
def test_validate_rejects_non_physical(kwargs):
    with pytest.raises(ValueError) as exc:
        PlantParams(**kwargs).validate()
    msg = str(exc.value)
    assert "\n" not in msg and msg.endswith(".")


def test_validate_accepts_unlimited_force():
    PlantParams(f_max=math.inf).validate()


@settings(max_examples=200, deadline=None)
@given(theta=angles, l=lengths)
def test_corrected_B_has_constant_nonzero_determinant(theta, l):
    # det B = 3√3/2 · l for every θ (B Bᵀ = diag(3/2, 3/2, 3 l²)).
    assert np.linalg.det(B(theta, l)) == pytest.approx(1.5 * math.sqrt(3) * l, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(B(theta, l) @ B(theta, l).T, np.diag([1.5, 1.5, 3 * l * l]), rtol=0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(theta=angles, l=lengths)
def test_B_inv_is_exact(theta, l):
    np.testing.assert_allclose(B_inv(theta, l) @ B(theta, l), np.eye(3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(B(theta, l) @ B_inv(theta, l), np.eye(3), rtol=0, atol=1e-12)


@settings(deadline=None)
@given(theta=angles)
def test_columns_are_wheel_rolling_directions(theta):
    Bm = B(theta, 0.45)
    for i in range(3):
        phi = theta + 2 * math.pi * i / 3
        radial = np.array([math.cos(phi), math.sin(phi)])
        assert float(Bm[:2, i] @ radial) == pytest.approx(0.0, abs=1e-12)  # tangential
        assert float(np.hypot(*Bm[:2, i])) == pytest.approx(1.0, abs=1e-12)
        assert Bm[2, i] == 0.45


def test_erratum_printed_B_is_singular_at_four_headings():
    """Erratum: the paper prints −cos(4π/3 + θ) in row 2, column 3. That matrix has
    det = √3 l (½ − cos(2θ + 2π/3)), zero at θ = −90°, −30°, 90°, 150°, so eq. (6)'s
    B⁻¹(θ) would not exist there; the corrected B never is singular."""
    l = 0.45
    for deg in (-90.0, -30.0, 90.0, 150.0):
        th = math.radians(deg)
        assert abs(np.linalg.det(B_printed(th, l))) < 1e-12
        assert np.linalg.det(B(th, l)) == pytest.approx(1.5 * math.sqrt(3) * l, rel=1e-12)
    ths = np.linspace(-math.pi, math.pi, 721)
    dets = np.array([np.linalg.det(B_printed(t, l)) for t in ths])
    np.testing.assert_allclose(dets, math.sqrt(3) * l * (0.5 - np.cos(2 * ths + 2 * math.pi / 3)), atol=1e-12)
    assert dets.min() == pytest.approx(-0.390, abs=1e-3) and dets.max() == pytest.approx(1.169, abs=1e-3)


def test_saturate_clips_per_wheel_and_reports():
    u = np.array([10.0, -300.0, 250.0])
    u_sat, sat = saturate(u, 200.0)
    np.testing.assert_array_equal(u_sat, [10.0, -200.0, 200.0])
    assert sat is True
    u_ok, sat_ok = saturate(u, 300.0)
    np.testing.assert_array_equal(u_ok, u)
    assert sat_ok is False
    assert saturate(u, math.inf) == (pytest.approx(u), False)


def test_zero_force_keeps_momentum():
    p = PlantParams()
    X0, V0 = np.array([1.0, -2.0, 0.3]), np.array([0.4, -0.1, 0.7])
    X, V = X0, V0
    for _ in range(200):
        X, V = integrate(X, V, np.zeros(3), 1 / CONTROL_HZ, PHYSICS_HZ // CONTROL_HZ, p)
    np.testing.assert_allclose(V, V0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(X, X0 + V0 * 1.0, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(theta=angles, F=st.lists(st.floats(-500, 500), min_size=3, max_size=3))
def test_known_generalised_force_gives_analytic_acceleration(theta, F):
    p = PlantParams()
    F = np.array(F)
    u = B_inv(theta, p.l) @ F
    np.testing.assert_allclose(accel(np.array([0.0, 0.0, theta]), u, p), F / np.diag(p.M0()), rtol=0, atol=1e-10)


def test_pure_torque_is_integrated_exactly():
    # u = f(1, 1, 1): no net linear force, torque 3 l f; θ is quadratic, which RK4 integrates exactly.
    p = PlantParams()
    f = 7.0
    alpha = 3 * p.l * f / p.M0()[2, 2]
    X, V = integrate(np.array([0.0, 0.0, 0.2]), np.array([0.0, 0.0, 0.3]), np.full(3, f), 0.5, 3, p)
    assert X[2] == pytest.approx(0.2 + 0.3 * 0.5 + 0.5 * alpha * 0.25, rel=0, abs=1e-12)
    assert V[2] == pytest.approx(0.3 + alpha * 0.5, rel=0, abs=1e-12)
    np.testing.assert_allclose(X[:2], 0.0, atol=1e-12)


def _rotating_force_exact(p, u, X0, V0, t):
    """Zero torque, θ̇ = ω: the body force Fb = B(0) u rotates with θ = θ0 + ω t.
    In complex form z̈ = (Fb/Mt) e^{i(θ0 + ω t)}, integrated twice in closed form."""
    Fb = B(0.0, p.l) @ u
    assert abs(Fb[2]) < 1e-12
    c = complex(Fb[0], Fb[1]) / (p.M + p.m) * np.exp(1j * X0[2])
    w = V0[2]
    z0, v0 = complex(X0[0], X0[1]), complex(V0[0], V0[1])
    e = np.exp(1j * w * t)
    v = v0 + c * (e - 1) / (1j * w)
    z = z0 + v0 * t + c / (1j * w) * ((e - 1) / (1j * w) - t)
    return np.array([z.real, z.imag, X0[2] + w * t]), np.array([v.real, v.imag, w])


def _run(X0, V0, u, h, T, p):
    X, V = X0, V0
    for _ in range(int(round(T / h))):
        X, V = rk4_step(X, V, u, h, p)
    return X, V


def _order(errors, hs):
    return float(np.polyfit(np.log(hs), np.log(errors), 1)[0])


def test_rk4_global_error_is_fourth_order_rotating_force():
    p = PlantParams()
    u = np.array([300.0, -300.0, 0.0])  # Σ f = 0: zero torque, so θ̇ stays ω
    X0, V0 = np.array([0.5, -0.2, 0.3]), np.array([0.1, 0.2, 3.0])
    T = 2.0
    Xe, Ve = _rotating_force_exact(p, u, X0, V0, T)
    hs = np.array([0.2, 0.1, 0.05, 0.025])
    errs = []
    for h in hs:
        X, V = _run(X0, V0, u, h, T, p)
        errs.append(max(np.max(np.abs(X - Xe)), np.max(np.abs(V - Ve))))
    assert errs[-1] < 1e-6
    assert _order(errs, hs) == pytest.approx(4.0, abs=0.3)


def test_rk4_global_error_is_fourth_order_with_torque():
    # Constant torque: θ quadratic, the force direction sweeps non-uniformly; compare with DOP853.
    p = PlantParams()
    u = np.array([400.0, -390.0, -8.0])  # Σ f = 2 N: θ̈ ≈ 0.7 rad/s²
    X0, V0 = np.array([0.0, 0.0, 0.1]), np.array([0.2, 0.0, 0.5])
    T = 2.0

    def rhs(_t, s):
        return np.concatenate([s[3:], accel(s[:3], u, p)])

    ref = solve_ivp(rhs, (0, T), np.concatenate([X0, V0]), method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
    hs = np.array([0.2, 0.1, 0.05, 0.025])
    errs = []
    for h in hs:
        X, V = _run(X0, V0, u, h, T, p)
        errs.append(np.max(np.abs(np.concatenate([X, V]) - ref)))
    assert errs[-1] < 1e-5
    assert _order(errs, hs) == pytest.approx(4.0, abs=0.3)


def test_integrate_substeps_match_repeated_rk4_steps():
    p = PlantParams(m=50)
    u = np.array([40.0, -10.0, 25.0])
    X0, V0 = np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.1, -0.2])
    X1, V1 = integrate(X0, V0, u, 0.005, 5, p)
    X2, V2 = _run(X0, V0, u, 0.001, 0.005, p)
    np.testing.assert_allclose(np.concatenate([X1, V1]), np.concatenate([X2, V2]), rtol=0, atol=1e-14)
    with pytest.raises(ValueError):
        integrate(X0, V0, u, 0.005, 0, p)
