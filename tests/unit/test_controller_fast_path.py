"""The scalar fast paths of the per-tick cores (issue 15) give the same bits as the array forms.

The distributed services and the in-process simulators share these cores, so a fast path may
only drop numpy's per-call overhead, never change a result: every check compares raw bits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.gains import PAPER_SAFE, PAPER_UNCONSTRAINED
from services.common.gate import Command, GateParams, PlantGate
from services.common.model import PlantParams, integrate, integrate_f
from services.common.reference import RefSample, reference_at, wrap_angle
from services.controller import core
from services.sim.metrics import _max_abs
from services.sim.plant import plant_step, plant_step_f


def bits(a) -> bytes:
    return np.asarray(a, dtype=float).tobytes()


def _array_torque(X, Xdot, ref, t_ns, gains, params):
    """The array form the fast path replaces: reference_at + computed_torque + clip_wheels."""
    Xd, Xd_dot, Xd_ddot = reference_at(ref, t_ns)
    u = core.computed_torque(X, Xdot, Xd, Xd_dot, Xd_ddot, gains, params.M0_nom, params.l)
    return core.clip_wheels(u, params.f_max)


def _cases(n=400, seed=7):
    rng = np.random.default_rng(seed)
    for i in range(n):
        scale = 10.0 ** rng.integers(-6, 3)
        X = rng.normal(size=3) * scale
        X[2] = rng.uniform(-40, 40)  # far outside (−π, π]: the wrap matters
        Xdot = rng.normal(size=3) * scale
        Xd, Xv, Xa = (rng.normal(size=3) * scale for _ in range(3))
        if i % 10 == 0:  # on the reference at rest: zero errors (signed zeros)
            X, Xdot, Xv, Xa = Xd.copy(), np.zeros(3), np.zeros(3), np.zeros(3)
        if i % 10 == 1:
            Xd = -np.zeros(3)
            X, Xdot, Xv, Xa = -np.zeros(3), -np.zeros(3), -np.zeros(3), -np.zeros(3)
        stamp = int(rng.integers(0, 10**10))
        yield X, Xdot, RefSample(stamp, Xd, Xv, Xa, stamp + 50_000_000), stamp + int(rng.integers(0, 60_000_000))


@pytest.mark.parametrize("gains", [PAPER_SAFE, PAPER_UNCONSTRAINED])
def test_step_fast_path_equals_the_array_form_bit_for_bit(gains):
    params = core.ControllerParams(gains=gains, m_nom=47.0, f_max=300.0).validate()
    assert params.m0_diag is not None
    clipped_seen = False
    for X, Xdot, ref, t_ns in _cases():
        state = core.ControllerState(mode="track", last_ref=ref)
        new, u, mode = core.step(state, t_ns, X, Xdot, ref, False, params)
        assert mode == "track"
        u_ref, clipped = _array_torque(X, Xdot, ref, t_ns, gains, params)
        assert bits(u) == bits(u_ref)
        assert new.clipped_steps == int(clipped)
        clipped_seen |= clipped
        assert bits(new.est_X) == bits(X) and new.est_X is not X
    assert clipped_seen, "the cases must reach the clipped branch too"


def test_torque_f_equals_computed_torque_and_declines_non_finite():
    params = core.ControllerParams().validate()
    g = PAPER_SAFE
    for X, Xdot, ref, t_ns in _cases(200, seed=11):
        Xd, Xv, Xa = reference_at(ref, t_ns)
        u = core._torque_f(*X.tolist(), *Xdot.tolist(), tuple(Xd.tolist()), tuple(Xv.tolist()), tuple(Xa.tolist()),
                           list(g.kp), list(g.kd), params.m0_diag, params.l)
        assert bits(u) == bits(core.computed_torque(X, Xdot, Xd, Xv, Xa, g, params.M0_nom, params.l))
    big = (1e308, 0.0, 0.0)
    assert core._torque_f(0, 0, 0, 0, 0, 0, (0.0,) * 3, big, big, list(g.kp), list(g.kd), params.m0_diag,
                          params.l) is None


def test_step_state_is_the_constructor_state():
    """The state `step` assembles field by field equals one built by the dataclass constructor."""
    params = core.ControllerParams().validate()
    X, Xdot, ref, t_ns = next(_cases(1))
    import dataclasses

    old = core.ControllerState(steps=4, clipped_steps=2, gain_switches=1)
    before = dict(vars(old))
    new, _, _ = core.step(old, t_ns, X, Xdot, ref, False, params)
    assert vars(old) == before, "the old state is not touched"
    rebuilt = core.ControllerState(**{f.name: getattr(new, f.name) for f in dataclasses.fields(new)})
    assert vars(new).keys() == vars(rebuilt).keys() == {f.name for f in dataclasses.fields(new)}
    assert (new.steps, new.track_steps, new.clipped_steps, new.gain_switches, new.last_ref) == (5, 1, 2, 1, ref)
    assert dataclasses.replace(new, mode="idle").steps == 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        new.mode = "idle"


def test_wrap_angle_float_path_equals_array_path():
    a = np.concatenate([np.linspace(-50, 50, 2001), [-math.pi, math.pi, -0.0, 0.0, 1e-300, -1e-17]])
    fast = [wrap_angle(float(v)) for v in a]
    assert bits(fast) == bits([wrap_angle(np.float64(v)) for v in a])
    assert all(-math.pi < v <= math.pi for v in fast)


def test_refsample_floats_and_validation():
    r = RefSample(5, [1, 2, 3], np.array([0.5, -0.0, 2.0]), (0.0, 0.0, 1e-9))
    assert r.floats == ((1.0, 2.0, 3.0), (0.5, -0.0, 2.0), (0.0, 0.0, 1e-9))
    assert all(type(v) is float for f in r.floats for v in f)
    for bad in ([1.0, math.nan, 0.0], [math.inf, 0, 0], [1.0, 2.0], np.zeros((2, 2))):
        with pytest.raises(ValueError, match="3 finite numbers"):
            RefSample(0, bad, np.zeros(3), np.zeros(3))


def test_max_abs_equals_numpy():
    rng = np.random.default_rng(3)
    for _ in range(200):
        u = rng.normal(size=3) * 10.0 ** rng.integers(-3, 4)
        assert bits(_max_abs(u)) == bits(float(np.max(np.abs(u))))
    for u in ([math.nan, 1.0, 2.0], [1.0, math.nan, 2.0], [3.0, 1.0, math.nan], [-0.0, 0.0, -0.0], [math.inf, 1, 2]):
        assert bits(_max_abs(np.array(u))) == bits(float(np.max(np.abs(np.array(u)))))
        assert bits(_max_abs(u)) == bits(float(np.max(np.abs(np.array(u)))))


def test_integrate_f_and_plant_step_f_equal_the_array_forms():
    plant = PlantParams(m=71.0)
    gate = PlantGate(GateParams(f_max=plant.f_max))
    rng = np.random.default_rng(5)
    for i in range(100):
        X, Xdot = rng.normal(size=3), rng.normal(size=3)
        u = rng.normal(size=3) * (900.0 if i % 4 == 0 else 100.0)  # some saturate
        X1, V1 = integrate(X, Xdot, u, 0.005, 5, plant)
        assert bits(integrate_f(X.tolist() + Xdot.tolist(), u, 0.005, 5, plant)) == bits([*X1, *V1])
        cmd = Command(1000, u, "track")
        rep, X2, V2 = plant_step(gate, plant, 1000, X, Xdot, cmd, 0.005, 5)
        rep_f, S = plant_step_f(gate, plant, 1000, X.tolist() + Xdot.tolist(), cmd, 0.005, 5)
        assert bits(rep_f.u_applied) == bits(rep.u_applied) and rep_f.saturated == rep.saturated
        assert bits(S) == bits([*X2, *V2])
        stale = Command(0, u, "track")  # past the watchdog: the hold brake reads the rim speeds
        rep, _, _ = plant_step(gate, plant, 10**9, X, Xdot, stale, 0.005, 5)
        rep_f, _ = plant_step_f(gate, plant, 10**9, X.tolist() + Xdot.tolist(), stale, 0.005, 5)
        assert rep.holding and bits(rep_f.u_applied) == bits(rep.u_applied)
    S = [0.0] * 6
    assert plant_step_f(gate, plant, 0, S, None, 0.005, 5, advance=False)[1] is S


def _rk4_reference(state, u, h, n, params):
    """The RK4 kernel before its issue-15 hoisting (every stage written out), kept to pin the bits."""
    from services.common.model import _body_force

    fbx, fby, torque, inv_mt, inv_it = _body_force(np.asarray(u, dtype=float), params)
    ath = torque * inv_it
    x, y, th, vx, vy, w = state
    h2 = 0.5 * h
    for _ in range(n):
        c, s = math.cos(th), math.sin(th)
        ax1, ay1 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        vx2, vy2, w2 = vx + h2 * ax1, vy + h2 * ay1, w + h2 * ath
        th2 = th + h2 * w
        c, s = math.cos(th2), math.sin(th2)
        ax2, ay2 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        vx3, vy3, w3 = vx + h2 * ax2, vy + h2 * ay2, w + h2 * ath
        th3 = th + h2 * w2
        c, s = math.cos(th3), math.sin(th3)
        ax3, ay3 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        vx4, vy4, w4 = vx + h * ax3, vy + h * ay3, w + h * ath
        th4 = th + h * w3
        c, s = math.cos(th4), math.sin(th4)
        ax4, ay4 = (c * fbx - s * fby) * inv_mt, (s * fbx + c * fby) * inv_mt
        h6 = h / 6.0
        x += h6 * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4)
        y += h6 * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4)
        th += h6 * (w + 2.0 * w2 + 2.0 * w3 + w4)
        vx += h6 * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4)
        vy += h6 * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4)
        w += h * ath
    return [x, y, th, vx, vy, w]


def test_rk4_kernel_equals_the_written_out_rk4():
    plant = PlantParams(m=33.0)
    rng = np.random.default_rng(9)
    for _ in range(200):
        S = (rng.normal(size=6) * 10.0 ** rng.integers(-3, 2)).tolist()
        u = rng.normal(size=3) * 300.0
        n = int(rng.integers(1, 8))
        assert bits(integrate_f(S, u, 0.005, n, plant)) == bits(_rk4_reference(S, u, 0.005 / n, n, plant))
