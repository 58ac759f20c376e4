"""The twin's pure core: its gate (watchdog, e-stop, saturation, hold) and the integration over a control period."""

import math

import numpy as np
import pytest

from services.runtime.config import ConfigError, from_mapping
from twin.plant import PlantCore, TwinParams


def core(**kw) -> PlantCore:
    """A twin whose gate gives zero force for 0.5 s before it holds, so each rule is seen on its own."""
    return PlantCore(TwinParams(**({"hold_after_s": 0.5} | kw)), np.zeros(3), np.array([0.5, 0.0, 0.0]))


def test_fresh_command_is_applied_and_time_advances():
    c = core()
    c.command(0, [10.0, -5.0, 2.0])
    rep = c.step()
    np.testing.assert_allclose(rep.u_applied, [10.0, -5.0, 2.0])
    assert not rep.cmd_stale and not rep.saturated
    assert c.t_ns == 5_000_000


def test_no_command_is_stale_and_zero_force_keeps_momentum():
    c = core(hold_after_s=math.inf)  # never hold: the frictionless plant coasts
    for _ in range(200):
        rep = c.step()
        assert rep.cmd_stale and not rep.u_applied.any()
    np.testing.assert_allclose(c.Xdot, [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.X, [0.5, 0.0, 0.0], atol=1e-9)  # 1 s at 0.5 m/s
    assert c.stale_steps == 200 and c.first_stale_ns == 0


def test_zero_force_then_hold_brakes_every_axis_without_ever_raising_theta_dot():
    from services.common.model import wheel_speeds

    c = PlantCore(TwinParams(hold_after_s=0.5), np.zeros(3), np.array([0.5, -0.3, 0.4]))
    reps, speeds = [], []
    for _ in range(int(6.0 * 200)):
        w = wheel_speeds(float(c.X[2]), c.Xdot, 0.45)
        reps.append((c.step(), w))
        speeds.append(c.Xdot.copy())
    zero = [r for r, _ in reps[:100]]
    assert all(r.cmd_stale and not r.holding and not r.u_applied.any() for r in zero), "0.5 s of zero force first"
    held = reps[100:]
    assert all(r.holding for r, _ in held) and c.hold_steps == len(held)
    assert all(np.all(r.u_applied * w <= 1e-12) for r, w in held), "every wheel only brakes"
    thd = np.abs(np.array(speeds)[:, 2])
    assert np.all(np.diff(thd) <= 1e-12), "|θ̇| never grows"
    assert np.linalg.norm(c.Xdot[:2]) < 1e-3 and abs(c.Xdot[2]) < 1e-6, "held at rest"
    # A fresh command ends the hold at once.
    c.command(c.t_ns, [1.0, 2.0, 3.0])
    rep = c.step()
    assert not rep.holding and np.allclose(rep.u_applied, [1.0, 2.0, 3.0])


def test_watchdog_zeroes_force_once_the_command_is_older_than_the_deadline():
    c = core(cmd_timeout_s=0.05)
    c.command(0, [20.0, 20.0, 20.0])
    applied = [c.step() for _ in range(20)]
    fresh = [not r.cmd_stale for r in applied]
    # ticks at 0, 5, ..., 50 ms obey (age <= 50 ms); from 55 ms the force is zero
    assert fresh == [True] * 11 + [False] * 9
    assert all(not r.u_applied.any() for r in applied[11:])
    assert c.first_stale_ns == 55_000_000


def test_saturation_is_per_wheel_and_reported():
    c = core(f_max=100.0)
    c.command(0, [250.0, -30.0, -400.0])
    rep = c.step()
    assert rep.saturated
    np.testing.assert_allclose(rep.u_applied, [100.0, -30.0, -100.0])
    assert c.saturated_steps == 1


def test_estop_obeys_only_stop_commands_for_a_bounded_time_then_zero():
    c = core(estop_stop_s=0.02)
    c.set_estop(True, "user")
    c.command(0, [5.0, 5.0, 5.0], mode="track")
    assert not c.step().u_applied.any(), "a tracking command is not obeyed under e-stop"
    for _ in range(4):
        c.command(c.t_ns, [5.0, 5.0, 5.0], mode="stop_estop")
        assert c.step().u_applied.any(), "the controlled stop is obeyed at first"
    c.command(c.t_ns, [5.0, 5.0, 5.0], mode="stop_estop")
    rep = c.step()
    assert rep.estop and not rep.u_applied.any(), "after estop_stop_s: zero force whatever arrives"
    c.set_estop(True, "user")  # latched: engaging again does not restart the grace period
    c.command(c.t_ns, [5.0, 5.0, 5.0], mode="stop_estop")
    assert not c.step().u_applied.any()
    assert not c.set_estop(False, "user"), "a reset that is not authenticated is refused"
    c.set_estop(False, "user", authentic=True)
    c.command(c.t_ns, [5.0, 5.0, 5.0])
    assert c.step().u_applied.any()


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"load_kg": -5.0}, "load_kg"),
        ({"physics_hz": 500.0}, "at least 1000"),
        ({"physics_hz": 1100.0}, "whole multiple"),
        ({"f_max": 0.0}, "f_max"),
        ({"cmd_timeout": 0.1}, "unknown parameter cmd_timeout"),
        ({"control_hz": "fast"}, "must be a number"),
    ],
)
def test_bad_twin_params_are_config_errors(data, needle):
    with pytest.raises(ConfigError, match=needle):
        from_mapping(TwinParams, data)


@pytest.mark.parametrize("load_kg", [0.0, 60.0, 75.0])
def test_the_default_hold_stops_from_half_a_metre_per_second_within_the_budget(load_kg):
    """Defaults (hold at once, brake_c 120 N·s/m): from 0.5 m/s and θ̇ = a the plant comes to rest
    within 0.30 m including 50 ms at the last command, and |θ̇| never grows on the way."""
    from services.common.limits import A_SAFE

    c = PlantCore(TwinParams(load_kg=load_kg), np.zeros(3), np.array([0.5 / math.sqrt(2), 0.5 / math.sqrt(2), A_SAFE]))
    c.command(0, [0.0, 0.0, 0.0])
    path, thd = 0.0, [abs(c.Xdot[2])]
    while math.hypot(c.Xdot[0], c.Xdot[1]) >= 0.01 or abs(c.Xdot[2]) >= 0.01:
        x0 = c.X[:2].copy()
        c.step()
        path += float(np.linalg.norm(c.X[:2] - x0))
        thd.append(abs(c.Xdot[2]))
        assert c.t_ns < 5_000_000_000
    assert path <= 0.30, path
    assert np.all(np.diff(thd) <= 1e-12), "|θ̇| never grows"


def test_forged_full_force_cannot_drive_the_wheels_past_their_no_load_speed():
    """+f_max on every wheel for 20 s (a forged or buggy command): before the motor limit the twin reached
    |θ̇| ≈ 18,800 rad/s; with it, every rim speed stays at rim_speed_max and the limit is reported."""
    p = TwinParams()
    c = PlantCore(p, np.zeros(3), np.zeros(3))
    reps = []
    for _ in range(20 * 200):
        c.command(c.t_ns, [p.f_max, p.f_max, p.f_max])
        reps.append(c.step())
    w = np.abs(c.rim_speeds())
    assert np.all(w <= p.rim_speed_max * 1.001) and np.all(w >= p.rim_speed_max * 0.99), w
    assert c.max_rim_speed <= p.rim_speed_max * 1.001
    assert abs(c.Xdot[2]) <= p.rim_speed_max / 0.45 * 1.001
    assert c.motor_limited_steps > 0 and c.saturated_steps >= c.motor_limited_steps
    assert reps[-1].saturated and np.all(np.abs(reps[-1].u_applied) < p.f_max)


def test_the_motor_limit_leaves_the_constant_force_region_alone_and_always_allows_braking():
    from twin.plant import motor_limit

    u = np.array([750.0, -750.0, 300.0])
    out, limited = motor_limit(u, np.array([1.99, -1.99, 0.0]), 750.0, 2.0, 3.0)
    assert out is u and not limited
    # at 2.5 m/s (half-way from base to no-load speed): half the force to drive, full force to brake
    # f_stall = 3 f_max: at 2.5 m/s half the force to drive, the full force to brake; past 3 m/s a brake at u = 0
    out, limited = motor_limit(np.array([750.0, -750.0, 0.0]), np.array([2.5, 2.5, 3.5]), 750.0, 2.0, 3.0)
    np.testing.assert_allclose(out, [375.0, -750.0, -375.0], rtol=1e-12)
    assert limited


@pytest.mark.parametrize("kw", [{"rim_speed_base": 3.0}, {"rim_speed_base": 0.0}, {"rim_speed_max": math.nan},
                                {"rim_speed_base": math.inf, "rim_speed_max": math.inf}])
def test_bad_rim_speeds_are_refused(kw):
    with pytest.raises(ValueError, match="rim_speed"):
        TwinParams(**kw).validate()
