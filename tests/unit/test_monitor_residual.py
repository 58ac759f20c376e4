"""The safety monitor's residual rule (services/monitor/core.py ResidualRule): the shadow twin's wheel force that no
load explains, beyond its bound in every valid window for hold_s, is a stop naming the residual and the wheel."""

from __future__ import annotations

import pytest

from schemas import ShadowResidual, codec
from services.monitor.core import Action, MonitorParams, Residual, Sample, evaluate, initial_state, step
from services.runtime.config import load_params
from services.runtime.errors import ConfigError

MS = 1_000_000


def residual(t_ms: float, force: float, valid: bool = True, wheel: int = 2) -> Sample:
    msg = ShadowResidual(stamp_ns=round(t_ms * MS), window_s=0.05, accel=(0.0, 0.0, 0.0),
                         wheel_force=(0.0, force, 0.0), unexplained=(0.0, force, 0.0), unexplained_max=abs(force),
                         wheel=wheel, m_model=60.0, m_fit=60.0, m_est=60.0, m_std=1.0, valid=valid)
    return Sample("shadow/residual", codec.validate(msg), 100.0 + t_ms / 1e3)


def run(samples, **kw):
    p = MonitorParams(critical=(), **kw).validate()
    st, estops = initial_state(p), []
    for s in samples:
        st, out = step(st, s, p)
        if out.estop is not None:
            estops.append(out.estop)
    return st, p, estops


def test_a_residual_held_beyond_the_bound_stops_naming_it():
    st, p, estops = run([residual(t, 1.0) for t in (50, 100)] + [residual(t, 19.5) for t in (150, 200, 250)])
    assert len(estops) == 1 and estops[0].engaged
    reason = estops[0].reason
    assert reason.startswith("residual: wheel 2 unexplained force 19.5 N > bound 10 N for 0.100 s") and \
        "shadow/residual" in reason
    assert st.residual_peak == pytest.approx(19.5)
    assert not run([residual(t, 1.0) for t in (50, 100)] + [residual(t, 19.5) for t in (150, 200)])[2]  # 0.05 s held


def test_one_window_beyond_is_degraded_and_invalid_windows_change_nothing():
    st, p, estops = run([residual(50, 30.0), residual(100, 30.0, valid=False), residual(150, 2.0),
                         residual(200, 30.0)])
    assert not estops
    f = evaluate(st, p)
    assert [x.action for x in f if x.rule == "residual"] == [Action.DEGRADED] and "shadow/residual" in \
        [x.tag for x in f]
    st, p, estops = run([residual(t, 30.0) for t in (50, 100, 150)], residual=Residual(wheel_force_n=0.0))
    assert not estops and not [x for x in evaluate(st, p) if x.rule == "residual"]  # 0 switches it off


def test_residual_params_load_from_the_monitor_file(tmp_path):
    from services.runtime.config import DEPLOY_DIR

    p = load_params(MonitorParams, DEPLOY_DIR / "params" / "monitor.toml")
    assert p.residual == Residual() and p.residual.wheel_force_n == 10.0 and p.residual.hold_s == 0.1
    f = tmp_path / "m.toml"
    f.write_text("[residual]\nwheel_force_n = -1.0\n")
    with pytest.raises(ConfigError, match="residual.wheel_force_n"):
        load_params(MonitorParams, f)
