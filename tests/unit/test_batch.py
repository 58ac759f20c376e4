"""Batch simulator: reproduces the |θ̇| figures of docs/mathematics.md; run metrics; gain table.

Figures (200 Hz control, 1 kHz RK4, 20 Hz reference, robot starting on the path, the
controller always assuming 60 kg), with the tolerances asserted below:
- eq. (28): safe max|θ̇| ≈ 0.09 rad/s (0.0895–0.0939 over true loads 75/60/50/0 kg),
  unconstrained ≈ 0.29 (0.287–0.312); all below a = π/6.
- eq. (13) first corner (0.649 rad step): unconstrained 0.848–0.922 (> a), safe
  0.265–0.278 (< a). At m = 0 the unconstrained peak is 0.922 at 200 Hz (0.914 in the
  continuous-time limit), slightly above docs/mathematics.md's "0.84–0.91".
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest

from services.common.limits import A_SAFE
from services.common.model import DEFAULT_F_MAX
from services.common.paths import PiecewisePath
from services.common.reference import RefSample
from services.sim.batch import simulate
from services.sim.figures import gain_table
from services.sim.metrics import RunMetrics

A = A_SAFE
LOADS = (60.0, 50.0, 0.0, 75.0)


@functools.cache
def run(path: str, gains: str, load: float, **kw):
    return simulate(path, gains, true_load_kg=load, **kw)


# (path, gains) -> (nominal-load value, abs tolerance at 60 kg, [lo, hi] for every load, above a?)
FIGURES = {
    ("eq28", "paper-safe"): (0.09, 0.005, (0.085, 0.095), False),
    ("eq28", "paper-unconstrained"): (0.29, 0.005, (0.28, 0.32), False),
    ("eq13-step", "paper-unconstrained"): (0.86, 0.01, (0.84, 0.925), True),
    ("eq13-step", "paper-safe"): (0.267, 0.005, (0.26, 0.28), False),
}


@pytest.mark.parametrize("path, gains", list(FIGURES))
@pytest.mark.parametrize("load", LOADS)
def test_max_theta_dot_reproduces_the_figures(path, gains, load):
    nominal, tol, (lo, hi), exceeds = FIGURES[(path, gains)]
    m = run(path, gains, load).metrics
    w = m["max_abs_theta_dot"]
    if load == 60.0:
        assert w == pytest.approx(nominal, abs=tol)
    assert lo <= w <= hi
    assert (w > A) is exceeds
    assert (m["theta_dot_violations"] > 0) is exceeds


@pytest.mark.parametrize("path, gains", list(FIGURES))
@pytest.mark.parametrize("load", LOADS)
def test_default_force_limit_is_not_reached(path, gains, load):
    m = run(path, gains, load).metrics
    assert m["saturated_steps"] == 0
    assert m["max_abs_wheel_force"] < 0.85 * DEFAULT_F_MAX


def test_low_force_limit_is_reported():
    r = simulate("eq13-step", "paper-unconstrained", f_max=50.0)
    assert r.metrics["saturated_steps"] > 0 and r.saturated.any()
    assert np.max(np.abs(r.u)) <= 50.0
    first = int(np.argmax(r.saturated))
    assert r.t[first] == pytest.approx(10.0, abs=1e-9)  # the heading step


def test_exact_model_tracks_and_settles():
    r = run("eq28", "paper-safe", 60.0)
    m = r.metrics
    assert m["rmse"]["x"] < 2e-3 and m["rmse"]["y"] < 2e-3 and m["rmse"]["theta"] < 0.05
    assert m["final_error_m"] < 1e-3
    assert m["samples"] == len(r.t) == 65 * 200 + 1
    assert set(r.modes) == {"track"}
    np.testing.assert_allclose(r.Xd[0], r.X[0], atol=0)
    json.dumps(m)


def test_theta_dot_does_not_depend_on_starting_on_the_path():
    # The θ axis is decoupled (B inverted exactly), so starting at rest changes x, y only.
    on = simulate("eq28", "paper-unconstrained", t_end=30.0)  # covers the first corner (24 s)
    rest = simulate("eq28", "paper-unconstrained", t_end=30.0, X0=on.X[0], Xdot0=np.zeros(3))
    np.testing.assert_allclose(rest.Xdot[:, 2], on.Xdot[:, 2], rtol=0, atol=1e-12)
    first_s = slice(0, 200)
    e_on = np.abs(on.X[first_s, :2] - on.Xd[first_s, :2]).max()
    e_rest = np.abs(rest.X[first_s, :2] - rest.Xd[first_s, :2]).max()
    assert e_on < 1e-9 and e_rest > 0.01  # at rest the robot lags the moving reference


def test_deterministic_and_rate_checks():
    a = simulate("eq13-step", "paper-safe", t_end=11.0)
    b = simulate("eq13-step", "paper-safe", t_end=11.0)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.u, b.u)
    with pytest.raises(ValueError):
        simulate("eq28", "paper-safe", control_hz=300, physics_hz=1000)
    with pytest.raises(ValueError):
        simulate("eq28", "no-such-gains")
    with pytest.raises(ValueError):
        simulate("no-such-path")


def test_converges_to_continuous_time_with_rate():
    short = PiecewisePath(start=(0.0, 0.0), headings=(math.pi / 4, 0.136), durations=(1.0, 1.0), v=0.5)
    w = [simulate(short, "paper-unconstrained", true_load_kg=0.0, control_hz=hz, physics_hz=max(1000, hz))
         .metrics["max_abs_theta_dot"] for hz in (200, 1000)]
    assert w[0] == pytest.approx(run("eq13-step", "paper-unconstrained", 0.0).metrics["max_abs_theta_dot"], abs=1e-12)
    assert w[1] < w[0]
    assert w[1] == pytest.approx(0.9136, abs=2e-3)  # analytic peak of the b = 1.896 θ error loop


# -- metrics ---------------------------------------------------------------------------

def test_run_metrics_counts_and_rmse():
    m = RunMetrics(a=0.5)
    m.add(0.0, [0, 0, math.pi - 0.1], [0, 0, 0.2], [0, 0, -math.pi + 0.1], u=[1.0, -3.0, 2.0])
    m.add(0.1, [0.3, -0.4, 0], [0, 0, -0.6], [0, 0, 0], saturated=True, cmd_stale=True)
    m.add(0.2, [0, 0, 0], [0, 0, 0.7], None, cmd_stale=True)
    r = m.result()
    assert r["max_abs_theta_dot"] == 0.7 and r["t_max_abs_theta_dot_s"] == 0.2
    assert r["theta_dot_violations"] == 2
    assert r["rmse"]["x"] == pytest.approx(math.sqrt(0.09 / 2), rel=1e-12)
    assert r["rmse"]["y"] == pytest.approx(math.sqrt(0.16 / 2), rel=1e-12)
    assert r["rmse"]["theta"] == pytest.approx(math.sqrt(0.04 / 2), rel=1e-9)  # wrapped: 0.2, not 2π − 0.2
    assert r["final_error_m"] == pytest.approx(0.5, rel=1e-12)
    assert r["saturated_steps"] == 1 and r["stale_steps"] == 2 and r["first_stale_t_s"] == 0.1
    assert r["max_abs_wheel_force"] == 3.0 and r["t_max_abs_wheel_force_s"] == 0.0
    assert json.loads(json.dumps(r)) == r


def test_run_metrics_from_reference_samples():
    m = RunMetrics()
    assert m.result()["rmse"]["x"] is None
    m.add_state(0.0, [0, 0, 0], [0, 0, 0])  # no reference yet: no error sample
    m.add_reference(RefSample(0, (0, 0, 0), (1.0, 0, 0), (0, 0, 0), 50_000_000, "track"))
    m.add_state(0.02, [0.02, 0.0, 0.0], [1.0, 0, 0])
    r = m.result()
    assert r["error_samples"] == 1 and r["rmse"]["x"] == pytest.approx(0.0, abs=1e-15)
    with pytest.raises(ValueError):
        RunMetrics(a=0.0)


def test_gain_table_rows():
    rows = gain_table(paths=("eq13-step",), loads=(60,), presets=("paper-safe",), t_end=12.0)
    assert len(rows) == 1
    row = rows[0]
    assert set(row) >= {"path", "gains", "true_load_kg", "max_abs_theta_dot", "rmse_x", "rmse_y", "rmse_theta",
                        "max_wheel_force"}
    assert row["max_abs_theta_dot"] == pytest.approx(0.267, abs=0.005)
