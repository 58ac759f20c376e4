"""Honest exit codes: a run that lost its router, or was stopped by an e-stop, says so in its exit code.

The router is killed with SIGKILL mid-run and restarted on the same port after about 2 s of wall time
(the outage itself is the fault, so it is a sleep); the services' clients reconnect, the twin finishes its
duration, every process exits 0, and still the run has failed: nobody saw the plant during the outage.
"""

import signal
import time

import pytest

from services.run.cli import EXIT_FAILED, run
from services.runtime.launch import wait_port

pytestmark = pytest.mark.integration

OUTAGE_S = 2.0  # wall s the router is down


def test_a_router_lost_mid_run_fails_the_run_and_the_summary_says_how_much_was_seen(run_args):
    seen = {}

    def kill_router(stack, watch):
        assert watch.wait_state(3_000_000_000, timeout=60), "the run did not reach t = 3 s"
        seen["kill_state_ns"] = watch.last_state_ns
        stack.kill("router", signal.SIGKILL)
        assert stack.wait("router", 5.0) == -signal.SIGKILL
        time.sleep(OUTAGE_S)  # the outage: the fault under test, not a synchronisation
        port = int(stack.endpoint.rsplit(":", 1)[1])
        proc = stack.start("router", ["--listen", stack.endpoint], connect=False)
        assert wait_port(port, 15.0, proc.popen), f"the router did not come back: {proc.tail()}"

    args = run_args("--scenario", "eq13-step", "--gains", "paper-safe", "--no-record", name="router")
    args.duration = 12.0
    code, s = run(args, on_started=kill_router)
    obs = s["observed"]
    print(f"\n  router SIGKILL at t={seen['kill_state_ns'] / 1e9:.3f} s, back after {OUTAGE_S:g} s: exit {code}, "
          f"observed {obs['covered']:.1%} of {obs['end_s']:g} s, {len(obs['gaps'])} gap(s), "
          f"{obs['ticks_missing']} ticks missing; failures {s['failures']}")
    assert code == EXIT_FAILED, s["failures"]
    assert any("router" in f for f in s["failures"]), s["failures"]
    assert obs["covered"] < 1.0
    assert s["exit_code"] == code
