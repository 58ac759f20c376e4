"""One message stamped in the far future, from a compromised producer of its key, captures no service.

The run's access control lets only a key's producers put it, so each forgery comes from a second session
with its producer's own zenoh credentials (the reference source's for `plan/reference`, the twin's for
`state/plant`): a compromised host, which the router cannot tell apart.

Measured before the horizons existed: one `plan/reference` stamped 1e18 ns made the controller
ignore every genuine reference afterwards ("older") and park off the path; one `state/plant`
stamped 1e18 ns stopped the reference source for good. Here each is injected 3 s into a 10 s
eq. (28) run with the paper's safe gains, and the service it targeted rejects and counts it.

The forged state is rejected (and counted) by every service that follows the plant's clock, with
the one rule of `services.common.stamps`: the reference source, the controller (measured before:
it answered the state and, in sim lockstep, waited 2 s of wall time for a reference at its stamp,
so the monitor saw no plant state for 1 s and stopped the robot), the monitor (before: "run clock
restarted") and the run's supervisor (before: a summary sim_time_s of ~1e9 s).
"""

import math

import numpy as np
import pytest
import zenoh

from schemas import Keys, PlantState, Reference, encode
from services.common.registry import producers
from services.run.cli import run
from services.sim.batch import simulate
from services.sim.metrics import metrics_from

pytestmark = pytest.mark.integration

FORGED_NS = 10**18  # 31.7 years of sim time
INJECT_AT_NS = 3_000_000_000
DURATION_S = 10.0


def _run_with(run_args, name: str, forged: dict):
    """Run eq28 for DURATION_S with `forged` ({key: message}) put once at t = 3 s; (code, summary, watch)."""
    seen = {}

    def inject(stack, watch):
        seen["watch"] = watch
        assert watch.wait_state(INJECT_AT_NS, timeout=120), "the run did not reach t = 3 s"
        for rel, msg in forged.items():
            with zenoh.open(stack.client_config(producers(rel)[0])) as s:  # the producer's credentials
                s.put(Keys("r1")[rel], encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)

    args = run_args("--scenario", "eq28", "--gains", "paper-safe", name=name)
    args.duration = DURATION_S
    code, s = run(args, on_started=inject)
    return code, s, seen["watch"]


def test_a_forged_future_reference_is_rejected_and_tracking_is_that_of_a_clean_run(run_args):
    ref = Reference(stamp_ns=FORGED_NS, Xd=(5.0, 5.0, 0.0), Xd_dot=(0.0, 0.0, 0.0), Xd_ddot=(0.0, 0.0, 0.0),
                    next_ns=FORGED_NS + 50_000_000, source="forged")
    code, s, watch = _run_with(run_args, "forged-ref", {"plan/reference": ref})
    assert code == 0, s["failures"]
    assert s["rejected_by_service"]["controller"] == 1, s["rejected_by_service"]
    assert any("beyond the 0.25 s horizon" in e for e in s["events"]["controller"])
    assert not s["safety"]["estop_engaged"]

    # The supervisor keeps every reference it saw, the forged one too: judge against the genuine ones.
    assert FORGED_NS in watch.refs
    del watch.refs[FORGED_NS]
    met, _ = metrics_from(watch.states, watch.refs, s["a"])
    assert met["t_last_s"] == pytest.approx(DURATION_S)
    batch = simulate("eq28", t_end=DURATION_S)
    clean = batch.metrics
    print(f"rmse with a forged reference {met['rmse']}, clean {clean['rmse']}")
    # Bound: the clean run's RMSE to rounding (rel 1e-6, abs 1 mm / 1 mrad); the capture measured
    # before parked the robot 0.28 m off the path.
    for axis in ("x", "y", "theta"):
        assert met["rmse"][axis] == pytest.approx(clean["rmse"][axis], rel=1e-6, abs=1e-3)
    final, end = watch.states[max(watch.states)], batch.X[-1]
    assert math.hypot(final.X[0] - end[0], final.X[1] - end[1]) < 1e-3, "ends where the clean run ends"
    assert np.isfinite(met["max_abs_theta_dot"]) and met["max_abs_theta_dot"] < s["a"]


def test_a_forged_future_state_captures_no_service_and_the_run_is_a_clean_one(run_args):
    st = PlantState(stamp_ns=FORGED_NS, X=(5.0, 5.0, 0.0), Xdot=(0.0, 0.0, 0.0), source="twin")
    code, s, watch = _run_with(run_args, "forged-state", {"state/plant": st})
    assert code == 0, s["failures"]
    assert s["rejected_by_service"]["reference"] == 1, s["rejected_by_service"]
    assert any("ahead of the last accepted state" in e for e in s["events"]["reference"])
    genuine = sorted(t for t in watch.refs if t < FORGED_NS)
    assert genuine == [k * 50_000_000 for k in range(round(DURATION_S * 20) + 1)], \
        "the source published its whole grid after the forged state"
    assert FORGED_NS not in watch.refs
    # Nobody else is captured either: no e-stop, the summary is a clean run's.
    for svc in ("controller", "monitor"):
        assert s["rejected_by_service"].get(svc) == 1, s["rejected_by_service"]
    assert not any("restarted" in e for e in s["events"].get("monitor", [])), s["events"].get("monitor")
    assert not s["safety"]["estop_engaged"], s["safety"]
    assert FORGED_NS not in watch.states and watch.bad.get("state/plant") == 1
    assert s["sim_time_s"] == pytest.approx(DURATION_S)
    met, _ = metrics_from(watch.states, watch.refs, s["a"])
    clean = simulate("eq28", t_end=DURATION_S).metrics
    print(f"rmse with a forged state {met['rmse']}, clean {clean['rmse']}")
    for axis in ("x", "y", "theta"):  # bound: as in the test above
        assert met["rmse"][axis] == pytest.approx(clean["rmse"][axis], rel=1e-6, abs=1e-3)
    assert met["max_abs_theta_dot"] == pytest.approx(clean["max_abs_theta_dot"], rel=1e-6, abs=1e-3)
