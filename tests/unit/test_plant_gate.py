"""The plant gate's contract, held against every plant that asks the gate.

One set of cases, parametrised over adapters: the twin (`twin.plant.PlantCore`) and the
in-process simulators (`services.sim.plant.plant_step`, what `services.sim.batch` and
`services.sim.worldsim` call every tick). A motor bridge adds its adapter to `ADAPTERS`: it
only has to take commands and e-stops, step one control period and report the gate's answer
and its rim speeds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.gate import RESET_SOURCES, Command, GateParams, GateReport, PlantGate
from services.common.model import CONTROL_HZ, PHYSICS_HZ, PlantParams, wheel_speeds
from services.runtime.config import DEPLOY_DIR, load_params
from services.sim.plant import plant_step
from twin.plant import PlantCore, TwinParams

DT_NS = 1_000_000_000 // CONTROL_HZ
X0 = np.zeros(3)
XDOT0 = np.array([0.5, 0.0, 0.0])


class TwinAdapter:
    """The gate as the twin uses it: through PlantCore (the core holds the latch and the hold timer)."""

    def __init__(self, gate: GateParams, Xdot0: np.ndarray) -> None:
        p = TwinParams(f_max=gate.f_max, cmd_timeout_s=gate.cmd_timeout_s, estop_stop_s=gate.estop_stop_s,
                       hold_after_s=gate.hold_after_s, brake_c=gate.brake_c)
        self.core = PlantCore(p, X0, Xdot0)

    @property
    def t_ns(self) -> int:
        return self.core.t_ns

    @property
    def Xdot(self) -> np.ndarray:
        return self.core.Xdot

    def rim_speeds(self) -> np.ndarray:
        return wheel_speeds(float(self.core.X[2]), self.core.Xdot, self.core.params.plant().l)

    def command(self, u, mode: str = "track", stamp_ns: int | None = None) -> None:
        self.core.command(self.t_ns if stamp_ns is None else stamp_ns, u, mode)

    def estop(self, engaged: bool, source: str, authentic: bool = True) -> bool:
        return self.core.set_estop(engaged, source, authentic)

    def step(self) -> GateReport:
        return self.core.step()


class SimAdapter:
    """The gate as the in-process simulators use it: plant_step, the caller holding the gate's inputs."""

    def __init__(self, gate: GateParams, Xdot0: np.ndarray) -> None:
        self.gate = PlantGate(gate)
        self.plant = PlantParams(f_max=gate.f_max)
        self.X, self.Xdot = X0.copy(), np.array(Xdot0, dtype=float)
        self.t_ns = 0
        self.cmd: Command | None = None
        self.estop_since_ns: int | None = None
        self.zero_since_ns: int | None = None

    def rim_speeds(self) -> np.ndarray:
        return wheel_speeds(float(self.X[2]), self.Xdot, self.plant.l)

    def command(self, u, mode: str = "track", stamp_ns: int | None = None) -> None:
        self.cmd = Command(self.t_ns if stamp_ns is None else stamp_ns, np.asarray(u, dtype=float), mode)

    def estop(self, engaged: bool, source: str, authentic: bool = True) -> bool:
        self.estop_since_ns, obeyed = self.gate.estop(self.t_ns, self.estop_since_ns, engaged, source, authentic)
        return obeyed

    def step(self) -> GateReport:
        rep, self.X, self.Xdot = plant_step(self.gate, self.plant, self.t_ns, self.X, self.Xdot, self.cmd,
                                            DT_NS / 1e9, PHYSICS_HZ // CONTROL_HZ,
                                            estop_since_ns=self.estop_since_ns, zero_since_ns=self.zero_since_ns)
        self.zero_since_ns = rep.zero_since_ns
        self.t_ns += DT_NS
        return rep


ADAPTERS = {"twin": TwinAdapter, "sim": SimAdapter}

#: The contract cases below are written for a gate that gives zero force for 0.5 s before it holds,
#: with a 60 N·s/m brake, so that each rule is seen on its own; the defaults (hold at once, a harder
#: brake: the stopping-distance budget) are tested by name at the end.
CASE_GATE = {"hold_after_s": 0.5, "brake_c": 60.0}


@pytest.fixture(params=sorted(ADAPTERS))
def make(request):
    def build(Xdot0=XDOT0, **gate):
        return ADAPTERS[request.param](GateParams(**(CASE_GATE | gate)), np.asarray(Xdot0, dtype=float))
    return build


def test_fresh_track_command_passes_through(make):
    p = make()
    p.command([10.0, -5.0, 2.0])
    rep = p.step()
    np.testing.assert_array_equal(rep.u_applied, [10.0, -5.0, 2.0])
    assert not (rep.saturated or rep.cmd_stale or rep.estop or rep.holding)


def test_fresh_track_command_is_saturated_per_wheel_and_reported(make):
    p = make(f_max=100.0)
    p.command([250.0, -30.0, -400.0])
    rep = p.step()
    assert rep.saturated and not rep.cmd_stale
    np.testing.assert_array_equal(rep.u_applied, [100.0, -30.0, -100.0])


def test_watchdog_command_is_fresh_until_its_deadline_then_zero(make):
    p = make(cmd_timeout_s=0.05)
    p.command([20.0, 20.0, 20.0])
    reps = [p.step() for _ in range(20)]
    # ticks at 0, 5, ..., 50 ms obey (age <= 50 ms); from 55 ms the force is zero
    assert [not r.cmd_stale for r in reps] == [True] * 11 + [False] * 9
    assert all(not r.u_applied.any() for r in reps[11:])


def test_a_command_stamped_in_the_future_or_none_at_all_is_stale(make):
    p = make()
    assert p.step().cmd_stale
    p.command([5.0, 5.0, 5.0], stamp_ns=p.t_ns + DT_NS)
    rep = p.step()
    assert rep.cmd_stale and not rep.u_applied.any()


def test_stale_command_gives_zero_force_then_holds(make):
    p = make(hold_after_s=0.5, Xdot0=[0.5, -0.3, 0.4])
    p.command([20.0, 20.0, 20.0])
    p.step()
    reps = []
    for _ in range(400):
        w = p.rim_speeds()
        reps.append((p.step(), w))
    stale_from = next(i for i, (r, _) in enumerate(reps) if r.cmd_stale)
    zero = reps[stale_from:stale_from + 100]
    assert all(r.cmd_stale and not r.holding and not r.u_applied.any() for r, _ in zero), "0.5 s of zero force"
    held = reps[stale_from + 100:]
    assert held and all(r.holding and r.cmd_stale for r, _ in held)
    for r, w in held:
        np.testing.assert_allclose(r.u_applied, -60.0 * w, rtol=0, atol=1e-12)  # f = −brake_c · w
    p.command([1.0, 2.0, 3.0])
    rep = p.step()
    assert not rep.holding and not rep.cmd_stale, "a fresh command ends the hold at once"
    np.testing.assert_array_equal(rep.u_applied, [1.0, 2.0, 3.0])


def test_hold_after_inf_never_holds(make):
    p = make(hold_after_s=math.inf)
    reps = [p.step() for _ in range(400)]
    assert all(r.cmd_stale and not r.holding and not r.u_applied.any() for r in reps)
    np.testing.assert_allclose(p.Xdot, XDOT0, atol=1e-12)  # the frictionless plant coasts


def test_hold_brake_never_increases_theta_dot_and_brings_the_plant_to_rest(make):
    p = make(hold_after_s=0.5, Xdot0=[0.5, -0.3, 0.4])
    speeds = [p.Xdot.copy()]
    for _ in range(6 * CONTROL_HZ):
        w = p.rim_speeds()
        rep = p.step()
        assert np.all(rep.u_applied * w <= 1e-12), "every wheel only brakes"
        speeds.append(p.Xdot.copy())
    thd = np.abs(np.array(speeds)[:, 2])
    assert np.all(np.diff(thd) <= 1e-12), "|θ̇| never grows"
    assert np.linalg.norm(p.Xdot[:2]) < 1e-3 and abs(p.Xdot[2]) < 1e-6


def test_hold_brake_is_clipped_to_f_max_and_reported(make):
    p = make(hold_after_s=0.005, brake_c=1000.0, f_max=100.0, Xdot0=[2.0, 0.0, 0.0])
    p.step()
    rep = p.step()
    assert rep.holding and rep.saturated
    assert np.max(np.abs(rep.u_applied)) == 100.0


def test_estop_obeys_only_braking_stop_commands_within_the_window(make):
    p = make(estop_stop_s=0.02)
    assert p.estop(True, "controller"), "anyone may engage"
    p.command([5.0, 5.0, 5.0], mode="track")
    rep = p.step()
    assert rep.estop and not rep.u_applied.any(), "a tracking command is not obeyed under e-stop"
    for _ in range(4):  # t = 5..20 ms: within the 20 ms window
        u = np.array([5.0, 5.0, 5.0])
        p.command(u, mode="stop_estop")
        w = p.rim_speeds()
        rep = p.step()
        assert rep.estop and not rep.cmd_stale
        # per wheel: obeyed where it brakes (f·w < 0), else the hold brake −brake_c · w
        np.testing.assert_allclose(rep.u_applied, np.where(u * w < 0, u, -60.0 * w), rtol=0, atol=1e-12)
        assert rep.u_applied.any() and np.all(rep.u_applied * w <= 1e-12)
    p.command([5.0, 5.0, 5.0], mode="stop_estop")
    rep = p.step()
    assert rep.estop and not rep.u_applied.any(), "after estop_stop_s: zero force whatever arrives"


def test_estop_past_its_window_gives_zero_force_then_holds(make):
    p = make(estop_stop_s=0.0, hold_after_s=0.05)
    p.estop(True, "monitor")
    reps = []
    for _ in range(30):
        p.command([5.0, 5.0, 5.0], mode="stop_estop")
        reps.append(p.step())
    assert all(r.estop and not r.cmd_stale for r in reps)
    assert all(not r.holding and not r.u_applied.any() for r in reps[1:11]), "zero force for hold_after_s"
    assert all(r.holding for r in reps[11:]) and reps[-1].u_applied.any()


def test_estop_is_latched_engaging_again_does_not_restart_the_window(make):
    p = make(estop_stop_s=0.02)
    p.estop(True, "user")
    for _ in range(5):
        p.step()
    assert p.estop(True, "user")
    p.command([5.0, 5.0, 5.0], mode="stop_estop")
    assert not p.step().u_applied.any()


@pytest.mark.parametrize("source", ["controller", "twin", "", "USER"])
def test_reset_from_a_source_not_allowed_is_refused(make, source):
    p = make()
    p.estop(True, "user")
    assert p.estop(False, source) is False
    p.command([5.0, 5.0, 5.0])
    rep = p.step()
    assert rep.estop and not rep.u_applied.any(), "still engaged"


@pytest.mark.parametrize("source", RESET_SOURCES)
def test_reset_from_an_allowed_source_restores_command_following(make, source):
    p = make()
    p.estop(True, "controller")
    p.step()
    assert p.estop(False, source) is True
    p.command([5.0, 5.0, 5.0])
    rep = p.step()
    assert not rep.estop
    np.testing.assert_array_equal(rep.u_applied, [5.0, 5.0, 5.0])


@pytest.mark.parametrize("source", RESET_SOURCES)
def test_reset_from_an_allowed_source_without_a_valid_authenticator_is_refused(make, source):
    p = make()
    p.estop(True, "user")
    assert p.estop(False, source, authentic=False) is False, "a name proves nothing: any session may claim it"
    p.command([5.0, 5.0, 5.0])
    rep = p.step()
    assert rep.estop and not rep.u_applied.any(), "still engaged"
    assert PlantGate().may_reset(source, authentic=True) and not PlantGate().may_reset(source)


# -- the gate's parameters and who uses it ---------------------------------------------------------------
def test_twin_params_derive_the_gate_params_and_the_twin_file_gives_the_defaults():
    assert load_params(TwinParams, DEPLOY_DIR / "params" / "twin.toml").gate() == GateParams()
    p = TwinParams(f_max=90.0, cmd_timeout_s=0.1, estop_stop_s=1.0, hold_after_s=2.0, brake_c=7.0)
    assert p.gate() == GateParams(f_max=90.0, cmd_timeout_s=0.1, estop_stop_s=1.0, hold_after_s=2.0, brake_c=7.0)
    assert PlantCore(p, X0, XDOT0).gate.params == p.gate()
    assert GateParams().reset_sources == ("user", "monitor")


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"f_max": 0.0}, "f_max"),
        ({"f_max": math.nan}, "f_max"),
        ({"cmd_timeout_s": 0.0}, "cmd_timeout_s"),
        ({"estop_stop_s": -1.0}, "estop_stop_s"),
        ({"hold_after_s": -0.1}, "hold_after_s"),
        ({"brake_c": 0.0}, "brake_c"),
        ({"reset_sources": ("user", "")}, "reset_sources"),
    ],
)
def test_bad_gate_params_are_refused(kw, needle):
    with pytest.raises(ValueError, match=needle):
        GateParams(**kw).validate()
    with pytest.raises(ValueError, match=needle):
        PlantGate(GateParams(**kw))


def test_unlimited_force_is_allowed_for_the_batch_simulator():
    rep = PlantGate(GateParams(f_max=math.inf)).force(0, Command(0, np.array([1e9, 0.0, 0.0])), np.zeros(3))
    assert not rep.saturated and rep.u_applied[0] == 1e9


def test_rim_speeds_are_read_only_when_the_gate_brakes():
    gate = PlantGate(GateParams(**CASE_GATE))

    def w():
        raise AssertionError("rim speeds read on the fresh-command path")

    assert not gate.force(0, Command(0, np.ones(3)), w).cmd_stale
    assert not gate.force(0, None, w).u_applied.any(), "zero force needs no rim speeds either"


@pytest.mark.parametrize(("module", "fn"), [("services.sim.batch", "plant_step"),
                                             ("services.sim.worldsim", "plant_step_f")])
def test_the_simulators_ask_the_gate_every_tick(module, fn, monkeypatch):
    import importlib

    from services.sim import plant as sim_plant

    mod = importlib.import_module(module)
    calls = []
    real = getattr(sim_plant, fn)

    def spy(*args, **kw):
        calls.append(args[2])  # t_ns
        return real(*args, **kw)

    monkeypatch.setattr(mod, fn, spy)
    if module.endswith("batch"):
        r = mod.simulate("eq28", "paper-safe", t_end=0.05)
    else:
        from twin.scenario import Scenario

        free = Scenario("free", (12.0, 10.0), (3.0, 3.0, 0.0), (8.0, 6.0), (), time_limit=0.05)
        r = mod.simulate_world(free, "fuzzy")
    assert calls == [round(t * 1e9) for t in r.t]


def test_by_default_the_gate_holds_at_once_when_the_command_goes_stale(make):
    """No coasting after a lost controller: the first tick past the watchdog already brakes."""
    p = make(Xdot0=[0.5, 0.0, 0.0], **{k: getattr(GateParams(), k) for k in CASE_GATE})
    p.command([0.0, 0.0, 0.0])
    reps = []
    for _ in range(12):
        w = p.rim_speeds()
        reps.append((p.step(), w))
    fresh = [r for r, _ in reps if not r.cmd_stale]
    assert len(fresh) == 11 and all(not r.holding for r in fresh)
    r, w = reps[11]
    assert r.cmd_stale and r.holding
    np.testing.assert_allclose(r.u_applied, -GateParams().brake_c * w, rtol=0, atol=1e-12)


def test_hold_after_s_accepts_inf_and_refuses_nan():
    assert GateParams(hold_after_s=math.inf).validate().hold_after_s == math.inf
    with pytest.raises(ValueError, match="hold_after_s"):
        GateParams(hold_after_s=math.nan).validate()
