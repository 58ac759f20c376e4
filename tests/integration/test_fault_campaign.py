"""The fault campaign in the suite: a seeded selection of (service, signal, scenario) cases on the distributed stack.

Each case SIGKILLs or SIGSTOPs one service of a short eq28 or paper-sim run at a seeded random moment
(`tests/fault_campaign.py`) and asserts its row of the expected outcomes (`EXPECT`): no other service died, the
e-stop or the plant's own stop within its deadline, |θ̇| ≤ a during the stop, the reason names the service that
was hit (or its key), and the exit code and the summary tell the truth. The selection always includes the
controller, the monitor, the twin and the router; the whole matrix (every service, both signals, eq28, paper-sim
and a camera run) is `python -m tests.bench faults`. Bounded for a 2-core machine: each case is a few seconds of
wall time.
"""

from __future__ import annotations

import pytest

from tests.fault_campaign import ALWAYS, EXPECT, SERVICES, SIGNALS, Case, judge, matrix, run_case, selection

pytestmark = pytest.mark.integration

CASES = selection()


def test_the_expected_outcomes_cover_every_case_and_the_selection_is_seeded():
    assert {(c.service, c.sig) for c in matrix()} <= set(EXPECT)
    assert set(EXPECT) == {(svc, sig) for svc in SERVICES for sig in SIGNALS}
    assert {c.service for c in CASES} >= set(ALWAYS) and len(set(CASES)) == len(CASES)
    assert selection() == CASES, "the same seed, the same cases"
    assert [c.moment_s() for c in CASES] == [c.moment_s() for c in selection()]
    assert Case("controller", "KILL", "eq28").moment_s(1) != Case("controller", "KILL", "eq28").moment_s(2)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_fault_case(case, tmp_path):
    o = run_case(case, tmp_path / case.name)
    bad = judge(o)
    print(f"\n  {case.name}: t={o.t_fault_s} s, e-stop {o.estop_wall_s} s wall, rest {o.rest_s} s / {o.stop_m} m, "
          f"|θ̇| {o.max_theta_dot_stop}, exit {o.code}: {o.reason()[:300]}")
    assert not bad, bad


# -- the forged messages of the issue, replayed: the one the other integration tests did not cover ---------------
#
# forged +750 N commands                      test_forged_commands.py (the latch acts within two ticks, every time)
# operator e-stop + forged "monitor" resets   test_estop_auth.py::test_forged_resets_are_refused_...
# operator e-stop + "user" reset without key  test_estop_auth.py::test_forged_resets_are_refused_... (forged "user"
#                                             resets and `cushion estop --reset` without --auth-key)
# gains Kp −1e6 / Kd −1e-3                    test_forged_gains.py[huge]
# gains Kp = Kd = −1e-9                       test_forged_gains.py[feeble], test_monitor_lies.py (tracking rule)
# plan/reference stamped 1e18                 test_forged_stamps.py::test_a_forged_future_reference_...
# state/plant stamped 1e18                    test_forged_stamps.py::test_a_forged_future_state_...
# forged diag/controller "done" + SIGKILL     test_estop_auth.py::test_a_forged_done_...
# a stranger's alive/controller + SIGKILL     test_monitor_lies.py::test_a_strangers_token_...
# forged "monitor" reset of the monitor's own e-stop: below.

def test_a_forged_monitor_reset_does_not_release_the_monitors_own_estop(run_args):
    """The monitor latches on eq13-step's heading step with the paper's unconstrained gains (|θ̇| > a near 10 s);
    a stranger then resets "as the monitor": unsigned, and signed with a key of its own. The plant stays
    e-stopped, the twin and the controller refuse and count every one, and the monitor still reports the stop."""
    import msgspec

    from schemas import EStop, ServiceStatus
    from services.common import auth
    from services.run.cli import EXIT_ESTOP
    from tests.integration.test_estop_auth import S, Stranger, plant_estop_from, run_stack
    from tests.integration.test_monitor import ordered

    out = {}

    def attack(stack, watch, probe):
        trip = probe.wait_estop(lambda m: m.source == "monitor" and m.engaged, timeout=120)
        assert trip is not None, "the monitor did not latch on the heading step"
        t_on = plant_estop_from(watch, trip[1].stamp_ns)
        assert t_on is not None, "the plant never showed the monitor's e-stop"
        stranger = Stranger(stack)  # the operator's credentials, not the key
        wrong_key = b"\x5a" * 32
        try:
            stranger.forge_reset(watch.last_state_ns, "monitor")
            for k in range(3):
                forged = EStop(stamp_ns=watch.last_state_ns + k, engaged=False, source="monitor", reason="forged",
                               seq=k + 1)
                forged = msgspec.structs.replace(forged, auth=auth.sign(wrong_key, auth.estop_fields("r1", forged)))
                stranger.node.session.put(stranger.node.keys["safety/estop"], _raw(forged))
            t_forged = watch.last_state_ns
        finally:
            stranger.close()
        assert watch.wait_state(t_forged + S // 2, timeout=30)
        out["held"] = (t_on, watch.last_state_ns)
        out["diags"] = {s: probe.node.get(f"diag/{s}", ServiceStatus, timeout=2.0)[0]
                        for s in ("twin", "controller", "monitor")}
        out["status"] = probe.statuses[-1][1]

    code, s, watch, probe = run_stack(run_args, "forged-monitor-reset", attack, "--scenario", "eq13-step",
                                      "--gains", "paper-unconstrained", duration=12.0)
    assert code == EXIT_ESTOP, s["failures"]
    assert s["stopped_by"]["source"] == "monitor" and s["stopped_by"]["latched_at_end"], s["stopped_by"]
    t_on, t_end = out["held"]
    held = [st for st in ordered(watch) if t_on <= st.stamp_ns <= t_end]
    assert held and all(st.estop for st in held), "a forged monitor reset released the plant"
    d = out["diags"]
    for svc in ("twin", "controller"):
        assert d[svc].rejected.get("safety/estop", 0) >= 6, (svc, d[svc].rejected)
    assert d["monitor"].extra["refused_resets"] >= 6, d["monitor"].extra
    assert out["status"].estop, "the monitor no longer reports its e-stop"
    print(f"\n  forged 'monitor' resets of the monitor's own e-stop refused: twin {d['twin'].rejected}, controller "
          f"{d['controller'].rejected}, monitor {d['monitor'].extra['refused_resets']:g}")


def _raw(msg) -> bytes:
    from schemas import codec

    return codec.encode(msg)
