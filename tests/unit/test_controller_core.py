"""Computed-torque controller (eq. 6), stop law and the controller state machine."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.gains import GAIN_PRESETS, PAPER_SAFE, PAPER_UNCONSTRAINED, Gains
from services.common.limits import A_SAFE
from services.common.model import B, PlantParams, accel, integrate
from services.common.reference import RefSample, reference_at, wrap_angle
from services.controller.core import (
    ControllerParams,
    ControllerState,
    StopParams,
    computed_torque,
    controlled_stop,
    controlled_stop_accel,
    reset_estop,
    stale_state_step,
    state_is_stale,
    step,
)

MS = 1_000_000
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


# -- wrap_angle ------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(a=finite)
def test_wrap_angle_range_and_congruence(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9 * max(1.0, abs(a))
    assert wrap_angle(w) == w  # idempotent


@settings(deadline=None)
@given(a=st.lists(finite, min_size=1, max_size=20))
def test_wrap_angle_vector_matches_scalar(a):
    v = wrap_angle(np.array(a))
    assert np.all(v > -math.pi) and np.all(v <= math.pi)
    np.testing.assert_allclose(v, [wrap_angle(x) for x in a], rtol=0, atol=1e-9)


def test_wrap_angle_edges():
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi, abs=1e-12)
    assert wrap_angle(0.0) == 0.0
    np.testing.assert_array_equal(wrap_angle(np.array([-math.pi, math.pi])), [math.pi, math.pi])
    assert np.all(wrap_angle(np.array([-1e-17, -5e-324])) <= 0.0)  # np.mod rounding to 2π must not give −π


# -- gains -----------------------------------------------------------------------------

def test_paper_presets():
    assert GAIN_PRESETS["paper-safe"] is PAPER_SAFE
    assert PAPER_SAFE.kp == (-20.59, -25.34, -4.59) and PAPER_SAFE.kd == (-5.18, -5.18, -10.02)
    assert PAPER_UNCONSTRAINED.kp == (-51.0, -55.0, -21.0) and PAPER_UNCONSTRAINED.kd == (-16.0, -28.0, -13.0)
    np.testing.assert_array_equal(PAPER_SAFE.Kp, np.diag([-20.59, -25.34, -4.59]))


@pytest.mark.parametrize(
    "kp, kd",
    [((1.0, -1.0, -1.0), (-1.0, -1.0, -1.0)), ((-1.0, -1.0, 0.0), (-1.0, -1.0, -1.0)),
     ((-1.0, -1.0, -1.0), (-1.0, math.nan, -1.0)), ((-1.0, -1.0), (-1.0, -1.0, -1.0)),
     ((-1.0, -1.0, -math.inf), (-1.0, -1.0, -1.0))],
)
def test_gains_validate_rejects(kp, kd):
    with pytest.raises(ValueError):
        Gains(kp=kp, kd=kd).validate()


def test_controller_params_validate():
    ControllerParams().validate()
    for bad in ({"m_nom": -1.0}, {"ref_timeout_s": 0.0}, {"state_timeout_s": math.nan},
                {"stop": StopParams(tau_s=0.0)}):
        with pytest.raises(ValueError):
            ControllerParams(**bad).validate()
    np.testing.assert_allclose(ControllerParams(m_nom=50).M0_nom, PlantParams(m=50).M0(), rtol=0, atol=0)


# -- computed torque -------------------------------------------------------------------

vec3 = st.lists(st.floats(-3, 3), min_size=3, max_size=3).map(np.array)


@settings(max_examples=100, deadline=None)
@given(X=vec3, V=vec3, Xd=vec3, Vd=vec3, Ad=vec3)
def test_computed_torque_realises_the_error_dynamics(X, V, Xd, Vd, Ad):
    # On the exact model, M0⁻¹ B(θ) u = Ẍd + Kp e1 + Kd e2 (eq. 6 ⇒ eq. 7).
    p = PlantParams()
    u = computed_torque(X, V, Xd, Vd, Ad, PAPER_SAFE, p.M0(), p.l)
    e1 = X - Xd
    e1[2] = wrap_angle(e1[2])
    want = Ad + PAPER_SAFE.kp_vec * e1 + PAPER_SAFE.kd_vec * (V - Vd)
    np.testing.assert_allclose(accel(X, u, p), want, rtol=1e-10, atol=1e-10)


def test_theta_error_is_wrapped():
    p = PlantParams()
    X = np.array([0.0, 0.0, math.pi - 0.01])
    u = computed_torque(X, np.zeros(3), np.array([0.0, 0.0, -math.pi + 0.01]), np.zeros(3), np.zeros(3),
                        PAPER_SAFE, p.M0(), p.l)
    # e1,θ = −0.02 rad (the short way), not 2π − 0.02.
    assert accel(X, u, p)[2] == pytest.approx(PAPER_SAFE.kp[2] * -0.02, rel=1e-9)


def _circle(t, R=1.0, w=0.3):
    c, s = math.cos(w * t), math.sin(w * t)
    Xd = np.array([R * c, R * s, w * t + math.pi / 2])
    Vd = np.array([-R * w * s, R * w * c, w])
    Ad = np.array([-R * w * w * c, -R * w * w * s, 0.0])
    return Xd, Vd, Ad


@pytest.mark.parametrize("gains", [PAPER_SAFE, PAPER_UNCONSTRAINED])
def test_tracks_a_circle_on_the_exact_model(gains):
    p = PlantParams()
    X, V = np.array([1.2, -0.1, 1.3]), np.zeros(3)  # 0.2 m, 0.1 m, 0.27 rad off, at rest
    dt, T = 0.005, 30.0
    errs = []
    for k in range(int(T / dt)):
        Xd, Vd, Ad = _circle(k * dt)
        e = X - Xd
        e[2] = wrap_angle(e[2])
        errs.append(np.max(np.abs(e)))
        u = computed_torque(X, V, Xd, Vd, Ad, gains, p.M0(), p.l)
        X, V = integrate(X, V, u, dt, 5, p)
    assert errs[0] > 0.2
    # Error → 0: after 30 s (≥ 14 time constants of the slowest mode) it is below 1e-5.
    assert max(errs[-200:]) < 1e-5


# -- controlled stop -------------------------------------------------------------------

@settings(max_examples=15, deadline=None)
@given(
    V=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-2, 2)).map(np.array),
    theta=st.floats(-math.pi, math.pi),
    m_true=st.floats(0, 75),
)
def test_controlled_stop_never_increases_theta_dot_and_reaches_rest(V, theta, m_true):
    cp = ControllerParams()
    plant = PlantParams(m=m_true)
    X = np.array([0.0, 0.0, theta])
    w0 = abs(V[2])
    prev = w0
    for _ in range(2000):  # 10 s at 200 Hz; check at every 1 kHz physics step
        u = controlled_stop(X, V, cp.M0_nom, cp.l, cp.stop)
        for _ in range(5):
            X, V = integrate(X, V, u, 0.001, 1, plant)
            assert abs(V[2]) <= prev + 1e-12
            prev = abs(V[2])
    assert np.max(np.abs(V)) < 1e-6


def test_controlled_stop_accel_limits():
    sp = StopParams(tau_s=0.5, acc_lin_max=1.0, acc_ang_max=0.8)
    a = controlled_stop_accel(np.array([3.0, 4.0, -2.0]), sp)
    assert math.hypot(a[0], a[1]) == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(a[:2] / np.linalg.norm(a[:2]), [-0.6, -0.8], rtol=1e-12)
    assert a[2] == pytest.approx(0.8, rel=1e-12)
    np.testing.assert_allclose(controlled_stop_accel(np.array([0.1, 0.0, 0.1]), sp), [-0.2, 0.0, -0.2], rtol=1e-12)
    np.testing.assert_array_equal(controlled_stop_accel(np.zeros(3), sp), np.zeros(3))


def test_controlled_stop_scaling_keeps_torque_sign():
    cp = ControllerParams(stop=StopParams(acc_lin_max=50.0, acc_ang_max=50.0))
    X, V = np.array([0.0, 0.0, 0.4]), np.array([10.0, -5.0, 0.3])
    u = controlled_stop(X, V, cp.M0_nom, cp.l, cp.stop)
    u_lim = controlled_stop(X, V, cp.M0_nom, cp.l, cp.stop, f_max=20.0)
    assert np.max(np.abs(u_lim)) == pytest.approx(20.0, rel=1e-12)
    assert np.sign(u_lim.sum()) == np.sign(u.sum()) == -1.0  # torque still opposes θ̇ > 0
    np.testing.assert_allclose(u_lim / np.linalg.norm(u_lim), u / np.linalg.norm(u), rtol=1e-12)


# -- references ------------------------------------------------------------------------

def _ref(stamp_ms, Xd=(0.0, 0.0, 0.5), Vd=(0.5, 0.0, 0.0), Ad=(0.0, 0.0, 0.0), next_ms=None, mode="track"):
    nxt = 0 if next_ms == 0 else (stamp_ms + 50 if next_ms is None else next_ms) * MS
    return RefSample(stamp_ms * MS, np.array(Xd), np.array(Vd), np.array(Ad), nxt, mode)


def test_reference_at_is_second_order_extrapolation():
    r = _ref(1000, Xd=(1.0, 2.0, 0.3), Vd=(0.5, -0.2, 0.1), Ad=(0.2, 0.4, -1.0))
    Xd, Vd, Ad = reference_at(r, 1000 * MS + 30 * MS)
    dt = 0.03
    np.testing.assert_allclose(Xd, [1 + 0.5 * dt + 0.1 * dt * dt, 2 - 0.2 * dt + 0.2 * dt * dt,
                                    0.3 + 0.1 * dt - 0.5 * dt * dt], rtol=0, atol=1e-15)
    np.testing.assert_allclose(Vd, [0.5 + 0.2 * dt, -0.2 + 0.4 * dt, 0.1 - dt], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(Ad, [0.2, 0.4, -1.0])
    np.testing.assert_array_equal(reference_at(r, r.stamp_ns)[0], r.Xd)


@pytest.mark.parametrize("bad", [{"Xd": (0.0, math.nan, 0.0)}, {"Vd": (1.0, 2.0)}, {"mode": "warp"}])
def test_ref_sample_validation(bad):
    kw = {"Xd": (0.0, 0.0, 0.0), "Vd": (0.0, 0.0, 0.0), "mode": "track"} | bad
    with pytest.raises(ValueError):
        RefSample(0, kw["Xd"], kw["Vd"], (0.0, 0.0, 0.0), 0, kw["mode"])


# -- state machine ---------------------------------------------------------------------

P = ControllerParams()
X0, V0 = np.array([0.0, 0.0, 0.5]), np.array([0.5, 0.0, 0.0])


def test_no_reference_is_idle_and_brakes():
    s, u, mode = step(ControllerState(), 0, X0, V0, None, False, P)
    assert mode == "idle" and s.mode == "idle"
    assert accel(X0, u, PlantParams())[0] < 0  # braking the forward motion
    s, u, mode = step(s, 5 * MS, X0, np.zeros(3), None, False, P)
    np.testing.assert_allclose(u, 0.0, atol=1e-12)  # at rest: no force


def test_track_uses_extrapolated_reference():
    r = _ref(0)
    s, u, mode = step(ControllerState(), 20 * MS, X0 + [0.01, 0, 0], V0, r, False, P)
    assert mode == "track" and s.refs_received == 1
    Xd, Vd, Ad = reference_at(r, 20 * MS)
    np.testing.assert_allclose(u, computed_torque(X0 + [0.01, 0, 0], V0, Xd, Vd, Ad, P.gains, P.M0_nom, P.l),
                               rtol=1e-12, atol=1e-12)


def test_stale_reference_stops_until_a_fresh_one_arrives():
    r = _ref(0)  # promises the next sample at 50 ms; stale after 50 + 100 ms
    s = ControllerState()
    s, _, mode = step(s, 150 * MS, X0, V0, r, False, P)
    assert mode == "track"
    s, u, mode = step(s, 150 * MS + 1, X0, V0, r, False, P)
    assert mode == "stop_stale_ref" and s.stale_ref_events == 1
    np.testing.assert_allclose(u, controlled_stop(X0, V0, P.M0_nom, P.l, P.stop), rtol=1e-12)
    s, _, mode = step(s, 200 * MS, X0, V0, None, False, P)  # the node still holds the old one
    assert mode == "stop_stale_ref" and s.stale_ref_events == 1
    # Wall clock stepping back does not un-latch with the same reference.
    s, _, mode = step(s, 100 * MS, X0, V0, r, False, P)
    assert mode == "stop_stale_ref"
    s, _, mode = step(s, 300 * MS, X0, V0, _ref(300), False, P)
    assert mode == "track" and s.stale_ref_stamp_ns is None


def test_reference_without_promise_uses_its_stamp():
    r = _ref(0, next_ms=0)
    s, _, mode = step(ControllerState(), 100 * MS, X0, V0, r, False, P)
    assert mode == "track"
    s, _, mode = step(s, 100 * MS + 1, X0, V0, r, False, P)
    assert mode == "stop_stale_ref"


def test_older_reference_is_ignored():
    s, _, _ = step(ControllerState(), 0, X0, V0, _ref(100), False, P)
    s, _, mode = step(s, 10 * MS, X0, V0, _ref(50), False, P)
    assert s.last_ref.stamp_ns == 100 * MS and s.refs_ignored == 1 and mode == "track"


def test_estop_is_latched_until_reset():
    r = _ref(0)
    s, _, mode = step(ControllerState(), 0, X0, V0, r, True, P)
    assert mode == "stop_estop" and s.estop_latched and s.estop_events == 1
    s, u, mode = step(s, 5 * MS, X0, V0, _ref(5), False, P)  # e-stop released on the bus, fresh ref
    assert mode == "stop_estop"
    np.testing.assert_allclose(u, controlled_stop(X0, V0, P.M0_nom, P.l, P.stop), rtol=1e-12)
    s = reset_estop(s)
    s, _, mode = step(s, 10 * MS, X0, V0, _ref(10), False, P)
    assert mode == "track" and not s.estop_latched
    s, _, mode = step(reset_estop(s), 15 * MS, X0, V0, _ref(15), True, P)  # reset while engaged re-latches
    assert mode == "stop_estop" and s.estop_events == 2


def test_reference_stop_mode_brakes():
    s, u, mode = step(ControllerState(), 0, X0, V0, _ref(0, Vd=(0, 0, 0), mode="stop"), False, P)
    assert mode == "idle"
    np.testing.assert_allclose(u, controlled_stop(X0, V0, P.M0_nom, P.l, P.stop), rtol=1e-12)


def test_step_is_pure():
    s0 = ControllerState()
    s1, _, _ = step(s0, 0, X0, V0, _ref(0), False, P)
    assert s0.steps == 0 and s0.last_ref is None and s1.steps == 1


def test_stale_state_dead_reckons_and_brakes():
    V = np.array([0.4, 0.0, 0.3])
    s, _, _ = step(ControllerState(), 0, X0, V, _ref(0), False, P)
    assert not state_is_stale(s, 50 * MS, P) and state_is_stale(s, 50 * MS + 1, P)
    prev = abs(V[2])
    for k in range(1, 100):
        s, u, mode = stale_state_step(s, 60 * MS + k * 20 * MS, False, P)
        assert mode == "stop_stale_state"
        assert abs(s.est_Xdot[2]) <= prev
        prev = abs(s.est_Xdot[2])
        np.testing.assert_allclose(u, controlled_stop(s.est_X, s.est_Xdot, P.M0_nom, P.l, P.stop), rtol=1e-12)
    assert s.est_X[0] > X0[0]  # the estimate kept moving forward while braking
    assert np.max(np.abs(s.est_Xdot)) < 0.01  # 2 s ≈ 4 τ of braking
    s, _, mode = stale_state_step(s, 900 * MS, True, P)
    assert mode == "stop_estop"
    _, u, mode = stale_state_step(ControllerState(), 0, False, P)
    assert mode == "stop_stale_state" and np.all(u == 0)


def test_wheel_forces_direction_uses_corrected_B():
    # u from the stop law reproduces the commanded acceleration through the (corrected) B.
    p = PlantParams()
    X, V = np.array([0.0, 0.0, math.radians(150)]), np.array([0.3, -0.2, 0.1])  # a printed-B singularity
    u = controlled_stop(X, V, p.M0(), p.l, StopParams())
    np.testing.assert_allclose(B(X[2], p.l) @ u / np.diag(p.M0()), controlled_stop_accel(V, StopParams()),
                               rtol=1e-12, atol=1e-12)


def test_gain_switch_is_bumpless_within_the_stated_bound():
    """Switching paper-safe -> paper-unconstrained mid-tracking ramps the force; no step beyond the bound."""
    from services.controller import core as c

    params = c.ControllerParams()
    new = PAPER_UNCONSTRAINED
    ref = RefSample(0, np.zeros(3), np.array([0.5, 0.0, 0.0]), np.zeros(3), next_ns=10**12)
    X, Xdot = np.array([0.05, -0.03, 0.02]), np.array([0.45, 0.02, -0.01])  # a tracking error
    dt_ns, blend_s = 5_000_000, 0.5
    st = c.ControllerState(mode="track")  # already tracking: no resume re-anchoring in the way
    st, u_prev, _ = c.step(st, 0, X, Xdot, ref, False, params)
    st = c.switch_gains(st, new, 0, params, blend_s=blend_s)
    Xd, Xd_dot, _ = reference_at(ref, 0)
    e1, e2 = X - Xd, Xdot - Xd_dot
    bound = c.gain_bump_bound(params.gains, new, e1, e2, params.M0_nom, params.l, dt_ns / 1e9, blend_s)
    steps = []
    for k in range(1, 150):
        # Hold the state fixed so only the gains change: every force change is the blend's.
        ref_k = RefSample(k * dt_ns, Xd + Xd_dot * k * dt_ns / 1e9, Xd_dot, np.zeros(3), next_ns=10**12)
        X_k = X + Xd_dot * k * dt_ns / 1e9
        st, u, _ = c.step(st, k * dt_ns, X_k, Xdot, ref_k, False, params)
        steps.append(float(np.max(np.abs(u - u_prev))))
        u_prev = u
    assert max(steps) <= bound * (1 + 1e-9)
    assert steps[-1] == pytest.approx(0.0, abs=1e-9), "after the blend the new gains hold"
    np.testing.assert_allclose(c.effective_gains(st, 149 * dt_ns, params).kp, new.kp)
    # Without the blend the same switch is one step of blend_s/dt times the bound.
    hard = c.gain_bump_bound(params.gains, new, e1, e2, params.M0_nom, params.l, 1.0, 1.0)
    assert hard > 50 * bound


def test_resuming_after_an_estop_reset_re_anchors_instead_of_a_step_response():
    """The reference moved on while the robot stood still: resuming closes the gap within the budgets."""
    from services.common.model import PlantParams, integrate
    from services.controller import core as c

    # Unconstrained gains: without re-anchoring this 0.65 rad gap is the eq13 step, 0.86 rad/s > a.
    params = c.ControllerParams(gains=PAPER_UNCONSTRAINED)
    plant = PlantParams()
    a = A_SAFE
    dt_ns = 5_000_000
    X, Xdot = np.zeros(3), np.zeros(3)
    st = c.ControllerState(mode="stop_estop", estop_latched=False)  # just reset, robot at rest
    # The reference is 0.65 rad and 0.4 m ahead, moving at 0.5 m/s (a planner that never stopped).
    peak = 0.0
    for k in range(0, 2000):
        t = k * dt_ns
        ref = RefSample(t, np.array([0.4 + 0.5 * t / 1e9, 0.0, 0.65]), np.array([0.5, 0.0, 0.0]), np.zeros(3),
                          next_ns=t + dt_ns)
        st, u, mode = c.step(st, t, X, Xdot, ref, False, params)
        assert mode == "track"
        X, Xdot = integrate(X, Xdot, u, dt_ns / 1e9, 5, plant)
        peak = max(peak, abs(Xdot[2]))
    assert peak <= params.resume_rate * 1.2 < a, f"peak |θ̇| {peak:.3f} after the reset"
    assert st.anchor is None, "the anchor has faded out"
    assert abs(X[2] - 0.65) < 1e-3, "and the robot tracks the reference again"


# -- output bound and stamp horizon (issue 11) ------------------------------------------------

def test_absurd_gains_give_commands_within_f_max_and_the_schema():
    """Kp = −1e6, Kd = −1e-3 (finite, negative: they validate) on a robot far off its path:
    every command is finite, within ±f_max per wheel, and encodes as WheelForces."""
    from schemas import WheelForces, encode

    cp = ControllerParams(gains=Gains(kp=(-1e6,) * 3, kd=(-1e-3,) * 3, source="hostile")).validate()
    assert cp.f_max == PlantParams().f_max == 750.0
    s = ControllerState()
    rng = np.random.default_rng(11)
    peak = 0.0
    for k in range(200):
        X = rng.uniform(-1e3, 1e3, 3)
        V = rng.uniform(-50.0, 50.0, 3)  # |θ̇| up to 50 rad/s, beyond the 43.8 rad/s measured
        s, u, mode = step(s, k * 5 * MS, X, V, _ref(k * 5), False, cp)
        assert mode == "track" and np.all(np.isfinite(u)) and np.max(np.abs(u)) <= cp.f_max
        encode(WheelForces(stamp_ns=k * 5 * MS, f1=float(u[0]), f2=float(u[1]), f3=float(u[2]), mode=mode))
        peak = max(peak, float(np.max(np.abs(u))))
    assert peak == cp.f_max and s.clipped_steps == 200


def test_clipping_is_per_wheel_like_the_plant_and_leaves_normal_commands_alone():
    from services.common.model import saturate
    from services.controller.core import clip_wheels

    u = np.array([900.0, -20.0, -2000.0])
    clipped, hit = clip_wheels(u, 750.0)
    assert hit and clipped.tolist() == saturate(u, 750.0)[0].tolist() == [750.0, -20.0, -750.0]
    small = np.array([556.9, -100.0, 3.0])
    same, hit = clip_wheels(small, 750.0)
    assert not hit and same.tolist() == small.tolist()
    odd, hit = clip_wheels(np.array([math.inf, -math.inf, math.nan]), 750.0)
    assert hit and odd.tolist() == [750.0, -750.0, 0.0]
    # The paper's safe gains on a small error never clip: the normal runs are unchanged.
    s, u, _ = step(ControllerState(), 20 * MS, X0 + [0.01, 0, 0], V0, _ref(0), False, P)
    assert s.clipped_steps == 0


@pytest.mark.parametrize("bad", [{"f_max": 0.0}, {"f_max": math.inf}, {"f_max": 2e6}, {"f_max": math.nan},
                                 {"ref_horizon_s": 0.0}, {"ref_horizon_s": -1.0}, {"ref_horizon_s": math.inf}])
def test_force_limit_and_horizon_are_validated(bad):
    with pytest.raises(ValueError):
        ControllerParams(**bad).validate()


def test_a_reference_from_the_far_future_is_rejected_and_the_genuine_stream_tracked():
    s, _, mode = step(ControllerState(), 0, X0, V0, _ref(0), False, P)
    forged = RefSample(10**18, np.array([5.0, 5.0, 0.0]), np.zeros(3), np.zeros(3), 10**18 + 50 * MS, "track")
    s, u_forged, mode = step(s, 5 * MS, X0, V0, forged, False, P)
    assert mode == "track" and s.refs_rejected_future == 1 and s.last_ref.stamp_ns == 0
    s, _, _ = step(s, 10 * MS, X0, V0, forged, False, P)  # the node may hand the same sample again
    assert s.refs_rejected_future == 1
    for k in range(1, 20):  # the genuine stream continues to be tracked
        s, _, mode = step(s, k * 50 * MS, X0, V0, _ref(k * 50), False, P)
        assert mode == "track" and s.last_ref.stamp_ns == k * 50 * MS
    assert s.refs_received == 20 and s.refs_rejected_future == 1 and s.stale_ref_events == 0


def test_accept_reference_rule():
    from services.controller.core import accept_reference

    h = P.ref_horizon_ns
    assert h == 250 * MS
    calls = []
    now = 1000 * MS
    held = _ref(1000)
    assert accept_reference(None, held, None, P)  # first sample, no clock yet
    assert accept_reference(held, _ref(1050), now, P)
    assert not accept_reference(held, _ref(1000), now, P) and not accept_reference(held, _ref(950), now, P)
    assert accept_reference(held, _ref(1250), now, P)  # exactly at the horizon: accepted
    assert not accept_reference(held, _ref(1251), now, P, reject=lambda *a: calls.append(a))
    assert len(calls) == 1 and calls[0][0] == "plan/reference" and "horizon" in calls[0][1]
    # A promise beyond the horizon would keep a sample fresh (and stop lockstep waits) for that long.
    assert not accept_reference(held, _ref(1050, next_ms=1050 + 251), now, P)
    # A far stamp taken before the controller had a clock does not capture it once it has one:
    far = RefSample(10**18, np.zeros(3), np.zeros(3), np.zeros(3), 10**18 + 50 * MS, "track")
    assert accept_reference(None, far, None, P)
    assert accept_reference(far, _ref(1005), now, P)
    assert not accept_reference(far, _ref(1005), None, P)  # still no clock: monotone rule only
