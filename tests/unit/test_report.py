"""`cushion report` on small synthetic recordings: every figure, index.md, and the right numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from schemas import EStop, Gains, PlantState, Reference, ServiceStatus, WheelForces, codec
from services.common.limits import A_SAFE
from services.recorder.mcap_writer import RUN_METADATA, McapRecorder
from services.recorder.report import FIGURES, main, report
from services.runtime.errors import ConfigError

A = A_SAFE
OFFSET = (0.01, -0.02, 0.05)  # X − X_d on every state, so the RMSE is exactly |OFFSET| per axis
N = 801  # 4 s at 200 Hz
T0 = 1_700_000_000_000_000_000


def theta_dot(t: float) -> float:
    return 0.7 * math.sin(2 * math.pi * t / 4.0)


def write(path, scenario: str = "", n: int = N) -> None:
    """States at 200 Hz exactly OFFSET off a 20 Hz straight-line reference; known θ̇ and forces."""
    with McapRecorder(path, metadata={RUN_METADATA: {"scenario": scenario, "robot": "r1", "gains": "test"}}) as rec:
        def put(rel, msg, i):
            rec.add(f"cushion/r1/{rel}", codec.encode(msg), T0 + i * 5_000_000 + 1000, msg.stamp_ns, msg.seq)

        put("control/gains", Gains(stamp_ns=0, kp=(-20.0, -25.0, -4.5), kd=(-5.0, -5.0, -10.0), a=A), 0)
        for i in range(n):
            t_ns = i * 5_000_000
            t = t_ns / 1e9
            Xd = (0.5 * t, 0.2 * t, 0.3)
            if i % 10 == 0:
                put("plan/reference", Reference(stamp_ns=t_ns, seq=i, Xd=Xd, Xd_dot=(0.5, 0.2, 0.0),
                                                Xd_ddot=(0.0, 0.0, 0.0)), i)
            X = tuple(a + b for a, b in zip(Xd, OFFSET, strict=True))
            f = (10.0 * math.sin(t), -5.0, 3.0)
            put("state/plant", PlantState(stamp_ns=t_ns, seq=i, X=X, Xdot=(0.5, 0.2, theta_dot(t)), u_applied=f), i)
            put("cmd/wheels", WheelForces(stamp_ns=t_ns, seq=i, f1=f[0], f2=f[1], f3=f[2]), i)
            if i == 600:
                put("safety/estop", EStop(stamp_ns=t_ns, engaged=True, reason="test", source="monitor"), i)
                rec.add("cushion/r1/cmd/wheels", b"garbage", T0 + i * 5_000_000)  # undecodable, counted
                rec.add("cushion/r1/misc/untyped", b"?", T0 + i * 5_000_000)
        put("diag/twin", ServiceStatus(stamp_ns=0, service="twin"), n)


def test_figures_index_and_numbers(tmp_path):
    path = tmp_path / "run.mcap"
    write(path)
    out = tmp_path / "rep"
    s = report(path, out)
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    # independent oracle: straight from the synthetic profile
    t = np.arange(N) * 5e-3
    w = 0.7 * np.sin(2 * np.pi * t / 4.0)
    assert s["states"] == N and s["duration_s"] == pytest.approx(4.0)
    assert s["a"] == pytest.approx(A) and s["a_source"] == "control/gains"
    assert s["max_abs_theta_dot"] == pytest.approx(np.max(np.abs(w)), abs=1e-12)
    assert s["t_max_abs_theta_dot_s"] == pytest.approx(1.0)
    assert s["theta_dot_violations"] == int(np.sum(np.abs(w) > A)) > 0
    assert s["first_violation_t_s"] == pytest.approx(t[np.argmax(np.abs(w) > A)])
    for axis, off in zip(("x", "y", "theta"), OFFSET, strict=True):
        assert s["rmse"][axis] == pytest.approx(abs(off), rel=1e-9)
    assert s["final_tracking_error_m"] == pytest.approx(math.hypot(OFFSET[0], OFFSET[1]), rel=1e-9)
    assert s["max_abs_wheel_force"] == pytest.approx(10.0 * max(abs(math.sin(x)) for x in t), rel=1e-9)
    assert s["estops_engaged"] == 1 and s["estop_events"][0]["t_s"] == pytest.approx(3.0)
    assert s["messages"] == {"control/gains": 1, "plan/reference": 81, "state/plant": N, "cmd/wheels": N + 1,
                             "safety/estop": 1, "misc/untyped": 1, "diag/twin": 1}
    assert s["undecodable"] == {"cmd/wheels": 1}
    assert s["file_finished"] and s["clock"] == "sim" and s["gains"]["kp"] == [-20.0, -25.0, -4.5]
    md = (out / "index.md").read_text()
    for name in FIGURES:
        assert f"]({name})" in md
    assert f"| max \\|θ̇\\| | {s['max_abs_theta_dot']:.4f} rad/s" in md
    assert f"{s['theta_dot_violations']} samples (first at t = {s['first_violation_t_s']:.3f} s)" in md
    assert "| RMSE x, y, θ | 0.0100 m, 0.0200 m, 0.0500 rad |" in md
    assert "| `cmd/wheels` | 802 | 1 |" in md
    assert json.loads((out / "report.json").read_text())["theta_dot_violations"] == s["theta_dot_violations"]


def test_world_scenario_and_path_scenario(tmp_path):
    write(tmp_path / "w.mcap", scenario="paper-sim", n=200)
    s = report(tmp_path / "w.mcap", tmp_path / "w")
    assert "navigation" in s and s["navigation"]["path_length_m"] > 0
    assert "navigation" in (tmp_path / "w" / "index.md").read_text()
    write(tmp_path / "p.mcap", scenario="eq28", n=200)
    s = report(tmp_path / "p.mcap", tmp_path / "p")
    from services.common.paths import eq28

    end = eq28().sample(eq28().duration)[0]
    last = (0.5 * 199 * 5e-3 + OFFSET[0], 0.2 * 199 * 5e-3 + OFFSET[1])
    assert s["final_error_m"] == pytest.approx(math.hypot(last[0] - end[0], last[1] - end[1]))


def test_cut_off_file_still_reports(tmp_path):
    path = tmp_path / "run.mcap"
    write(path)
    data = path.read_bytes()
    cut = tmp_path / "cut" / "run.mcap"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) // 2])
    assert main([str(cut.parent)]) == 0  # a run directory: its run.mcap, report into RUN_DIR/report
    md = (cut.parent / "report" / "index.md").read_text()
    assert "not finished" in md
    s = json.loads((cut.parent / "report" / "report.json").read_text())
    assert 0 < s["states"] < N and not s["file_finished"]


def test_bad_inputs_are_one_line_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such run directory or MCAP file"):
        main([str(tmp_path / "nope")])
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ConfigError, match="is not an MCAP file"):
        main([str(tmp_path / "x.mcap")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no run.mcap"):
        main([str(tmp_path / "empty")])
    with pytest.raises(ConfigError, match="unrecognized arguments"):
        main([str(tmp_path), "--bogus"])
