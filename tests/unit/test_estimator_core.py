"""Estimator core (issue 6 part 3): convergence, latency compensation, θ wrap, coasting, gating, bad inputs.

The truth is services.common.model.integrate at 1 kHz with known wheel forces (changed at the 200 Hz control rate);
the camera takes a frame every 33 ms (on the 1 ms grid, so stamps fall between control ticks) with Gaussian
noise, and each frame reaches the estimator `latency` later, at the next control tick.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.model import B_inv, PlantParams, integrate
from services.estimator.core import (
    Estimator,
    EstimatorInputError,
    EstimatorNotReady,
    EstimatorParams,
    EstimatorParamsError,
    wrap_angle,
)

MS = 1_000_000  # ns
PLANT = PlantParams()
CAM_STD = np.array([0.01, 0.01, math.radians(1.0)])  # m, m, rad


def _forces(t: float, X: np.ndarray, spin: float) -> np.ndarray:
    """Wheel forces (N) giving a ≈ 0.3 m/s circle of radius 0.6 m and a heading that oscillates (or spins)."""
    a_des = np.array([0.15 * math.cos(0.5 * t), 0.15 * math.sin(0.5 * t), 0.6 * math.sin(0.7 * t)])
    if spin:
        a_des[2] = 0.0
    return B_inv(float(X[2]), PLANT.l) @ (PLANT.M0() @ a_des)


def simulate(
    duration_s: float = 12.0,
    latency_ms: int = 80,
    params: EstimatorParams | None = None,
    spin: float = 0.0,
    gap: tuple[float, float] | None = None,
    outlier_at: float | None = None,
    wrap_camera: bool = True,
    seed: int = 1,
    true_plant: PlantParams = PLANT,
):
    """Run the truth and the estimator; return per-tick logs (t, true X, est X, est std, degraded) and the estimator.

    The forces are computed for the nominal PLANT (as the controller does); the truth moves as `true_plant`."""
    rng = np.random.default_rng(seed)
    X, Xd = np.zeros(3), np.array([0.0, -0.3, spin])
    est = Estimator(params or EstimatorParams())
    pending: list[tuple[int, int, np.ndarray]] = []  # (arrival ns, stamp ns, z)
    log_t, log_true, log_est, log_std, log_deg = [], [], [], [], []
    u = _forces(0.0, X, spin)
    n_ms = int(duration_s * 1000)
    for k in range(1, n_ms + 1):
        X, Xd = integrate(X, Xd, u, 1e-3, 1, true_plant)  # truth over ((k−1) ms, k ms]
        t_ns = k * MS
        if k % 33 == 0:  # camera frame taken now
            t_s = k * 1e-3
            if not (gap and gap[0] <= t_s < gap[1]):
                z = X + rng.normal(0.0, CAM_STD)
                if outlier_at is not None and abs(t_s - outlier_at) < 0.0165:
                    z = z + np.array([0.5, -0.4, 0.0])
                if wrap_camera:
                    z[2] = wrap_angle(z[2])
                pending.append((t_ns + latency_ms * MS, t_ns, z))
        if k % 5 == 0:  # control tick (200 Hz): predict with the forces held over the last period
            est.predict(t_ns, forces=u)
            while pending and pending[0][0] <= t_ns:
                _, stamp, z = pending.pop(0)
                est.update_pose(stamp, z, CAM_STD)
            if est.ready:
                e = est.estimate()
                log_t.append(k * 1e-3)
                log_true.append(np.concatenate([X, Xd]))
                log_est.append(np.concatenate([e.X, e.Xdot]))
                log_std.append(e.std)
                log_deg.append(e.degraded)
            u = _forces(k * 1e-3, X, spin)
    return (
        np.array(log_t),
        np.array(log_true),
        np.array(log_est),
        np.array(log_std),
        np.array(log_deg),
        est,
    )


def _rms_pos(t, true, est, after: float = 2.0) -> float:
    m = t >= after
    return float(np.sqrt(np.mean(np.sum((true[m, :2] - est[m, :2]) ** 2, axis=1))))


def _rms_cam_pos() -> float:
    return float(math.hypot(CAM_STD[0], CAM_STD[1]))


def test_converges_well_below_camera_noise():
    t, true, est, std, deg, e = simulate()
    rms = _rms_pos(t, true, est)
    rms_th = float(np.sqrt(np.mean([wrap_angle(a) ** 2 for a in (true[t >= 2, 2] - est[t >= 2, 2])])))
    rms_v = float(np.sqrt(np.mean(np.sum((true[t >= 2, 3:5] - est[t >= 2, 3:5]) ** 2, axis=1))))
    # Camera position noise is 14.1 mm RMS (1 cm per axis, 80 ms late); the filter must be < 60 % of it.
    assert rms < 0.6 * _rms_cam_pos(), rms
    assert rms_th < 0.6 * CAM_STD[2], rms_th  # heading: below 60 % of the camera's 1°
    assert rms_v < 0.03, rms_v  # velocity: 3 cm/s RMS at 0.3 m/s
    assert e.stats.poses_rejected == 0 and e.stats.poses_stale == 0
    assert not deg[t >= 2].any()
    # The reported std is consistent with the error (within a factor 2 each way, position).
    ratio = rms / float(np.sqrt(np.mean(std[t >= 2, 0] ** 2 + std[t >= 2, 1] ** 2)))
    assert 0.5 < ratio < 2.0, ratio


def test_latency_compensation_beats_naive_fusion():
    t, true, est, _, _, _ = simulate(latency_ms=80)
    t2, true2, est2, _, _, e2 = simulate(latency_ms=80, params=EstimatorParams(compensate_latency=False))
    rms_comp, rms_naive = _rms_pos(t, true, est), _rms_pos(t2, true2, est2)
    # At 0.3 m/s an 80 ms delay is 24 mm of lag; compensation must cut the error at least 2.5×.
    assert rms_comp < rms_naive / 2.5, (rms_comp, rms_naive)
    assert rms_comp < 0.6 * _rms_cam_pos()


def test_load_is_estimated_from_the_motion_the_camera_sees():
    """The nominal model carries 60 kg, the true cushion is empty (0 kg): with `estimate_load` the filter learns
    the load from poses alone (no encoders) and its velocity error drops to that of a filter with the right
    model; without it the load stays 60 kg and the velocity is worse."""
    empty = PLANT.with_load(0.0)
    t, true, est, _, _, e = simulate(duration_s=12.0, true_plant=empty, params=EstimatorParams(estimate_load=True))
    t0, true0, est0, _, _, e0 = simulate(duration_s=12.0, true_plant=empty)
    tr, truer, estr, _, _, _ = simulate(duration_s=12.0, true_plant=empty,
                                        params=EstimatorParams(plant=empty))  # the filter given the truth

    def rms_v(t, true, est):
        m = t >= 6.0
        return float(np.sqrt(np.mean(np.sum((true[m, 3:5] - est[m, 3:5]) ** 2, axis=1))))

    final = e.estimate()
    assert abs(final.load_kg - 0.0) < 10.0 and final.load_std_kg < 10.0, (final.load_kg, final.load_std_kg)
    assert e0.estimate().load_kg == 60.0 and e0.estimate().load_std_kg == 0.0
    v_est, v_fixed, v_right = rms_v(t, true, est), rms_v(t0, true0, est0), rms_v(tr, truer, estr)
    assert v_est < 0.7 * v_fixed, (v_est, v_fixed)
    assert v_est < 1.5 * v_right, (v_est, v_right)


def test_load_estimate_stays_within_its_bounds():
    """A load far outside [0, load_max_kg] is never reported: the estimate is clipped after each update."""
    heavy = PLANT.with_load(400.0)
    _, _, _, _, _, e = simulate(duration_s=6.0, true_plant=heavy,
                                params=EstimatorParams(estimate_load=True, load_max_kg=120.0))
    assert 0.0 <= e.estimate().load_kg <= 120.0
    _, _, _, _, _, e = simulate(duration_s=6.0, true_plant=PLANT.with_load(0.0),
                                params=EstimatorParams(plant=PLANT.with_load(5.0), estimate_load=True))
    assert 0.0 <= e.estimate().load_kg < 6.0


def test_theta_wrap_across_pi():
    # Spin at 1 rad/s for 12 s (≈ 2 turns) with the camera reporting θ in (−π, π].
    t, true, est, _, _, e = simulate(spin=1.0, duration_s=12.0)
    assert true[-1, 2] > 3 * math.pi  # really crossed ±π several times
    err = true[:, 2] - est[:, 2]  # the estimate is continuous, like the plant's θ
    assert float(np.sqrt(np.mean(err[t >= 1.0] ** 2))) < 0.6 * CAM_STD[2]
    assert np.max(np.abs(err[t >= 1.0])) < math.radians(3.0)
    # No 2π jumps once converged (1 rad/s × 5 ms = 0.005 rad per tick, plus corrections).
    assert np.max(np.abs(np.diff(est[t >= 1.0, 2]))) < 0.05
    assert e.stats.poses_rejected == 0


def test_coasts_during_camera_gap_then_recovers():
    t, true, est, std, deg, e = simulate(duration_s=10.0, gap=(4.0, 5.0))
    pos_std = np.hypot(std[:, 0], std[:, 1]) / math.sqrt(2.0)
    before = pos_std[(t > 3.5) & (t < 4.0)].max()
    # The last frame before the gap arrives at ≈ 4.08 s; the first after it is taken at 5.016 s.
    in_gap = (t > 4.1) & (t < 5.09)
    peak = pos_std[in_gap].max()
    assert peak > 4.0 * before, (before, peak)
    assert np.all(np.diff(pos_std[in_gap]) >= -1e-12)  # grows monotonically while coasting
    assert deg[in_gap].any() and not deg[(t > 3.0) & (t < 4.0)].any()
    # Coasting error stays within the reported 3σ (per-axis position std).
    err = np.abs(true[in_gap, :2] - est[in_gap, :2])
    assert np.all(err <= 3.0 * std[in_gap, :2] + 1e-3)
    after = t > 6.0
    assert not deg[after].any()
    assert _rms_pos(t[after], true[after], est[after], after=6.0) < 0.6 * _rms_cam_pos()
    assert e.stats.poses_rejected == 0


def test_outlier_rejected_and_counted():
    t, true, est, _, _, e = simulate(duration_s=6.0, outlier_at=3.003)
    assert e.stats.poses_rejected == 1
    assert e.stats.last_mahalanobis2 < 16.3  # later poses are accepted again
    m = t > 3.0
    assert np.max(np.linalg.norm(true[m, :2] - est[m, :2], axis=1)) < 0.02  # the 0.64 m jump never got in


def test_gating_resets_after_many_rejects():
    est = Estimator(EstimatorParams(max_consecutive_rejects=3), t_ns=0, X0=[0.0, 0.0, 0.0], std0=[0.01] * 6)
    z = np.array([2.0, 0.0, 0.0])
    results = []
    for k in range(1, 6):
        est.predict(k * 10 * MS)
        results.append(est.update_pose(k * 10 * MS, z, CAM_STD))
    assert results == [False, False, False, True, True]
    assert est.stats.resets == 1 and est.stats.poses_rejected == 3
    assert est.estimate().X[0] == pytest.approx(2.0, abs=0.05)


def test_stale_pose_dropped():
    est = Estimator(EstimatorParams(buffer_s=0.2), t_ns=0, X0=[0.0, 0.0, 0.0])
    for k in range(1, 101):
        est.predict(k * 5 * MS)
    assert est.update_pose(100 * MS, [0.0, 0.0, 0.0], CAM_STD) is False  # 0.4 s old, buffer 0.2 s
    assert est.stats.poses_stale == 1


def test_delayed_first_pose_initialises_and_replays():
    est = Estimator()
    with pytest.raises(EstimatorNotReady):
        est.estimate()
    for k in range(1, 21):
        est.predict(k * 5 * MS, accel=[1.0, 0.0, 0.0])
    est.update_pose(50 * MS, [0.0, 0.0, 0.0], CAM_STD)  # taken at 50 ms, arrives at 100 ms
    e = est.estimate()
    assert e.X[0] == pytest.approx(0.5 * 1.0 * 0.05**2, abs=1e-9)  # ½ a t² over the 50 ms replayed
    assert e.Xdot[0] == pytest.approx(0.05, abs=1e-9)


def test_inputs_before_initialisation_stay_bounded():
    est = Estimator(EstimatorParams(buffer_s=0.2))
    for k in range(1, 1001):
        est.predict(k * 5 * MS)
    assert len(est._events) <= 41  # 0.2 s at 200 Hz, plus the boundary step


def test_known_accel_prediction_is_exact():
    # Constant generalised acceleration: the discrete model is exact (tolerance 1e-12 m).
    est = Estimator(t_ns=0, X0=[1.0, 2.0, 0.5], Xdot0=[0.1, 0.0, 0.2])
    for k in range(1, 201):
        est.predict(k * 5 * MS, accel=[0.2, -0.1, 0.3])
    e = est.estimate()
    np.testing.assert_allclose(e.X, [1.0 + 0.1 + 0.1, 2.0 - 0.05, 0.5 + 0.2 + 0.15], atol=1e-12)
    np.testing.assert_allclose(e.Xdot, [0.3, -0.1, 0.5], atol=1e-12)


def test_body_velocity_update():
    est = Estimator(t_ns=0, X0=[0.0, 0.0, math.pi / 2], Xdot0=[0.0, 0.0, 0.0])
    for k in range(1, 41):
        est.predict(k * 5 * MS)
        est.update_velocity(k * 5 * MS, [0.2, 0.0, 0.0], [0.005, 0.005, 0.01])  # forward in the body = +y
    e = est.estimate()
    assert e.Xdot[1] == pytest.approx(0.2, abs=0.01)
    assert abs(e.Xdot[0]) < 0.01


def test_estimate_extrapolates_without_advancing():
    est = Estimator(t_ns=0, X0=[0.0, 0.0, 0.0], Xdot0=[1.0, 0.0, 0.0])
    e = est.estimate(100 * MS)
    assert e.X[0] == pytest.approx(0.1, abs=1e-12) and est.t_ns == 0
    X, Xdot, std, degraded = e
    assert std.shape == (6,) and isinstance(degraded, bool)


@pytest.mark.parametrize(
    "call",
    [
        lambda e: e.update_pose(0, [math.nan, 0.0, 0.0], CAM_STD),
        lambda e: e.update_pose(0, [0.0, 0.0, 0.0], [0.01, math.inf, 0.01]),
        lambda e: e.update_pose(0, [0.0, 0.0, 0.0], [0.01, 0.0, 0.01]),
        lambda e: e.update_pose(0.5, [0.0, 0.0, 0.0], CAM_STD),
        lambda e: e.update_pose(0, [0.0, 0.0], CAM_STD),
        lambda e: e.predict(5 * MS, forces=[0.0, math.nan, 0.0]),
        lambda e: e.predict(5 * MS, accel=[math.inf, 0.0, 0.0]),
        lambda e: e.predict(5 * MS, accel=[0.0] * 3, forces=[0.0] * 3),
        lambda e: e.predict(-1),
        lambda e: e.update_velocity(0, [0.0, math.nan, 0.0], [0.01] * 3),
        lambda e: e.reset(0, [0.0, math.nan, 0.0]),
    ],
)
def test_bad_inputs_raise_value_error(call):
    est = Estimator(t_ns=0, X0=[0.0, 0.0, 0.0])
    with pytest.raises(EstimatorInputError) as info:
        call(est)
    assert isinstance(info.value, ValueError)
    msg = str(info.value)
    assert msg.endswith(".") and "\n" not in msg


@pytest.mark.parametrize(
    "kwargs",
    [
        {"accel_psd": (0.1, math.nan, 0.1)},
        {"accel_psd": (0.1, 0.1)},
        {"buffer_s": 0.0},
        {"gate_chi2": math.nan},
        {"degraded_pos_std_m": -1.0},
        {"max_consecutive_rejects": 0},
        {"plant": PlantParams(M=-1.0)},
        {"estimate_load": 1},
        {"load_std0_kg": 0.0},
        {"load_psd": math.inf},
        {"load_max_kg": 50.0},  # below the nominal 60 kg
    ],
)
def test_bad_params_raise(kwargs):
    with pytest.raises(EstimatorParamsError):
        EstimatorParams(**kwargs).validate()


def test_wrap_angle():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
