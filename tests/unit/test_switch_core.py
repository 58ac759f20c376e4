"""The handover rules (services/common/handover.py), the switch tool's core (services/switch/core.py) and the
monitor's active-plant rules, all pure: standstill and e-stop, epochs, voided epochs, timeouts that never leave
both plants publishing, signed fields."""

from __future__ import annotations

import itertools

from schemas import PlantActive, PlantState, PlantSwitch
from services.common import auth
from services.common.handover import ESTOP_REFUSAL, PlantRole, motion_refusal, refusals, switch_fields
from services.common.limits import REST_RATE, REST_SPEED
from services.monitor import core as mon
from services.switch.core import Answer, Done, Handover, Send, precheck

REST = (0.0, 0.0, 0.0)
MS = 1_000_000


# -- standstill and the e-stop ------------------------------------------------------------------

def test_a_handover_needs_rest_and_the_latched_estop():
    assert refusals(REST, True) == []
    assert refusals((0.9 * REST_SPEED, 0.0, 0.9 * REST_RATE), True) == []
    assert "moving (|v| 0.060 m/s" in refusals((0.06, 0.0, 0.0), True)[0]
    assert "|θ̇| 0.100 rad/s" in refusals((0.0, 0.0, -0.1), True)[0]
    assert refusals(REST, False) == [ESTOP_REFUSAL]
    assert len(refusals((0.3, 0.4, 0.0), False)) == 2
    assert motion_refusal((REST_SPEED, 0.0, 0.0)) is not None  # "below" the rest speed, not at it


def test_precheck_judges_every_state_of_the_window_of_the_active_plant():
    def st(t_ms, v=0.0, estop=True, source="twin"):
        return PlantState(stamp_ns=t_ms * MS, X=REST, Xdot=(v, 0.0, 0.0), estop=estop, source=source)

    still = [st(t) for t in range(0, 300, 5)]
    assert precheck("robot", "twin", still, 200 * MS) == []
    assert precheck("robot", None, still, 200 * MS)[0].startswith("no plant/active")
    assert precheck("twin", "twin", still, 200 * MS) == ["the twin is the active plant already"]
    assert precheck("robot", "twin", [st(0, source="robot")], 200 * MS)[0].startswith("no state/plant from")
    assert precheck("robot", "twin", still + [st(300, v=0.2)] + [st(305)], 200 * MS)[0].startswith("moving")
    assert precheck("robot", "twin", [st(0, v=0.5)] + still[1:], 200 * MS) == []  # older than the window
    assert precheck("robot", "twin", still[:-1] + [st(295, estop=False)], 200 * MS) == [ESTOP_REFUSAL]


# -- the plant's side ---------------------------------------------------------------------------

def test_stand_down_and_take_over_follow_the_epochs():
    twin, robot = PlantRole("twin", True), PlantRole("robot", False)
    assert twin.judge("stand_down", 1, estop=True, Xdot=(0.2, 0, 0)).startswith("moving")
    assert twin.judge("stand_down", 1, estop=False, Xdot=REST) == ESTOP_REFUSAL
    assert twin.judge("stand_down", 0, estop=True, Xdot=REST).startswith("epoch 0 is not newer")
    assert robot.judge("stand_down", 1, estop=True, Xdot=REST) == "the robot is not the active plant"
    assert twin.judge("stand_down", 1, estop=True, Xdot=REST) is None
    assert twin.apply("stand_down", 1) == "stop" and not twin.active and twin.stood_down == 1
    assert robot.judge("take_over", 1, estop=True, Xdot=REST, seed_Xdot=(0.3, 0, 0)).startswith("the seed state")
    assert robot.judge("take_over", 1, estop=False, Xdot=REST) is None  # it latches its own e-stop
    assert robot.apply("take_over", 1) == "start" and robot.active and robot.epoch == 1
    assert robot.judge("take_over", 2, estop=True, Xdot=REST) == "the robot is the active plant already"
    assert twin.on_active("robot", 1) == "none" and twin.epoch == 1
    assert PlantRole("robot", False).judge("resume", 2, estop=True, Xdot=REST).startswith("the robot did not stand")


def test_abort_voids_the_epoch_and_stands_a_fresh_taker_down():
    robot = PlantRole("robot", False)
    assert robot.apply("abort", 3) == "none" and robot.voided == 3
    assert robot.judge("take_over", 3, estop=True, Xdot=REST).startswith("epoch 3 is not newer")  # a late one
    robot.apply("take_over", 4)
    assert robot.apply("abort", 4) == "stop" and not robot.active
    twin = PlantRole("twin", True)
    twin.apply("stand_down", 4)
    assert twin.judge("resume", 5, estop=True, Xdot=REST) is None and twin.apply("resume", 5) == "announce"
    assert twin.active and twin.epoch == 5


def test_another_plant_announced_active_while_active_stands_this_one_down():
    twin = PlantRole("twin", True)
    assert twin.on_active("robot", 0) == "none"  # not newer: history
    assert twin.on_active("robot", 7) == "stop" and not twin.active


# -- the tool's steps ---------------------------------------------------------------------------

def ans(send: Send, ok=True, reason="", verified=True, X=(1.0, 2.0, 0.5)):
    return Answer(send.plant, send.step, send.epoch, ok, reason, X, REST, 0, verified)


def test_the_happy_path_seeds_the_new_plant_with_the_old_plants_last_state():
    h = Handover("twin", "robot", 1)
    s = h.start()
    assert s == Send("stand_down", "twin", 1)
    s2 = h.on_answer(ans(s))
    assert s2 == Send("take_over", "robot", 1, (1.0, 2.0, 0.5), REST)
    d = h.on_answer(ans(s2))
    assert d == Done(True, "the robot is the active plant (epoch 1)")


def test_a_refused_stand_down_changes_nothing_and_unverified_answers_are_judged_apart():
    h = Handover("twin", "robot", 1)
    s = h.start()
    assert h.on_answer(ans(s, ok=True, verified=False)) is None  # an unverifiable success is ignored
    assert h.on_answer(Answer("twin", "stand_down", 9, False, "x")) is None  # not the awaited epoch
    d = h.on_answer(ans(s, ok=False, reason="bad authenticator", verified=False))
    assert isinstance(d, Done) and not d.ok and d.failed_step == "stand_down"
    assert d.message.startswith("refused by the twin: bad authenticator") and "nothing changed" in d.message


def test_timeouts_name_the_step_and_resume_the_old_plant_only_once_the_new_one_is_safe():
    h = Handover("twin", "robot", 1)
    assert h.start().step == "stand_down"
    r = h.on_timeout(2.0)
    assert r == Send("resume", "twin", 2)
    d = h.on_answer(ans(r))
    assert d.failed_step == "stand_down" and "step 1 (stand down the twin) timed out" in d.message
    assert "the twin is active again (epoch 2)" in d.message
    h = Handover("twin", "robot", 1)
    t = h.on_answer(ans(h.start()))
    a = h.on_timeout(2.0)
    assert a == Send("abort", "robot", 1)
    assert h.on_answer(ans(a, ok=False, verified=False)) is None  # only a proven abort lets the twin resume
    r = h.on_answer(ans(a))
    assert r == Send("resume", "twin", 2) and t.step == "take_over"
    d = h.on_timeout(2.0)
    assert d.failed_step == "take_over" and "resume of the twin was not confirmed" in d.message
    h = Handover("twin", "robot", 1)
    h.on_answer(ans(h.start()))
    h.on_timeout(2.0)
    d = h.on_timeout(2.0)
    assert "did not confirm the abort" in d.message and "stays stood down" in d.message
    h = Handover("twin", "robot", 1)
    h.start()
    assert h.on_timeout(2.0) == Send("resume", "twin", 2)
    d = h.on_timeout(2.0)  # nothing answered at all (a request the router dropped): no claim that none publishes
    assert d.failed_step == "stand_down" and "did not answer the resume either" in d.message
    assert "no plant may be publishing" not in d.message


def test_no_lost_message_ever_leaves_both_plants_publishing():
    """Every pattern of lost requests and lost answers over a handover, against the plants' real rules."""
    outcomes = set()
    for lost in itertools.product((False, True), repeat=8):
        roles = {"twin": PlantRole("twin", True), "robot": PlantRole("robot", False)}
        h = Handover("twin", "robot", 1)
        action, i = h.start(), 0
        while isinstance(action, Send):
            role = roles[action.plant]
            answer = None
            if not lost[i % 8]:  # the request arrives
                why = role.judge(action.step, action.epoch, estop=True, Xdot=REST, seed_Xdot=action.Xdot)
                if why is None:
                    role.apply(action.step, action.epoch)
                    if action.step in ("take_over", "resume"):  # its plant/active reaches the other
                        roles[{"twin": "robot", "robot": "twin"}[action.plant]].on_active(action.plant,
                                                                                          action.epoch)
                if not lost[(i + 1) % 8]:  # its answer arrives
                    answer = ans(action, ok=why is None, reason=why or "")
            assert not (roles["twin"].active and roles["robot"].active), lost
            i += 2
            action = (h.on_answer(answer) if answer is not None else None) or h.on_timeout(1.0)
        assert not (roles["twin"].active and roles["robot"].active), lost
        if action.ok:
            assert roles["robot"].active and not roles["twin"].active
        outcomes.add(action.message.split(";")[-1].strip())
    # Every loss ends in one of: switched, the twin active again, or (abort or resume unconfirmed) stopped.
    assert any("active again" in o for o in outcomes) and any("robot is the active plant" in o for o in outcomes)


def test_the_seed_pose_is_signed():
    key = b"k" * 32
    msg = PlantSwitch(stamp_ns=5, step="take_over", plant="robot", epoch=1, X=(1.0, 2.0, 0.5))
    tag = auth.sign(key, switch_fields("r1", msg))
    assert auth.verify(key, switch_fields("r1", msg), tag)
    moved = PlantSwitch(stamp_ns=5, step="take_over", plant="robot", epoch=1, X=(1.0, 2.0000001, 0.5))
    assert not auth.verify(key, switch_fields("r1", moved), tag)


# -- the monitor and the active plant ---------------------------------------------------------------

P = mon.MonitorParams(critical=("twin", "bridge", "controller")).validate()


def test_the_monitor_counts_only_the_active_plants_states_and_reports_it():
    st = mon.initial_state(P)
    twin_state = PlantState(stamp_ns=10 * MS, X=REST, Xdot=REST, source="twin")
    st, out = mon.step(st, mon.Sample("plant/active", PlantActive(stamp_ns=1, plant="robot", epoch=3), 100.0), P)
    assert st.active == "" and out.rejected  # not verified: ignored
    st, _ = mon.step(st, mon.Sample("plant/active", PlantActive(stamp_ns=1, plant="twin", epoch=0), 100.0,
                                    verified=True), P)
    st, out = mon.step(st, mon.Sample("state/plant", twin_state, 100.01), P)
    assert st.newest_state_ns == 10 * MS and not out.rejected
    robot_state = PlantState(stamp_ns=11 * MS, X=REST, Xdot=(0.0, 0.0, 2.0), source="robot")
    st, out = mon.step(st, mon.Sample("state/plant", robot_state, 100.02), P)
    assert st.foreign_states == 1 and out.rejected[0][0] == "state/plant" and st.newest_state_ns == 10 * MS
    assert st.theta.peak == 0.0  # a foreign state judges nothing
    assert mon.make_status(st, P).plant == "twin"
    st, _ = mon.step(st, mon.Sample("plant/active", PlantActive(stamp_ns=2, plant="robot", epoch=1), 100.03,
                                    verified=True), P)
    st, _ = mon.step(st, mon.Sample("plant/active", PlantActive(stamp_ns=2, plant="twin", epoch=1), 100.03,
                                    verified=True), P)
    assert st.active == "robot" and st.active_epoch == 1  # an epoch not newer is history
    st, out = mon.step(st, mon.Sample("state/plant", twin_state, 100.04), P)
    assert st.foreign_states == 2


def test_the_standby_plants_loss_is_reported_not_a_stop_and_its_finish_is_not_the_runs():
    st = mon.initial_state(P)
    st, _ = mon.step(st, mon.Sample("plant/active", PlantActive(stamp_ns=1, plant="twin", epoch=0), 100.0,
                                    verified=True), P)
    for svc in ("twin", "bridge", "controller"):
        st, _ = mon.step(st, mon.Alive(svc, True, 100.0), P)
    st, _ = mon.step(st, mon.Sample("state/plant", PlantState(stamp_ns=10 * MS, X=REST, Xdot=REST), 100.0), P)
    st, out = mon.step(st, mon.Alive("bridge", False, 100.01), P)
    found = {f.tag: f.action for f in mon.evaluate(st, P)}
    assert found["bridge:lost"] is mon.Action.DEGRADED and not st.latched
    st = mon._evolve(st, finished=frozenset({"bridge"}))
    assert not st.plant_finished
    st, _ = mon.step(st, mon.Alive("twin", False, 100.02), P)
    st, _ = mon.step(st, mon.Tick(100.5), P)
    assert st.latched and "twin lost" in st.latch_reason


def test_status_names_no_plant_without_plant_active():
    assert mon.make_status(mon.initial_state(P), P).plant == ""
