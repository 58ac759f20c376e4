"""The shadow twin's core (services/shadow/core.py) on data generated with eq. (1): the load estimate converges
for 15 and 60 kg, nothing is learnt without excitation, a wrong load is explained away while a jammed wheel is
not, and the load reports keep their hysteresis and rate limit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.gains import Gains
from services.common.model import B, B_inv, PlantParams, integrate
from services.common.paths import ShuttlePath
from services.controller.core import computed_torque
from services.runtime.config import load_params
from services.runtime.errors import ConfigError
from services.shadow.core import Sample, Shadow, ShadowParams

DT = 0.005  # the control period (s)


def robot(m: float, seconds: float = 3.0, force=None, lag: int = 1, jam: tuple[int, float, float] | None = None,
          V0=(0.0, 0.0, 0.0)) -> list[Sample]:
    """States at 200 Hz of eq. (1) with true load m (kg) driven by `force(t)` (N), reported as the motor bridge does:
    state j carries the force that acts `lag` periods later. jam = (wheel 1-3, from s, largest force N): that wheel
    is resisted by up to that force (the simulated ODrive's stall fault)."""
    if force is None:
        def force(t):  # incommensurate sines: translational excitation, a little torque (|θ̇| stays < 0.3 rad/s)
            F = np.array([60 * math.sin(3.1 * t), 60 * math.sin(4.4 * t + 1), 0.5 * math.sin(1.9 * t + 2)])
            return B_inv(0.0, 0.45) @ F  # body-frame force and torque -> wheel forces
    plant = PlantParams(m=m, f_max=math.inf)
    inv_m = 1.0 / np.diag(plant.M0())
    X, V = np.array([0.0, 0.0, 0.3]), np.array(V0, dtype=float)
    n = round(seconds / DT)
    us, out = [force(j * DT) for j in range(n + 1)], []
    for j in range(n):
        t = j * DT
        out.append(Sample(round(t * 1e9), X.copy(), V.copy(), us[j]))
        u = us[j - lag] if j >= lag else np.zeros(3)
        for k in range(5):
            X, V = integrate(X, V, u, DT / 5, 1, plant)
            if jam is not None and t + k * DT / 5 >= jam[1]:
                b = B(float(X[2]), plant.l)[:, jam[0] - 1]
                lam = float(b @ V) / float(b @ (inv_m * b))
                cap = jam[2] * DT / 5
                V = V - inv_m * b * min(max(lam, -cap), cap)
    return out


def tracking(m: float, seconds: float, jam: tuple[int, float, float]) -> list[Sample]:
    """Closed loop: the computed-torque controller (the LMI gains, m_nom 60 kg) tracks the shuttle path on eq. (1)
    with true load m; its command for state j acts one period later (as through the motor bridge); `jam` as in
    `robot`. A jammed wheel under open-loop forces mostly yaws the robot (at the rim the robot weighs ~6 kg); the
    controller fights the yaw, so the jam shows with its force."""
    plant, nominal = PlantParams(m=m, f_max=math.inf), PlantParams(m=60.0)
    inv_m = 1.0 / np.diag(plant.M0())
    gains = Gains(kp=(-11.5, -11.5, -27.04), kd=(-5.276, -5.276, -35.86), source="lmi")
    path = ShuttlePath()
    X, V = path.sample(0.0)[0], np.zeros(3)
    u_prev, out = np.zeros(3), []
    for j in range(round(seconds / DT)):
        t = j * DT
        Xd, Vd, Ad, _ = path.sample(t)
        u = computed_torque(X, V, Xd, Vd, Ad, gains, nominal.M0(), nominal.l)
        out.append(Sample(round(t * 1e9), X.copy(), V.copy(), u))
        for k in range(5):
            X, V = integrate(X, V, u_prev, DT / 5, 1, plant)
            if t + k * DT / 5 >= jam[1]:
                b = B(float(X[2]), plant.l)[:, jam[0] - 1]
                lam = float(b @ V) / float(b @ (inv_m * b))
                V = V - inv_m * b * min(max(lam, -jam[2] * DT / 5), jam[2] * DT / 5)
        u_prev = u
    return out


def feed(shadow: Shadow, samples):
    return [w for s in samples if (w := shadow.on_state(s)) is not None]


@pytest.mark.parametrize("m_true", [15.0, 60.0])
def test_the_estimate_converges_on_the_model_for_15_and_60_kg(m_true):
    sh = Shadow(ShadowParams())  # assumes 60 kg
    windows = feed(sh, robot(m_true))
    assert len(windows) == 59 and sh.counters["excited"] >= 40
    assert sh.rls.m == pytest.approx(m_true, abs=1.0) and sh.rls.m_std < 1.0 and sh.confident
    # Once the load is learnt the prediction through it leaves nothing unexplained.
    assert max(w.unexplained_max for w in windows) < 2.0
    first = next(i for i, w in enumerate(windows) if w.updates >= 4)
    assert abs(windows[first].m_est - m_true) < 10.0  # within ±10 kg after four excited windows (0.2 s)


def test_without_excitation_nothing_is_learnt_and_nothing_reported():
    still = robot(15.0, force=lambda t: np.zeros(3), V0=(0.3, 0.3, 0.0))  # coasting at constant speed: no force
    sh = Shadow(ShadowParams())
    windows = feed(sh, still)
    assert windows and not any(w.excited for w in windows) and sh.rls.updates == 0
    assert sh.rls.m == pytest.approx(60.0) and not sh.confident and sh.load_report(still[-1].stamp_ns) is None
    weak = robot(15.0, force=lambda t: np.full(3, 5.0) * math.sin(3 * t))  # below f_min_n (20 N)
    sh = Shadow(ShadowParams())
    feed(sh, weak)
    assert sh.rls.updates == 0 and sh.rls.m == pytest.approx(60.0)


def test_a_wrong_load_is_explained_away_a_jammed_wheel_is_not():
    wrong = feed(Shadow(ShadowParams()), robot(15.0, seconds=1.0))  # true 15 kg, the shadow predicts with 60
    assert max(abs(w.wheel_force).max() for w in wrong) > 30.0  # the residual through the assumed load shows it
    assert max(w.unexplained_max for w in wrong) < 2.0  # but some load explains it
    assert np.median([w.m_fit for w in wrong if w.excited]) == pytest.approx(15.0, abs=1.0)
    jammed = feed(Shadow(ShadowParams()), tracking(15.0, 2.0, jam=(2, 1.0, 20.0)))
    before = [w for w in jammed if w.stamp_ns < 1.0e9]
    after = [w for w in jammed if 1.02e9 < w.stamp_ns < 1.45e9]
    assert max(w.unexplained_max for w in before) < 2.0
    # From the first window after the jam on, most of the jam's 20 N is left unexplained, on wheel 2.
    assert min(w.unexplained_max for w in after) > 10.0 and {w.wheel for w in after} == {2}
    blocked = feed(Shadow(ShadowParams()), tracking(60.0, 1.5, jam=(3, 1.0, math.inf)))
    late = [w for w in blocked if 1.02e9 < w.stamp_ns < 1.4e9]
    assert min(w.unexplained_max for w in late) > 15.0


def test_load_reports_are_confident_rate_limited_and_have_hysteresis():
    p = ShadowParams()
    sh = Shadow(p)
    reports = []
    for s in robot(15.0, seconds=4.0):
        if sh.on_state(s) is not None and (r := sh.load_report(s.stamp_ns)) is not None:
            reports.append(r)
    assert len(reports) == 1  # 15 kg against 60: one report, then the estimate stays within threshold_kg of it
    r = reports[0]
    assert r.stamp_ns < 0.5e9 and abs(r.m - 15.0) < 10.0 and sh.m_model == r.m
    assert (r.m_min, r.m_max) == (max(0.0, r.m - p.band_kg), r.m + p.band_kg)
    # A load that moves on is reported again, but not before min_interval_s has passed since the last report.
    sh.set_load(60.0)
    assert sh.load_report(r.stamp_ns + 500_000_000) is None
    again = sh.load_report(r.stamp_ns + 1_000_000_000)
    assert again is not None and again.m == pytest.approx(sh.rls.m)
    # Nothing is reported for the load the stack already assumes.
    sh60 = Shadow(p)
    feed(sh60, robot(60.0))
    assert sh60.confident and sh60.load_report(3_000_000_000) is None


def test_e_stopped_windows_are_not_judged_nor_learnt_and_old_states_are_dropped():
    states = [Sample(s.stamp_ns, s.X, s.Xdot, s.u, estop=True) for s in robot(15.0, seconds=0.5)]
    sh = Shadow(ShadowParams())
    windows = feed(sh, states)
    assert windows and not any(w.valid or w.excited for w in windows) and sh.rls.updates == 0
    assert sh.on_state(states[3]) is None and sh.counters["out_of_order"] == 1


def test_the_twin_convention_lag_minus_one():
    """The twin reports the force of the step that ended at its stamp: lag_steps = -1 aligns it."""
    sh = Shadow(ShadowParams(lag_steps=-1))
    windows = feed(sh, robot(15.0, lag=-1))
    assert sh.rls.m == pytest.approx(15.0, abs=1.0) and max(w.unexplained_max for w in windows[1:]) < 2.0


def test_params_load_and_bad_ones_are_config_errors(tmp_path):
    f = tmp_path / "shadow.toml"
    f.write_text("window = 20\nlag_steps = 0\nload_range = [0.0, 80.0]\n")
    p = load_params(ShadowParams, f)
    assert p.window == 20 and p.lag_steps == 0 and p.load_range == (0.0, 80.0)
    for bad in ("window = 1", "forgetting = 1.5", "m_nom = 90.0", "lag_steps = 9", "f_min_n = -1.0"):
        f.write_text(bad + "\n")
        with pytest.raises(ConfigError):
            load_params(ShadowParams, f)


def test_stale_odometry_is_not_judged_but_a_robot_held_still_is():
    """Encoder estimates that stop coming (the bridge holds the last one) would look like an unexplained force."""
    states = robot(60.0, seconds=1.0)
    held = [s if not (100 <= i < 110) else Sample(s.stamp_ns, s.X, states[99].Xdot, s.u, w=np.ones(3))
            for i, s in enumerate(states)]
    held = [Sample(s.stamp_ns, s.X, s.Xdot, s.u, w=s.w if s.w is not None else s.Xdot.copy()) for s in held]
    sh = Shadow(ShadowParams())
    windows = feed(sh, held)
    assert sh.counters["held"] >= 1 and not all(w.valid for w in windows)
    assert max(w.unexplained_max for w in windows if w.valid) < 2.0
    still = [Sample(s.stamp_ns, np.zeros(3), np.zeros(3), np.array([0.0, 40.0, 0.0]), w=np.zeros(3))
             for s in states]  # pushed, and not moving: a blocked robot, judged
    windows = feed(Shadow(ShadowParams()), still)
    assert all(w.valid for w in windows) and min(w.unexplained_max for w in windows) > 10.0
