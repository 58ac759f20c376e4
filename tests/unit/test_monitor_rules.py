"""Safety monitor core: the tracking-error rule, the stalled-loop diagnosis and the stamp horizon.

(services/monitor/core.py: TrackingRule, stalled_on, step_state / on_key / on_reference horizons.)
"""

from __future__ import annotations

import math

import pytest

from schemas import PlantState, Reference, WheelForces, codec
from services.monitor import core
from services.monitor.core import Action, Alive, MonitorParams, Sample, Tick, evaluate, initial_state, step
from services.runtime.config import load_params
from services.runtime.errors import ConfigError

MS = 1_000_000
V = 0.5  # m/s along x: the reference moves at the paper's speed


def wall(t_ms: float) -> float:
    return 100.0 + t_ms / 1e3


class Loop:
    """A sim lockstep on the monitor: reference (x_d = V t), plant state, command, every 5 ms."""

    def __init__(self, **kw):
        self.p = MonitorParams(**kw).validate()
        self.st = initial_state(self.p)
        self.estops, self.events, self.rejected, self.statuses = [], [], [], []
        for svc in self.p.critical:
            self.ev(Alive(svc, True, wall(0)))

    def ev(self, event):
        self.st, out = step(self.st, event, self.p)
        if out.estop is not None:
            codec.validate(out.estop)
            self.estops.append(out.estop)
        if out.status is not None:
            codec.validate(out.status)
            self.statuses.append(out.status)
        self.events.extend(out.events)
        self.rejected.extend(out.rejected)
        return out

    def ref(self, t_ms, mode="track", next_ms=None):
        t = round(t_ms * MS)
        nxt = t + 50 * MS if next_ms is None else round(next_ms * MS)
        return self.ev(Sample("plan/reference", Reference(
            stamp_ns=t, Xd=(V * t_ms / 1e3, 0.0, 0.0), Xd_dot=(V, 0.0, 0.0), Xd_ddot=(0.0, 0.0, 0.0),
            mode=mode, next_ns=nxt), wall(t_ms)))

    def state(self, t_ms, x, vx=V, theta=0.0, estop=False, wall_ms=None):
        return self.ev(Sample("state/plant", PlantState(
            stamp_ns=round(t_ms * MS), X=(x, 0.0, theta), Xdot=(vx, 0.0, 0.0), estop=estop),
            wall(t_ms if wall_ms is None else wall_ms)))

    def cmd(self, t_ms):
        return self.ev(Sample("cmd/wheels", WheelForces(stamp_ns=round(t_ms * MS), f1=0.0, f2=0.0, f3=0.0),
                              wall(t_ms)))

    def tick(self, t_ms, x, vx=V, theta=0.0, estop=False, ref=True):
        """One tick: the state, the command for it, and (every 50 ms) the reference sample for it."""
        self.state(t_ms, x, vx, theta, estop)
        self.cmd(t_ms)
        if ref and round(t_ms) % 50 == 0:
            self.ref(t_ms)


# -- tracking ---------------------------------------------------------------------------------

def test_tracking_on_the_path_trips_nothing_and_keeps_its_peaks():
    f = Loop()
    for k in range(2000):  # 10 s, 1 cm behind the reference
        t = k * 5.0
        f.tick(t, V * t / 1e3 - 0.01)
    assert not f.estops and not f.st.latched
    assert f.st.track.peaks[0] == pytest.approx(0.01, abs=1e-9) and f.st.track.episodes == 0
    assert not any(fd.rule == "tracking" for fd in evaluate(f.st, f.p))


def test_a_drifting_state_is_degraded_then_stopped_naming_the_error_and_the_bound():
    """Forged gains Kp = Kd ≈ 0: the robot coasts on the feed-forward while the reference turns away.
    Here the robot falls behind at 0.1 m/s: 0.25 m after 2.5 s, STOP 1 s (hold_s) later."""
    f = Loop()
    crossed = None
    k = 0
    while not f.st.latched and k < 3000:
        t = k * 5.0
        lag = 0.1 * t / 1e3
        f.tick(t, V * t / 1e3 - lag, vx=V - 0.1)
        if crossed is None and lag > 0.25:
            crossed = t
            assert any(s.degraded and "tracking:position" in s.degraded for s in f.statuses[-2:]), \
                "degraded (warned) at once"
            assert not f.st.latched
        k += 1
    assert f.st.latched and crossed is not None
    stop_ms = (k - 1) * 5.0
    assert 1000 < stop_ms - crossed <= 1005, "STOP on the first state past the hold time"
    reason = f.estops[0].reason
    assert reason.startswith("tracking: |(x, y) − (x_d, y_d)|") and "> bound 0.250 m" in reason, reason
    assert "hold 1 s" in reason
    assert any(e.startswith("tracking degraded") for e in f.events)


def test_a_robot_parked_off_a_moving_reference_is_stopped():
    # The measured capture: the controller ignored every genuine reference, the robot stood still.
    f = Loop()
    k = 0
    while not f.st.latched and k < 2000:
        t = k * 5.0
        f.tick(t, 0.0, vx=0.0)
        k += 1
    # |ė| = 0.5 m/s is within 1 m/s; the position error passes 0.25 m at 0.5 s, STOP 1 s later.
    assert f.st.latched and "tracking" in f.st.latch_reason and 1500 <= (k - 1) * 5 <= 1510


def test_heading_error_is_wrapped():
    f = Loop()
    for k in range(400):
        t = k * 5.0
        f.tick(t, V * t / 1e3, theta=2 * math.pi - 0.01)  # 0.01 rad from θ_d = 0, not 6.27
    assert not f.st.latched and f.st.track.peaks[1] == pytest.approx(0.01, abs=1e-9)


def test_tracking_is_not_judged_on_a_stale_or_stop_reference_nor_under_an_estop():
    f = Loop(critical=("twin",))  # no staleness stop for the reference or the commands here
    for k in range(200):
        t = k * 5.0
        f.tick(t, V * t / 1e3)
    for k in range(200, 1200):  # the reference stops arriving; the robot stands still
        t = k * 5.0
        f.tick(t, 0.5, vx=0.0, ref=False)
    assert not any(e.reason.startswith("tracking") for e in f.estops), [e.reason for e in f.estops]
    assert f.st.track.errors is None, "a stale reference is not judged"
    g = Loop()
    g.ref(0, mode="stop")
    for k in range(600):
        g.state(k * 5.0, 2.0, vx=0.0)
        g.cmd(k * 5.0)
        if k % 10 == 0:
            g.ev(Sample("plan/reference", Reference(stamp_ns=k * 5 * MS, Xd=(0.0, 0.0, 0.0), Xd_dot=(0.0,) * 3,
                                                    Xd_ddot=(0.0,) * 3, mode="stop", next_ns=(k * 5 + 50) * MS),
                        wall(k * 5.0)))
    assert not g.st.latched, "mode stop: the controller brakes, nothing to track"


def test_after_a_reset_the_gap_may_close_but_not_grow():
    def run(converge: bool) -> Loop:
        f = Loop()
        for k in range(200):
            t = k * 5.0
            f.tick(t, V * t / 1e3)
        f.ev(Sample("safety/estop", _estop(True, "user"), wall(1000)))
        for k in range(200, 600):  # 2 s stopped under the e-stop: 1 m behind
            f.tick(k * 5.0, 0.5, vx=0.0, estop=True)
        assert f.st.latched and not any(e.reason.startswith("tracking") for e in f.estops)
        f.ev(Sample("safety/estop", _estop(False, "user"), wall(3000), verified=True))
        x, vx = 0.5, 0.0
        for k in range(600, 2600):  # the controller re-anchors and closes the 1 m gap within ~4 s
            t = k * 5.0
            xd = V * t / 1e3
            if converge:
                gap = (xd - 0.5) * max(0.0, 1 - (t - 3000) / 4000)
                x, vx = xd - gap, V + (xd - 0.5) / 4.0 if t < 7000 else V
            f.tick(t, x, vx=vx)
            if f.st.latched:
                break
        return f

    ok = run(converge=True)
    assert not ok.st.latched and ok.st.track.widen is None, [e.reason for e in ok.estops]
    stuck = run(converge=False)
    assert stuck.st.latched and stuck.st.latch_reason.startswith("tracking"), stuck.st.latch_reason
    assert "> bound 2.250 m" in stuck.st.latch_reason, "the bound widened by twice the gap at the resume"


def _estop(engaged: bool, source: str):
    from schemas import EStop

    return EStop(stamp_ns=0, engaged=engaged, reason="test", source=source)


def test_tracking_params_load_and_validate(tmp_path):
    f = tmp_path / "monitor.toml"
    f.write_text("[tracking]\nposition_m = 0.5\nheading_rate_radps = 0.0\nhold_s = 2.0\n")
    p = load_params(MonitorParams, f)
    assert p.tracking.bounds == (0.5, 0.75, 1.0, 0.0) and p.tracking.hold_s == 2.0
    for data, match in (({"tracking": {"position_m": -1.0}}, "tracking.position_m"),
                        ({"tracking": {"hold_s": 0.0}}, "tracking.hold_s"),
                        ({"tracking": {"heading_rad": math.inf}}, "tracking.heading_rad"),
                        ({"tracking": {"bound": 1.0}}, "unknown parameter tracking.bound"),
                        ({"state_horizon_s": 0.0}, "state_horizon_s")):
        with pytest.raises(ConfigError, match=match):
            load_params(MonitorParams, None, data)


# -- the stalled sim loop names the link that is missing --------------------------------------------

def _stalled(last_tick) -> Loop:
    f = Loop()
    for k in range(100):
        f.tick(k * 5.0, V * k * 5.0 / 1e3)
    last_tick(f)
    f.ev(Tick(wall(495) + 0.9))
    assert not f.st.latched
    f.ev(Tick(wall(495) + 1.05))
    assert f.st.latched
    return f


def test_a_missing_command_names_the_controller_not_the_plant():
    def last(f):  # the twin published tick 500 ms, its reference came, no command
        f.state(500, 0.25)
        f.ref(500)
    f = _stalled(last)
    assert f.st.latch_reason.startswith("staleness: cmd/wheels (controller) silent"), f.st.latch_reason
    assert "stamp_ns=500000000" in f.st.latch_reason and "plant gone" not in f.st.latch_reason


def test_a_missing_promised_reference_names_its_source():
    def last(f):  # the reference promised a sample for 500 ms; the controller waits for it
        f.state(500, 0.25)
    f = _stalled(last)
    # tick() published the reference at 450 ms promising 500 ms: the reference is what is missing.
    assert f.st.ref.next_ns == 500 * MS
    assert "plan/reference (reference/planner) silent" in f.st.latch_reason, f.st.latch_reason


def test_every_link_there_means_the_plant_is_gone():
    def last(f):
        f.state(500, 0.25)
        f.cmd(500)
        f.ref(500)
    f = _stalled(last)
    assert "plant gone, monitor blind" in f.st.latch_reason, f.st.latch_reason


# -- one forged stamp captures nothing -----------------------------------------------------------------

def test_one_state_stamped_in_the_far_future_is_rejected_and_restarts_nothing():
    f = Loop()
    for k in range(200):
        f.tick(k * 5.0, V * k * 5.0 / 1e3)
    f.ev(Sample("state/plant", PlantState(stamp_ns=10**18, X=(5.0, 5.0, 0.0), Xdot=(0.0, 0.0, 9.0)), wall(1000)))
    assert f.rejected and f.rejected[0][0] == "state/plant" and "ahead of the last accepted" in f.rejected[0][1]
    assert f.st.newest_state_ns == 995 * MS and f.st.theta.peak == 0.0, "the forged state moved nothing"
    for k in range(200, 400):
        f.tick(k * 5.0, V * k * 5.0 / 1e3)
    assert f.st.clock_restarts == 0 and not any("restarted" in e for e in f.events)
    assert not f.st.latched and f.st.rejected_future == 1 and f.st.newest_state_ns == 1995 * MS


def test_a_genuine_jump_ahead_is_confirmed_by_the_second_state():
    f = Loop(mode="observe")
    for k in range(10):
        f.tick(k * 5.0, 0.0)
    far = 3_600_000.0  # one hour later: a new run of the same bus
    f.state(far, 0.0)
    assert f.st.newest_state_ns == 45 * MS
    f.state(far + 5, 0.0)
    assert f.st.newest_state_ns == round((far + 5) * MS) and f.st.clock_restarts == 1
    assert any("jumped ahead" in e for e in f.events)


def test_wall_clock_states_are_judged_against_the_receipt_time():
    p = MonitorParams().validate()
    s = initial_state(p)
    t0 = 1_700_000_000 * 10**9
    s, out = core.step_state(s, PlantState(stamp_ns=t0 + 10**12, X=(0.0,) * 3, Xdot=(0.0,) * 3), p, 0.0, run_ns=t0)
    assert out.rejected and "ahead of the wall clock" in out.rejected[0][1] and s.newest_state_ns is None


def test_inputs_stamped_beyond_the_horizon_do_not_stay_fresh_for_ever():
    f = Loop(critical=("twin", "controller", "reference"))
    for k in range(100):
        f.tick(k * 5.0, V * k * 5.0 / 1e3)
    f.ev(Sample("cmd/wheels", WheelForces(stamp_ns=10**18, f1=0.0, f2=0.0, f3=0.0), wall(500)))
    f.ev(Sample("plan/reference", Reference(stamp_ns=10**18, Xd=(9.0, 9.0, 0.0), Xd_dot=(0.0,) * 3,
                                            Xd_ddot=(0.0,) * 3), wall(500)))
    f.ev(Sample("plan/reference", Reference(stamp_ns=500 * MS, Xd=(0.25, 0.0, 0.0), Xd_dot=(V, 0.0, 0.0),
                                            Xd_ddot=(0.0,) * 3, next_ns=10**18), wall(500)))
    assert [r[0] for r in f.rejected] == ["cmd/wheels", "plan/reference", "plan/reference"]
    assert "promises its next sample" in f.rejected[2][1]
    assert f.st.ref.stamp_ns == 450 * MS and f.st.last_ns["cmd/wheels"] == 495 * MS
    # The commander then dies: its deadline still runs out (on the run's clock).
    k = 100
    while not f.st.latched and k < 400:
        t = k * 5.0
        f.state(t, V * t / 1e3)
        if t % 50 == 0:
            f.ref(t)
        k += 1
    assert f.st.latched and "cmd/wheels" in f.st.latch_reason


def test_rejections_reach_the_nodes_counter():
    f = Loop()
    f.tick(0, 0.0)
    out = f.ev(Sample("state/plant", PlantState(stamp_ns=10**18, X=(0.0,) * 3, Xdot=(0.0,) * 3), wall(1)))
    assert out.rejected and all(fd.action < Action.STOP for fd in evaluate(f.st, f.p))


def test_a_burst_of_one_publisher_ahead_of_the_states_is_no_lie():
    # Seen on a loaded VM: commands and references delivered 0.26 s of run clock ahead of the states.
    f = Loop()
    for k in range(200):
        f.tick(k * 5.0, V * k * 5.0 / 1e3)
    for k in range(200, 300):  # 0.5 s of commands and references first, then the states
        f.cmd(k * 5.0)
        if k % 10 == 0:
            f.ref(k * 5.0)
    for k in range(200, 300):
        f.state(k * 5.0, V * k * 5.0 / 1e3)
    assert f.rejected == [] and not f.st.latched
    assert f.st.last_ns["cmd/wheels"] == 1495 * MS and f.st.ref.stamp_ns == 1450 * MS


def test_a_burst_of_states_ahead_of_the_references_keeps_the_tracking_judged():
    f = Loop()
    for k in range(200):
        f.tick(k * 5.0, V * k * 5.0 / 1e3)
    for k in range(200, 300):  # 0.5 s of states (and commands) in one wall instant, the references after
        f.ev(Sample("state/plant", PlantState(stamp_ns=k * 5 * MS, X=(V * k * 5.0 / 1e3 - 0.3, 0.0, 0.0),
                                              Xdot=(V, 0.0, 0.0)), wall(1000)))
        f.ev(Sample("cmd/wheels", WheelForces(stamp_ns=k * 5 * MS, f1=0.0, f2=0.0, f3=0.0), wall(1000)))
    assert f.st.track.errors is not None and f.st.track.widen is None, "judged through the burst"
    assert f.st.track.since_ns[0] == 1000 * MS
