"""Forged `control/gains` from a compromised gain manager are refused and reported.

The run's access control lets only the gain manager's principal put `control/gains` (from any other
principal the router drops them: tests/integration/test_acl.py), so the forger here is a second session
with the gain manager's own zenoh credentials: what the controller's certificate check must stop.

Measured before the controller re-checked certificates (eq. 28, LMI gains, sim clock): Kp = −1e6,
Kd = −1e-3 claiming a bound of 0.1 rad/s was adopted and drove |θ̇| to 43.8 rad/s; Kp = Kd = −1e-9
was adopted and the robot ran uncontrolled, 1.66 m off the path, with no alarm. Here each is put
3 s into a 10 s eq. (28) run with the gain manager's gains: the controller refuses it (counted in
its diagnostics as gains_refused), the monitor reports it in safety/status, and the run tracks as
the in-process simulation with the genuine gains does.
"""

import math

import msgspec
import pytest
import zenoh

from schemas import Gains, Keys, encode
from services.common.gains import Gains as GainSet
from services.common.limits import A_SAFE
from services.run.cli import run
from services.sim.batch import simulate
from services.sim.metrics import metrics_from

pytestmark = pytest.mark.integration

INJECT_AT_NS = 3_000_000_000
DURATION_S = 10.0

FORGED = {
    "huge": Gains(stamp_ns=INJECT_AT_NS, kp=(-1e6,) * 3, kd=(-1e-3,) * 3, a=A_SAFE, certified_bound=0.1,
                  a_plan=0.0, alpha_plan=0.0, status="certified", source="lmi:forged"),
    "feeble": Gains(stamp_ns=INJECT_AT_NS, kp=(-1e-9,) * 3, kd=(-1e-9,) * 3, a=A_SAFE, certified_bound=0.1,
                    status="certified", source="lmi:forged"),
}


@pytest.mark.parametrize("name", sorted(FORGED))
def test_forged_gains_are_refused_reported_and_change_nothing(run_args, name):
    forged = FORGED[name]
    seen = {}

    def inject(stack, watch):
        seen["watch"] = watch
        assert watch.wait_state(INJECT_AT_NS, timeout=120), "the run did not reach t = 3 s"
        with zenoh.open(stack.client_config("gains")) as s:  # the gain manager's credentials, another session
            s.put(Keys("r1")["control/gains"], encode(forged), congestion_control=zenoh.CongestionControl.BLOCK)
            # The genuine certificate stapled to the forged gains, a second try.
            genuine = next(g for _, g in watch.gains if g.certificate is not None)
            stapled = msgspec.structs.replace(genuine, kp=forged.kp, kd=forged.kd, stamp_ns=INJECT_AT_NS + 1)
            s.put(Keys("r1")["control/gains"], encode(stapled), congestion_control=zenoh.CongestionControl.BLOCK)

    args = run_args("--scenario", "eq28", "--gains", "lmi", "--no-record", name=f"forged-gains-{name}")
    args.duration = DURATION_S
    code, s = run(args, on_started=inject)
    watch = seen["watch"]
    assert code == 0, s["failures"]

    # Refused by the controller, counted and logged with the reason; its gains stayed the gain manager's.
    ctl = watch.diags["controller"]
    assert ctl.extra["gains_refused"] == 2, ctl.extra
    assert s["rejected_by_service"]["controller"] == 2, s["rejected_by_service"]
    events = s["events"]["controller"]
    assert any("uncertified gains from 'lmi:forged'" in e and "no certificate" in e for e in events), events
    assert any("published gains differ" in e for e in events), events
    assert not any(e.startswith("gains from lmi:forged") for e in events), events
    genuine = next(g for _, g in watch.gains if g.source == "lmi:0-75kg")
    assert (ctl.extra["gain_kp_theta"], ctl.extra["gain_kd_theta"]) == (genuine.kp[2], genuine.kd[2])

    # Reported by the monitor (an uncertified offer: degraded, not a stop, since the controller refused it).
    mon = watch.diags["monitor"]
    assert mon.extra["gains_uncertified"] == 2 and mon.extra["gains_checked"] >= 3, mon.extra
    assert "control/gains:uncertified" in watch.safety.degraded, watch.safety
    assert any("uncertified gains on control/gains from lmi:forged" in e for e in s["events"]["monitor"])
    assert not s["safety"]["estop_engaged"], s["safety"]

    # The run tracks as the clean LMI run does: the in-process simulation with the genuine gains, to
    # rounding (rel 1e-6, abs 1 mm / 1 mrad; the forgeries measured before ended 1.66 m off the path or
    # at 43.8 rad/s).
    met, _ = metrics_from(watch.states, watch.refs, s["a"])
    assert met["t_last_s"] == pytest.approx(DURATION_S)
    batch = simulate("eq28", gains=GainSet(genuine.kp, genuine.kd, genuine.source), t_end=DURATION_S)
    clean = batch.metrics
    for axis in ("x", "y", "theta"):
        assert met["rmse"][axis] == pytest.approx(clean["rmse"][axis], rel=1e-6, abs=1e-3)
    assert met["max_abs_theta_dot"] == pytest.approx(clean["max_abs_theta_dot"], rel=1e-6, abs=1e-4)
    final, end = watch.states[max(watch.states)], batch.X[-1]
    assert math.hypot(final.X[0] - end[0], final.X[1] - end[1]) < 1e-3, "ends where the clean run ends"
    assert s["theta_dot_violations"] == 0 and met["max_abs_theta_dot"] < A_SAFE
