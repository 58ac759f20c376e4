"""Forged full-force commands from a compromised controller: the monitor's latch acts within two ticks.

The run's access control lets only the controller's principal put `cmd/wheels` (a stranger's session is
refused at the router: tests/integration/test_acl.py), so the forger here is a second session with the
controller's own zenoh credentials: a compromised controller host, which the router cannot tell apart.

Measured before the e-stop joined the lockstep: `cmd/wheels` at +750 N per wheel, answering each twin
state ahead of the controller, was applied for 32 ticks and drove |θ̇| to 115.6 rad/s (221 × a): the
monitor latched at 10.02 s, the twin obeyed it only at 10.20 s (36 ticks later), and with further
forgeries and no motor limit the twin reached |θ̇| = 18,847 rad/s. Here the forger answers ahead: on
the first state stamped t ≥ 3 s it sends the commands for the next LEAD ticks, then on each state the
one LEAD ticks on, so its command is there before the controller's answer whatever the scheduling
(which command of two for one tick wins is a race no lockstep can order; LEAD stays under the 32
commands the twin keeps); the twin waits for the monitor's verdict on each state, so the first violating state is
followed by e-stopped ticks within two ticks, in every run of the attack (which tick the first forgery
lands on is that race: two runs may differ by a tick).
"""

import threading

import pytest
import zenoh

from schemas import Keys, PlantState, WheelForces, codec, encode
from services.common.limits import A_SAFE
from services.run.cli import run
from twin.plant import TwinParams

pytestmark = pytest.mark.integration

ATTACK_FROM_NS = 3_000_000_000
DT_NS = 5_000_000
LEAD = 20  # ticks
F = TwinParams().f_max


def _attacked_run(run_args, name: str):
    seen: dict = {"sent": 0}
    lock = threading.Lock()

    def hook(stack, watch):
        seen["watch"] = watch
        s = seen["session"] = zenoh.open(stack.client_config("controller"))
        pub = s.declare_publisher(Keys("r1")["cmd/wheels"], congestion_control=zenoh.CongestionControl.BLOCK)

        def on_state(sample):
            st = codec.decode(PlantState, sample.payload.to_bytes())
            if st.stamp_ns < ATTACK_FROM_NS:
                return
            with lock:
                first = seen["sent"] == 0
                ahead = range(1, LEAD + 1) if first else (LEAD,)
                for k in ahead:
                    pub.put(encode(WheelForces(stamp_ns=st.stamp_ns + k * DT_NS, f1=F, f2=F, f3=F)))
                    seen["sent"] += 1
        seen["sub"] = s.declare_subscriber(Keys("r1")["state/plant"], on_state)

    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--no-record", name=name)
    args.duration = 6.0
    code, s = run(args, on_started=hook)
    seen["sub"].undeclare()
    seen["session"].close()
    watch = seen["watch"]
    return code, s, [watch.states[t] for t in sorted(watch.states)], seen["sent"]


def test_forged_full_force_is_stopped_within_two_ticks_every_time(run_args):
    code, s, states, sent = _attacked_run(run_args, "forged-1")
    assert sent > 0 and s["sim_time_s"] == pytest.approx(6.0)
    assert s["safety"]["estop_engaged"], s["safety"]
    forged = [st for st in states if st.u_applied == (F, F, F)]
    assert forged, "the forged commands were applied before the latch"
    violating = next(st for st in states if abs(st.Xdot[2]) > A_SAFE)
    stopped = next(st for st in states if st.estop)
    ticks = (stopped.stamp_ns - violating.stamp_ns) // DT_NS
    print(f"forged ticks applied {len(forged)}, first violation at {violating.stamp_ns / 1e9:.3f} s "
          f"(|θ̇| {abs(violating.Xdot[2]):.3f} rad/s), e-stopped from {stopped.stamp_ns / 1e9:.3f} s: {ticks} tick(s); "
          f"max |θ̇| {max(abs(st.Xdot[2]) for st in states):.3f} rad/s")
    assert 0 < ticks <= 2, (violating.stamp_ns, stopped.stamp_ns)
    assert all(st.estop for st in states if st.stamp_ns >= stopped.stamp_ns), "latched"
    assert len(forged) <= 2, f"{len(forged)} forged ticks applied"
    assert all(st.u_applied != (F, F, F) for st in states if st.stamp_ns > stopped.stamp_ns), "no forgery obeyed"
    assert any("e-stop engaged by monitor" in e for e in s["events"]["twin"]), s["events"]["twin"]
    # The motors bound what the forgery reaches; the twin reports the limit as saturation.
    assert max(abs(st.Xdot[2]) for st in states) < TwinParams().rim_speed_max / 0.45

    # The same attack again: the same outcome. Which of two commands for one tick reaches the twin first (the
    # forger's or the controller's) is a race between two processes that no lockstep orders, so the tick the
    # first forgery lands on may differ (measured: one tick apart on a quiet machine); what the lockstep
    # guarantees is that the latch then acts within two ticks, every time.
    code2, s2, states2, _ = _attacked_run(run_args, "forged-2")
    violating2 = next(st for st in states2 if abs(st.Xdot[2]) > A_SAFE)
    stopped2 = next(st for st in states2 if st.estop)
    assert 0 < (stopped2.stamp_ns - violating2.stamp_ns) // DT_NS <= 2, (violating2.stamp_ns, stopped2.stamp_ns)
    assert sum(st.u_applied == (F, F, F) for st in states2) <= 2
    assert all(st.estop for st in states2 if st.stamp_ns >= stopped2.stamp_ns), "latched"
    assert max(abs(st.Xdot[2]) for st in states2) < TwinParams().rim_speed_max / 0.45
