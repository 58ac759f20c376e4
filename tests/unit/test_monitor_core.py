"""Safety monitor core: every rule, latch and reset semantics, status cadence (services/monitor/core.py)."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import EStop, PlantState, Reference, SafetyStatus, SimTruth, StateEstimate, WheelForces, codec
from services.common.limits import A_SAFE
from services.monitor import core
from services.monitor.core import (
    Action,
    Alive,
    Diag,
    MonitorParams,
    MonitorState,
    Sample,
    Tick,
    engage,
    evaluate,
    initial_state,
    on_alive,
    on_key,
    reset,
    step,
    step_state,
    tick_wall,
)
from services.runtime.config import load_params
from services.runtime.errors import ConfigError

A = A_SAFE
MS = 1_000_000
DT = 5 * MS  # 200 Hz control


def ps(t_ms: float, thd: float = 0.0, *, estop: bool = False):
    return PlantState(stamp_ns=round(t_ms * MS), X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, thd), estop=estop)


def truth(t_ms: float, *, collision: bool = False, clearance=None) -> SimTruth:
    return SimTruth(stamp_ns=round(t_ms * MS), X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0), collision=collision,
                    clearance=clearance, source="twin")


def cmd(t_ms: float) -> WheelForces:
    return WheelForces(stamp_ns=round(t_ms * MS), f1=0.0, f2=0.0, f3=0.0)


def ref(t_ms: float) -> Reference:
    z = (0.0, 0.0, 0.0)
    return Reference(stamp_ns=round(t_ms * MS), Xd=z, Xd_dot=z, Xd_ddot=z)


def wall(t_ms: float) -> float:
    """Wall seconds that track the run clock one to one (the common case in these tests)."""
    return 100.0 + t_ms / 1e3


class Feed:
    """Drive the core and keep every output, checking each status and e-stop validates."""

    def __init__(self, params: MonitorParams | None = None, **kw):
        self.p = params or MonitorParams(**kw).validate()
        self.st = initial_state(self.p)
        self.statuses, self.estops, self.events = [], [], []

    def ev(self, event):
        self.st, out = step(self.st, event, self.p)
        return self._keep(out)

    def _keep(self, out):
        if out.status is not None:
            codec.validate(out.status)
            self.statuses.append(out.status)
        if out.estop is not None:
            codec.validate(out.estop)
            self.estops.append(out.estop)
        self.events.extend(out.events)
        return out

    def state(self, t_ms, thd=0.0, wall_ms=None, *, collision=None, clearance=None, **kw):
        """The plant's state; with collision/clearance given, the tick's sim/truth first (as the twin sends them)."""
        w = wall(t_ms if wall_ms is None else wall_ms)
        if collision is not None or clearance is not None:
            self.ev(Sample("sim/truth", truth(t_ms, collision=bool(collision), clearance=clearance), w))
        return self.ev(Sample("state/plant", ps(t_ms, thd, **kw), w))

    def loop(self, t_ms, thd=0.0, wall_ms=None, **kw):
        """One lockstep tick: the plant's state, then the controller's command for it."""
        out = self.state(t_ms, thd, wall_ms, **kw)
        self.ev(Sample("cmd/wheels", cmd(t_ms), wall(t_ms if wall_ms is None else wall_ms)))
        return out

    def alive(self, svc, up=True, wall_ms=0.0):
        return self.ev(Alive(svc, up, wall(wall_ms)))

    def estop_msg(self, engaged, source, reason="", wall_ms=0.0, verified=True):
        """An EStop; verified: the node found its tag valid and fresh (the core trusts that verdict)."""
        return self.ev(Sample("safety/estop", EStop(stamp_ns=0, engaged=engaged, reason=reason, source=source),
                              wall(wall_ms), verified=verified))

    def up(self):
        for svc in self.p.critical:
            self.alive(svc)
        return self


# -- parameters --------------------------------------------------------------------------

def test_defaults_are_the_paper_and_fail_safe():
    p = MonitorParams().validate()
    assert p.a == pytest.approx(math.pi / 6, rel=1e-12)
    assert p.mode == "enforce" and p.critical == ("twin", "controller") and p.reset_sources == ("user",)
    assert dict(p.deadlines.items()) == {"state/plant": 0.1, "cmd/wheels": 0.1, "plan/reference": 0.3,
                                         "sense/ranges": 0.3}


def test_params_load_from_toml_with_a_deadlines_table(tmp_path):
    f = tmp_path / "monitor.toml"
    f.write_text('mode = "observe"\ntolerance = 0.01\ncritical = ["twin", "controller", "planner"]\n'
                 '[deadlines]\ncmd_wheels = 0.2\nsense_ranges = 0.0\n')
    p = load_params(MonitorParams, f, {"a": 0.4})
    assert (p.mode, p.a, p.tolerance, p.critical) == ("observe", 0.4, 0.01, ("twin", "controller", "planner"))
    assert dict(p.deadlines.items()) == {"state/plant": 0.1, "cmd/wheels": 0.2, "plan/reference": 0.3}
    assert p.is_critical("plan/reference") and not p.is_critical("sense/ranges")


@pytest.mark.parametrize("data, match", [
    ({"a": 0.0}, "a must be in"),
    ({"a": -1.0}, "a must be in"),
    ({"tolerance": -0.1}, "tolerance"),
    ({"mode": "panic"}, "mode must be one of"),
    ({"reset_sources": []}, "at least one source"),
    ({"reset_sources": ["monitor"]}, "cannot be one of its own"),
    ({"critical": ["Con troller"]}, "not a service name"),
    ({"status_period_s": 0.0}, "status_period_s"),
    ({"deadlines": {"cmd_wheels": -1.0}}, "deadlines.cmd_wheels"),
    ({"deadlines": {"camera": 1.0}}, "unknown parameter deadlines.camera"),
    ({"colour": "red"}, "unknown parameter colour"),
])
def test_bad_params_are_one_line_config_errors(data, match):
    with pytest.raises(ConfigError, match=match):
        load_params(MonitorParams, None, data)


# -- θ̇ rule ------------------------------------------------------------------------------

def test_violation_is_flagged_on_the_very_sample_that_crosses():
    f = Feed(mode="observe").up()
    for k in range(10):
        f.loop(k * 5, 0.5)
    n = len(f.statuses)
    out = f.loop(50, A + 1e-6)  # the crossing sample
    assert out.status is not None, "a status goes out on the crossing sample itself"
    s = out.status
    assert s.stamp_ns == 50 * MS and s.violations == 1 and s.theta_dot == pytest.approx(A + 1e-6, abs=1e-12)
    assert s.margin == pytest.approx(-1e-6, abs=1e-9) and "stamp_ns=50000000" in s.reason and not s.estop
    assert len(f.statuses) == n + 1
    assert f.st.theta.first_violation_ns == 50 * MS
    assert any("violation" in e and "stamp_ns=50000000" in e for e in f.events)


def test_exactly_a_is_not_a_violation_and_the_tolerance_widens_the_band():
    f = Feed(mode="observe").up()
    f.loop(0, A)
    f.loop(5, -A)
    assert f.st.theta.violations == 0
    g = Feed(mode="observe", tolerance=0.05).up()
    for k, v in enumerate((A + 0.04, -(A + 0.049), A + 0.051)):
        g.loop(k * 5, v)
    assert g.st.theta.violations == 1 and g.st.theta.episode_ns == 10 * MS


def test_peak_worst_stamp_and_episodes():
    f = Feed(mode="observe").up()
    seq = [0.1, 0.6, 0.9, -0.95, 0.7, 0.2, 0.1, 0.55, 0.3]
    for k, v in enumerate(seq):
        f.loop(k * 5, v)
    th = f.st.theta
    assert th.peak == pytest.approx(0.95, abs=1e-12) and th.worst_stamp_ns == 15 * MS
    assert th.violations == 5 and th.first_violation_ns == 5 * MS
    assert th.episode_ns == 35 * MS, "the second episode starts at its own crossing"
    s = f.statuses[-1]
    assert (s.peak, s.worst_stamp_ns, s.violations) == (pytest.approx(0.95, abs=1e-12), 15 * MS, 5)


@settings(max_examples=200, deadline=None)
@given(rates=st.lists(st.floats(min_value=-3.0, max_value=3.0, allow_nan=False), min_size=1, max_size=60),
       tol=st.sampled_from([0.0, 0.01, 0.2]))
def test_violations_count_is_the_number_of_samples_over_a_plus_tol(rates, tol):
    f = Feed(mode="observe", tolerance=tol).up()
    for k, v in enumerate(rates):
        f.loop(k * 5, v)
        f.state(k * 5, v)  # a re-send of the same tick is not counted again
    over = [abs(v) > A + tol for v in rates]
    th = f.st.theta
    assert th.violations == sum(over)
    assert th.peak == pytest.approx(max(abs(v) for v in rates), abs=0)
    crossings = [k for k, o in enumerate(over) if o and (k == 0 or not over[k - 1])]
    assert th.first_violation_ns == (crossings[0] * 5 * MS if crossings else None)
    flagged = [s.stamp_ns for s in f.statuses if "theta_rate" in s.reason and s.reason.startswith("theta")]
    for k in crossings:  # each crossing sample has its status, stamped with it
        assert k * 5 * MS in flagged


# -- latch and reset ---------------------------------------------------------------------------

def test_enforce_latches_on_the_crossing_sample_and_stays_latched():
    f = Feed().up()
    f.loop(0, 0.3)
    out = f.loop(5, 0.6)
    assert out.estop is not None and out.estop.engaged and out.estop.source == "monitor"
    assert out.estop.stamp_ns == 5 * MS and "stamp_ns=5000000" in out.estop.reason
    assert out.status.estop and out.status.reason == out.estop.reason
    for k in range(2, 400):  # θ̇ falls back; the latch holds, and no second e-stop goes out
        f.loop(k * 5, 0.6 if k < 10 else 0.0, estop=True)
    assert len(f.estops) == 1 and f.st.latched and f.statuses[-1].estop
    assert f.st.theta.violations == 9  # stamps 5 ms .. 45 ms


def test_observe_never_publishes_an_estop():
    f = Feed(mode="observe").up()
    f.loop(0, 0.9)
    f.state(5, collision=True)
    f.alive("controller", False, wall_ms=5)
    assert f.estops == [] and not f.st.latched
    assert f.statuses[-1].reason.startswith("theta_rate") or f.statuses[-1].reason.startswith("collision")


def _latched_feed():
    f = Feed().up()
    f.loop(0, 0.9)
    for k in range(1, 20):
        f.loop(k * 5, 0.0, estop=True)
    assert f.st.latched and len(f.estops) == 1
    return f


def test_only_an_allowed_source_resets():
    f = _latched_feed()
    out = f.estop_msg(False, "intruder", "let me go", wall_ms=100)
    assert f.st.latched and f.st.refused_resets == 1
    assert out.estop is not None and out.estop.engaged, "a refused reset is answered by the engaged e-stop"
    assert "refused" in out.estop.reason and "still latched" in out.estop.reason
    assert any("refused" in e for e in out.events)
    out = f.estop_msg(False, "user", "checked", wall_ms=100)
    assert not f.st.latched and f.st.resets == 1
    assert out.estop == EStop(stamp_ns=95 * MS, engaged=False, reason="reset by user: checked", source="monitor")
    assert out.status is not None and not out.status.estop and out.status.reason == ""


def test_monitor_ignores_its_own_echo():
    f = _latched_feed()
    f.ev(Sample("safety/estop", EStop(stamp_ns=0, engaged=False, source="monitor"), wall(100), own=True))
    assert f.st.latched and f.st.refused_resets == 0


def test_reset_while_the_cause_persists_relatches_at_once():
    f = Feed().up()
    f.loop(0)
    f.alive("controller", False, wall_ms=1)
    assert f.st.latched and "controller" in f.st.latch_reason
    out = f.estop_msg(False, "user", wall_ms=2)
    assert f.st.latched and f.st.latches == 2 and f.st.resets == 1
    assert out.estop.engaged and "controller" in out.estop.reason


def test_external_engage_is_adopted_and_served_in_enforce_only():
    f = Feed().up()
    f.loop(0)
    out = f.estop_msg(True, "user", "hand on the button")
    assert f.st.latched and f.st.latch_by == "user"
    assert out.estop == EStop(stamp_ns=0, engaged=True, reason="engaged by user: hand on the button",
                              source="monitor")
    assert out.status.estop and "hand on the button" in out.status.reason
    g = Feed(mode="observe").up()
    g.loop(0)
    out = g.estop_msg(True, "user")
    assert g.st.latched and out.estop is None and out.status.estop
    g.estop_msg(False, "someone")
    assert g.st.latched, "observe mode accepts resets only from the allowed sources too"
    g.estop_msg(False, "user")
    assert not g.st.latched


def test_engage_and_reset_functions_directly():
    p = MonitorParams().validate()
    s, out = engage(initial_state(p), "user", "", p, wall_s=1.0)
    assert s.latched and out.estop.engaged and s.latch_reason == "engaged by user"
    s, out = reset(s, "user", p, wall_s=1.0, verified=True)
    assert not s.latched and out.estop is not None and not out.estop.engaged
    s, out = reset(s, "user", p, wall_s=1.0, verified=True)
    assert out.estop is None and "nothing latched" in out.events[0]


def test_plant_that_ignores_the_estop_gets_it_again():
    f = Feed().up()
    f.loop(0, 0.9)
    assert len(f.estops) == 1
    for k in range(1, 101):  # 0.5 s of run clock with the plant saying estop=False
        f.loop(k * 5, 0.0, estop=False)
    assert len(f.estops) == 1
    f.loop(101 * 5, 0.0, estop=False)
    assert len(f.estops) == 2 and "re-asserted" in f.estops[-1].reason and f.st.reasserts == 1
    for k in range(102, 400):
        f.loop(k * 5, 0.0, estop=True)
    assert len(f.estops) == 2, "once the plant reports the e-stop, no more re-sends"


# -- collision -----------------------------------------------------------------------------

def test_collision_latches_with_its_stamp_and_clearance():
    f = Feed().up()
    f.loop(0)
    f.loop(5, collision=True, clearance=-0.01)
    out = f.estops[-1:]  # latched on the tick's sim/truth, before its state arrives (the verdict on it engages)
    assert len(out) == 1
    out = core.Outputs(estop=out[0])
    assert out.estop.engaged and out.estop.reason.startswith("collision") and "stamp_ns=5000000" in out.estop.reason
    assert "-0.010 m" in out.estop.reason and f.st.collisions == 1
    assert f.statuses[-1].collisions == "observed"


def test_the_deprecated_plant_state_collision_is_not_a_source():
    """Only sim/truth says collision: a PlantState claiming one (an old recording replayed) is not judged."""
    f = Feed().up()
    f.loop(0)
    out = f.ev(Sample("state/plant", PlantState(stamp_ns=5 * MS, X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0),
                                                collision=True, clearance=-0.01), wall(5)))
    assert out.estop is None and not f.st.latched and f.st.collisions == 0


def _truthless(collisions: str, ticks: int = 200, truth_until_ms: float | None = None) -> Feed:
    """A clean run of `ticks` 5 ms ticks (wall = run clock) with sim/truth only up to truth_until_ms."""
    f = Feed(collisions=collisions).up()
    for k in range(ticks):
        t = k * 5
        f.loop(t, clearance=0.5 if truth_until_ms is not None and t <= truth_until_ms else None)
    return f


def test_without_truth_the_status_says_collisions_are_not_observed():
    """The real robot (--collisions none): no sim/truth, the status says "unobserved", nothing stops; a stray
    sim/truth claiming a collision is ignored (nothing on the robot's bus can know)."""
    f = _truthless("none")
    assert f.statuses[-1].collisions == "unobserved" and "sim/truth:lost" not in f.statuses[-1].degraded
    out = f.ev(Sample("sim/truth", truth(1000, collision=True, clearance=-0.1), wall(1000)))
    assert out.estop is None and not f.st.latched and f.st.truths == 0
    auto = _truthless("auto")  # a standalone monitor that never saw the truth: unobserved, not lost
    assert auto.statuses[-1].collisions == "unobserved" and not auto.st.latched


def test_a_run_that_expects_truth_and_gets_none_says_so():
    """--collisions truth (a simulated plant): no sim/truth for over truth_timeout_s (0.5 s) of the plant's states
    is reported, DEGRADED (no e-stop: the robot is not less safe for it); the truth coming back clears it."""
    f = _truthless("truth")  # 1 s of states, no truth at all
    last = f.statuses[-1]
    assert last.collisions == "lost" and "sim/truth:lost" in last.degraded and not f.st.latched
    assert "collisions not observed" in last.reason
    f.loop(1000, clearance=0.5)
    assert f.statuses[-1].collisions == "observed" and "sim/truth:lost" not in f.statuses[-1].degraded
    g = _truthless("auto", truth_until_ms=200)  # auto: seen, then lapsed for 0.8 s
    assert g.statuses[-1].collisions == "lost" and "sim/truth:lost" in g.statuses[-1].degraded
    h = _truthless("truth", truth_until_ms=10_000)  # every tick's truth: observed throughout
    assert all(s.collisions == "observed" for s in h.statuses[1:]) and not h.st.latched


# -- staleness -------------------------------------------------------------------------------

def test_stale_command_is_judged_on_the_run_clock_not_wall_time():
    f = Feed().up()
    for k in range(20):
        # Wall time runs 50x slower than the run clock: irrelevant, only stamps count.
        f.state(k * 5, wall_ms=k * 250 / 10)
        f.ev(Sample("cmd/wheels", cmd(k * 5), wall(k * 25)))
    assert not f.st.latched
    last_cmd = 19 * 5
    k = 20
    while not f.st.latched:
        f.state(k * 5, wall_ms=k * 25)
        k += 1
    t_latch = (k - 1) * 5
    assert t_latch == last_cmd + 105, "first state more than 0.1 s past the last command"
    assert "cmd/wheels" in f.st.latch_reason and "controller" in f.st.latch_reason
    assert "cmd/wheels:stale" in f.statuses[-1].degraded


def test_critical_input_never_seen_counts_from_the_first_state_after_the_grace():
    f = Feed().up()
    for k in range(25):  # the run clock is past the deadline, but a monitor that just joined waits
        f.state(k * 5, wall_ms=k)
    assert not f.st.latched
    f.state(125, wall_ms=1001)
    assert f.st.latched and "cmd/wheels" in f.st.latch_reason and "0.125 s old" in f.st.latch_reason


def test_optional_inputs_degrade_and_are_watched_only_once_seen():
    f = Feed().up()
    for k in range(200):  # 1 s: no reference, no ranges: neither is critical by default
        f.loop(k * 5)
    assert not f.st.latched and "plan/reference:stale" not in f.statuses[-1].degraded
    f.ev(Sample("plan/reference", ref(1000), wall(1000)))
    f.ev(Sample("sense/ranges", _ranges(1000), wall(1000)))
    for k in range(200, 300):
        f.loop(k * 5)
    assert not f.st.latched
    assert set(f.statuses[-1].degraded) == {"plan/reference:stale", "sense/ranges:stale"}
    assert f.statuses[-1].reason.startswith("staleness: plan/reference")


def test_reference_is_critical_when_its_producer_is():
    f = Feed(critical=("twin", "controller", "reference")).up()
    f.loop(0)
    f.ev(Sample("plan/reference", ref(0), wall(0)))
    k = 1
    while not f.st.latched:
        f.loop(k * 5)
        k += 1
    assert (k - 1) * 5 == 305 and "plan/reference" in f.st.latch_reason


def _ranges(t_ms):
    from schemas import Ranges

    return Ranges(stamp_ns=round(t_ms * MS), d_left=1.0, d_front=1.0, d_right=1.0)


def test_plant_silent_in_wall_time_latches_and_resends_keep_it_alive():
    f = Feed().up()
    f.loop(0)
    f.loop(5)
    for w in range(1, 40):  # the twin waits, re-sending the same tick every 0.25 s wall: alive
        if w % 5 == 0:
            f.state(5, wall_ms=5 + w * 50)
        f.ev(Tick(wall(5 + w * 50)))
    assert not f.st.latched
    last = f.st.state_wall_s
    f.ev(Tick(last + 0.999))
    assert not f.st.latched
    out = f.ev(Tick(last + 1.001))
    assert f.st.latched and out.estop.engaged and "state/plant" in out.estop.reason
    assert "wall" in out.estop.reason


def test_wall_clock_run_judges_the_plant_state_on_the_run_clock():
    p = MonitorParams().validate()
    s = initial_state(p)
    for a in ("twin", "controller"):
        s, _ = on_alive(s, a, True, p, 0.0)
    t0 = 1_700_000_000 * 10**9
    s, _ = step_state(s, msgspec.structs.replace(ps(0), stamp_ns=t0), p, 0.0, run_ns=t0)
    s, _ = on_key(s, "cmd/wheels", t0, p, 0.0, run_ns=t0)
    s, out = tick_wall(s, 0.09, p, run_ns=t0 + 90 * MS)
    assert not s.latched
    s, out = tick_wall(s, 0.24, p, run_ns=t0 + 240 * MS)
    assert not s.latched, "past the 0.1 s deadline, but within the wall slack (VM stalls)"
    s, out = tick_wall(s, 0.26, p, run_ns=t0 + 260 * MS)
    assert s.latched and out.estop.reason.startswith("staleness: state/plant")


def test_a_burst_of_states_ahead_of_the_commands_is_not_staleness():
    # Under backpressure the router hands over one publisher's backlog first: 30 states
    # (0.15 s of run clock) in one wall instant, then the commands that belong to them.
    f = Feed().up()
    for k in range(10):
        f.loop(k * 5)
    for k in range(10, 40):
        f.state(k * 5, wall_ms=50)
    assert not f.st.latched
    for k in range(10, 40):
        f.ev(Sample("cmd/wheels", cmd(k * 5), wall(51)))
    f.ev(Tick(wall(60)))
    assert not f.st.latched and f.estops == []
    assert "cmd/wheels:stale" not in f.statuses[-1].degraded


# -- liveliness --------------------------------------------------------------------------------

def test_token_vanishing_latches_at_once_naming_the_service():
    f = Feed().up()
    f.loop(0)
    out = f.alive("controller", False, wall_ms=1)
    assert out.estop.engaged and "controller" in out.estop.reason and "token vanished" in out.estop.reason
    assert "controller:lost" in out.status.degraded


def test_non_critical_tokens_do_not_matter():
    f = Feed().up()
    f.loop(0)
    f.alive("planner", True)
    f.alive("planner", False)
    assert not f.st.latched


def test_critical_service_never_seen_is_missing_after_the_grace():
    f = Feed()
    f.alive("twin")
    f.loop(0)
    f.ev(Tick(wall(999)))
    assert not f.st.latched
    f.loop(5, wall_ms=1001)
    assert f.st.latched and "controller not alive" in f.st.latch_reason


def test_no_plant_yet_means_nothing_is_judged():
    f = Feed()
    for w in range(0, 5000, 100):
        f.ev(Tick(wall(w)))
    assert not f.st.latched and f.estops == []
    assert f.statuses and all(not s.estop for s in f.statuses)


def test_finished_services_are_not_lost_and_a_finished_plant_stops_nothing():
    f = Feed().up()
    for k in range(10):
        f.loop(k * 5)
    f.ev(Diag("twin", "done", verified=True, wall_s=wall(50)))
    f.alive("twin", False, wall_ms=50)
    assert not f.st.latched
    f.alive("controller", False, wall_ms=51)  # end of run: the services are stopped
    f.ev(Tick(wall(5000)))
    assert not f.st.latched
    assert {"twin:done", "controller:lost"} <= set(f.statuses[-1].degraded)
    assert all(fd.action < Action.STOP for fd in evaluate(f.st, f.p))


def test_a_restarted_plant_is_judged_again():
    f = Feed().up()
    f.loop(0)
    f.ev(Diag("twin", "done", verified=True, wall_s=wall(1)))
    f.alive("twin", False, wall_ms=1)
    f.alive("twin", True, wall_ms=2)
    f.alive("twin", False, wall_ms=3)
    f.ev(Tick(wall(104)))
    assert f.st.latched and "twin" in f.st.latch_reason


def test_a_vanished_plant_waits_finish_grace_for_its_done_status():
    # The final "done" status can arrive just after the token's undeclaration.
    f = Feed().up()
    f.loop(0)
    f.alive("twin", False, wall_ms=10)
    f.ev(Tick(wall(60)))
    assert not f.st.latched and "twin:lost" in f.statuses[-1].degraded
    f.ev(Diag("twin", "done", verified=True, wall_s=wall(70)))
    f.ev(Tick(wall(500)))
    assert not f.st.latched and "twin:done" in f.statuses[-1].degraded
    # Without the status, the loss stops the robot once the grace is over.
    g = Feed().up()
    g.loop(0)
    g.alive("twin", False, wall_ms=10)
    g.ev(Tick(wall(109)))
    assert not g.st.latched
    out = g.ev(Tick(wall(111)))
    assert g.st.latched and out.estop.engaged and "twin" in out.estop.reason


def test_run_clock_restart_is_a_new_run_not_a_flood_of_duplicates():
    f = Feed(mode="observe").up()
    for k in range(400):
        f.loop(k * 5, 0.1)
    f.loop(0, 0.1, wall_ms=3000)
    assert f.st.clock_restarts == 1 and f.st.newest_state_ns == 0
    f.loop(5, 0.8, wall_ms=3005)
    assert f.st.theta.violations == 1 and f.st.theta.episode_ns == 5 * MS


# -- status cadence ------------------------------------------------------------------------------

def test_status_at_10hz_of_the_run_clock_and_on_change():
    f = Feed(mode="observe").up()
    n0 = len(f.statuses)
    for k in range(400):  # 2 s of run clock at 200 Hz, nothing changes
        f.loop(k * 5, 0.1, wall_ms=k * 0.5)  # wall time irrelevant
    stamps = [s.stamp_ns for s in f.statuses[n0:]]
    assert stamps == [k * 100 * MS for k in range(20)], "one status per 100 ms grid line of the run clock"
    f.loop(2000, 0.7)  # change: status at once (off the grid)
    f.loop(2005, 0.7)
    f.loop(2010, 0.1)  # change back
    assert [s.stamp_ns for s in f.statuses[-3:]] == [1900 * MS, 2000 * MS, 2010 * MS]


def test_wall_heartbeat_while_the_run_clock_stands_still():
    f = Feed(mode="observe").up()
    f.loop(0)
    n = len(f.statuses)
    for w in range(1, 60):  # 2.95 s of wall time, with re-sends keeping the plant alive
        f.state(0, wall_ms=w * 50)
        f.ev(Tick(wall(w * 50)))
    assert len(f.statuses) - n == 2 and all(s.stamp_ns == 0 for s in f.statuses[n:])


def test_every_status_carries_the_fields():
    f = Feed().up()
    f.loop(0, -0.2)
    s = f.statuses[-1]
    assert (s.theta_dot, s.a, s.mode, s.source, s.estop) == (-0.2, pytest.approx(A), "enforce", "state/plant", False)
    assert s.margin == pytest.approx(A - 0.2, abs=1e-12) and s.degraded == () and s.reason == ""
    assert core.make_status(f.st, f.p) == msgspec.structs.replace(s, seq=0)


# -- cushion estop: reading the monitor's answer ---------------------------------------------------

def _heard(*items):
    from services.monitor.estop_cli import _Watch

    w = _Watch()
    w.sent = EStop(stamp_ns=0, engaged=False, source="user")
    for m in items:
        (w.after.append if isinstance(m, SafetyStatus) else w.answers.append)(m)
    return w


def _status(estop, reason=""):
    return SafetyStatus(stamp_ns=0, theta_dot=0.0, a=A, margin=A, peak=0.0, estop=estop, reason=reason)


def _mon(engaged, reason):
    return EStop(stamp_ns=0, engaged=engaged, reason=reason, source="monitor")


def test_estop_cli_reads_the_monitors_answer():
    refusal = _mon(True, core.refusal_prefix("bob") + " (allowed: user); still latched: x")
    reassert = _mon(True, core.REASSERT_PREFIX + " plant reports no e-stop")
    assert _heard().verdict(False, "user") is None
    assert _heard(_status(True)).verdict(False, "user") is None, "an old status: no answer yet"
    assert _heard(reassert, _status(True), refusal).verdict(False, "bob") == ("refused", refusal.reason)
    assert _heard(reassert).verdict(False, "user") is None, "a re-assertion answers nothing"
    assert _heard(_mon(False, "reset by user"), _status(False)).verdict(False, "user") == ("agreed", "")
    kind, detail = _heard(_status(False), _mon(True, "theta_rate: ...")).verdict(False, "user")
    assert kind == "agreed" and "since latched again: theta_rate" in detail
    assert _heard(_mon(True, "liveliness: controller lost")).verdict(False, "user") == (
        "relatched", "liveliness: controller lost")
    assert _heard(_status(True, "engaged by user")).verdict(True, "user") == ("agreed", "engaged by user")
    assert _heard(_status(False)).verdict(True, "user") is None


def test_the_shipped_parameter_file_is_the_defaults():
    from services.runtime.config import DEPLOY_DIR

    assert load_params(MonitorParams, DEPLOY_DIR / "params" / "monitor.toml") == MonitorParams()


def test_state_copies_are_new_objects_and_check_their_fields():
    s0 = initial_state()
    s1 = core._evolve(s0, latched=True)
    assert s1.latched and not s0.latched and s1 == MonitorState(latched=True)
    with pytest.raises(TypeError, match="no field 'latchd'"):
        core._evolve(s0, latchd=True)


# -- the estimator's state (camera feedback) -------------------------------------------------

def est(t_ms: float, degraded: bool = False, reason: str = "") -> StateEstimate:
    return StateEstimate(stamp_ns=round(t_ms * MS), X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0), std=(0.001,) * 6,
                         pose_age_s=0.06, degraded=degraded, reason=reason)


def _camera_feed(**kw) -> Feed:
    p = MonitorParams(critical=("twin", "controller", "estimator"),
                      deadlines=core.Deadlines(state_estimate=0.1), **kw).validate()
    return Feed(p).up()


def test_degraded_estimate_is_reported_then_stops_only_past_the_limit():
    f = _camera_feed(max_degraded_s=2.0)
    for k in range(400):  # 2 s at 200 Hz, degraded from 0.5 s to 1.5 s (a 1 s occlusion)
        t = k * 5.0
        f.loop(t)
        f.ev(Sample("state/estimate", est(t, 500 <= t < 1500, "no camera pose"), wall(t)))
        if t == 1000:
            assert "state/estimate:degraded" in make_status_tags(f)
    assert not f.estops, "a 1 s degraded episode must not stop"
    assert any("estimate degraded at stamp_ns=500000000" in e for e in f.events)
    assert any("good again" in e and "after 1.000 s" in e for e in f.events)
    assert f.st.estimate_episodes == 1 and not f.st.estimate_degraded
    # Degraded for longer than the limit: the monitor stops the robot.
    for k in range(400, 1000):
        t = k * 5.0
        f.loop(t)
        f.ev(Sample("state/estimate", est(t, True, "no camera pose"), wall(t)))
    assert f.estops and f.estops[0].engaged and "estimate: degraded for 2.0" in f.estops[0].reason


def test_stale_estimate_is_critical_with_camera_feedback():
    f = _camera_feed()
    for k in range(100):
        t = k * 5.0
        f.loop(t)
        if t < 200:
            f.ev(Sample("state/estimate", est(t), wall(t)))
    assert f.estops and "state/estimate" in f.estops[0].reason and "estimator" in f.estops[0].reason


def make_status_tags(f: Feed) -> tuple[str, ...]:
    return core.make_status(f.st, f.p).degraded


# -- proofs: resets and "done" (the node verifies tags, the core applies the verdict) ---------------

def test_a_reset_without_a_valid_tag_is_refused_even_from_an_allowed_source_and_answered():
    f = _latched_feed()
    out = f.estop_msg(False, "user", "let me go", wall_ms=100, verified=False)
    assert f.st.latched and f.st.refused_resets == 1 and f.st.resets == 0
    assert out.estop.engaged and out.estop.reason.startswith(core.refusal_prefix("user"))
    assert "not authenticated" in out.estop.reason


def test_a_reset_naming_the_monitor_that_is_not_its_own_echo_is_refused():
    f = _latched_feed()
    for verified in (False, True):  # a forgery, or another key holder speaking for the monitor
        out = f.estop_msg(False, "monitor", "forged", wall_ms=100, verified=verified)
        assert f.st.latched and out.estop.engaged and "refused" in out.estop.reason
    assert f.st.refused_resets == 2


def test_a_done_that_is_not_authenticated_exempts_nothing():
    f = Feed().up()
    for k in range(10):
        f.loop(k * 5)
    out = f.ev(Diag("controller", "done", wall(50)))
    assert "not authenticated" in out.events[0] and "controller" not in f.st.finished
    f.alive("controller", False, wall_ms=51)
    assert f.st.latched and "controller" in f.st.latch_reason
    g = Feed().up()
    g.loop(0)
    g.ev(Diag("twin", "done", wall(1)))  # a forged plant "done" downgrades nothing
    g.alive("twin", False, wall_ms=1)
    g.ev(Tick(wall(200)))
    assert g.st.latched and "twin" in g.st.latch_reason


def test_an_authenticated_done_before_the_plants_end_exempts_nothing():
    f = Feed().up()
    f.loop(0)
    out = f.ev(Diag("controller", "done", wall(1), verified=True))
    assert "before the plant's end" in out.events[0]
    f.alive("controller", False, wall_ms=2)
    assert f.st.latched and "controller" in f.st.latch_reason


def test_a_plants_done_counts_once_its_states_up_to_its_stamp_are_seen_and_not_from_long_ago():
    f = Feed().up()
    f.loop(0)
    f.ev(Diag("twin", "done", wall(1), verified=True, stamp_ns=20 * MS))  # overtook its last states
    assert "twin" not in f.st.finished and f.st.pending_done == {"twin": 20 * MS}
    for k in range(1, 5):
        f.loop(k * 5)
    assert "twin" in f.st.finished and not f.st.pending_done
    g = Feed().up()
    for k in range(0, 1300, 20):  # 6 s of run clock, 0.1 s a state (within the monitor's stamp horizon)
        g.loop(k * 5)
    out = g.ev(Diag("twin", "done", wall(2), verified=True, stamp_ns=0))  # a genuine "done" played back
    assert "refused" in out.events[0] and "twin" not in g.st.finished
