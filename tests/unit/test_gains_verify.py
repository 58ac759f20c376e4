"""The certificate on the wire and the receivers' re-check (services/gains/verify.py), the controller's
refusal path and the monitor's GainsRule.

A genuine set (gain manager -> message -> bytes -> message -> check) is accepted; each kind of tampering
is refused with its reason: wrong gains, W not positive definite, a bound above a, an interval that does
not cover m_nom or the loads, a narrower reference class, too little decay, no certificate, NaN. The two
forgeries measured before the check existed (Kp = −1e6, Kd = −1e-3 claiming a bound of 0.1 rad/s; and
Kp = Kd = −1e-9) are refused as they were sent, and with the genuine certificate attached.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from schemas import EStop, Gains, Load, PlantState, SchemaError, decode, encode
from services.common.limits import A_SAFE
from services.gains.node import gains_message
from services.gains.synthesizer import GainSynthesizer
from services.gains.verify import GainRequirements, certificate_from_message, check_gains
from services.monitor import core as mon
from services.monitor.core import Action, MonitorParams, Running, Sample

REQ = GainRequirements().validate()


@pytest.fixture(scope="module")
def synth() -> GainSynthesizer:
    return GainSynthesizer()


@pytest.fixture(scope="module")
def genuine(synth) -> Gains:
    """The gain manager's start-up message (loads 0-75 kg), through its bytes."""
    return decode(Gains, encode(gains_message(synth.solve(), "certified for 0-75 kg")))


@pytest.fixture(scope="module")
def narrow(synth) -> Gains:
    """The re-solve after a load report of 15 kg (band ±10 kg)."""
    return decode(Gains, encode(gains_message(synth.solve(load_range=(5.0, 25.0)), "certified for 5-25 kg")))


def _axis(msg: Gains, axis: str = "theta", **kw) -> Gains:
    c = msg.certificate
    axes = tuple(msgspec.structs.replace(a, **kw) if a.axis == axis else a for a in c.axes)
    return msgspec.structs.replace(msg, certificate=msgspec.structs.replace(c, axes=axes))


def _cert(msg: Gains, **kw) -> Gains:
    return msgspec.structs.replace(msg, certificate=msgspec.structs.replace(msg.certificate, **kw))


def _refused(msg: Gains, match: str, req: GainRequirements = REQ) -> list[str]:
    # Through the bytes: what a receiver decodes is what it checks.
    failures = check_gains(decode(Gains, encode(msg)), req)
    assert failures, "the tampered set passed"
    assert any(match in f for f in failures), failures
    return failures


def test_a_genuine_set_round_trips_and_checks(genuine, narrow):
    assert genuine.certificate is not None and len(encode(genuine)) < 4096
    assert check_gains(genuine, REQ) == []
    assert check_gains(narrow, REQ.for_loads((15.0, 15.0))) == []
    cert = certificate_from_message(genuine, REQ.plant)
    assert cert.theta_rate_bound == genuine.certified_bound <= A_SAFE
    assert tuple(cert.gains.kp) == genuine.kp
    np.testing.assert_array_equal(cert.axes["theta"].W, np.array(genuine.certificate.axes[2].W))


def test_the_narrow_set_does_not_cover_the_full_load_range(narrow):
    _refused(narrow, "not covering 0-75 kg")
    _refused(narrow, "does not cover", REQ.for_loads((40.0, 40.0)))


def test_wrong_gains_are_refused(genuine):
    kp = (genuine.kp[0], genuine.kp[1], genuine.kp[2] * 2)
    _refused(msgspec.structs.replace(genuine, kp=kp), "published gains differ from the certified ones")
    # Consistent forgery: the axis claims the new gains too; the LMIs no longer hold for them.
    forged = _axis(msgspec.structs.replace(genuine, kp=kp), kp=kp[2])
    _refused(forged, "theta: ")


def test_w_not_positive_definite_is_refused(genuine):
    _refused(_axis(genuine, W=((1e-3, 2e-3), (2e-3, 1e-3))), "not positive definite")
    _refused(_axis(genuine, W=((-1e-3, 0.0), (0.0, 1e-3))), "not positive definite")
    _refused(_axis(genuine, axis="x", W=((1e-3, 1e-4), (0.0, 1e-3))), "not symmetric")


def test_a_bound_above_a_is_refused(genuine):
    _refused(msgspec.structs.replace(genuine, certified_bound=0.6), "differs from a_plan")
    # A certificate "for" a larger a: the receiver's own a decides.
    _refused(msgspec.structs.replace(genuine, a=1.0), "above our a")
    big = 4 * np.array(genuine.certificate.axes[2].W)
    _refused(_axis(genuine, W=tuple(map(tuple, big.tolist())), y_req=1.0), "exceeds a")


def test_an_interval_not_covering_m_nom_or_the_loads_is_refused(genuine):
    _refused(_cert(genuine, m_nom=40.0), "nominal load m_nom = 40 kg")
    _refused(genuine, "not covering", REQ.for_loads((0.0, 90.0)))
    _refused(_axis(genuine, b_min=1.0), "mismatch interval")
    # A controller with another nominal load is not what these gains were proven for.
    _refused(genuine, "m_nom = 60 kg, ours is 30 kg", GainRequirements(m_nom=30.0))


def test_a_narrower_class_or_too_little_decay_is_refused(genuine):
    _refused(msgspec.structs.replace(genuine, alpha_plan=0.1), "alpha_plan = 0.1")
    _refused(_cert(genuine, acc_plan=0.0), "acc_plan")
    _refused(_axis(genuine, alpha=0.01), "decay rate 0.01")
    _refused(_cert(genuine, f_max=None), "f_max")
    _refused(_cert(genuine, control_hz=20), "20 Hz")


def test_no_certificate_and_the_measured_forgeries_are_refused(genuine):
    big = Gains(stamp_ns=0, kp=(-1e6,) * 3, kd=(-1e-3,) * 3, a=A_SAFE, certified_bound=0.1, a_plan=0.0,
                alpha_plan=0.0, source="forged")
    tiny = Gains(stamp_ns=0, kp=(-1e-9,) * 3, kd=(-1e-9,) * 3, a=A_SAFE, source="forged")
    for forged in (big, tiny):
        _refused(forged, "no certificate")
        # The genuine certificate stapled on: the gains differ from it, and its LMIs fail for them.
        stapled = msgspec.structs.replace(genuine, kp=forged.kp, kd=forged.kd, source="forged")
        _refused(stapled, "published gains differ")
        consistent = stapled
        for axis, kp, kd in zip(("x", "y", "theta"), forged.kp, forged.kd, strict=True):
            consistent = _axis(consistent, axis, kp=kp, kd=kd)
        _refused(consistent, "LMI")


def test_nan_never_reaches_the_check_and_fails_it_if_it_did(genuine):
    data = encode(genuine).replace(b'"kp":[', b'"kp":[NaN,', 1)
    with pytest.raises(SchemaError):
        decode(Gains, data)
    with pytest.raises(SchemaError):  # and a sender cannot put it on the wire
        encode(_axis(genuine, W=((float("nan"), 0.0), (0.0, 1.0))))
    # An overflow inside the check (hostile magnitudes within the schema's bounds) yields NaN: it fails.
    huge = _axis(msgspec.structs.replace(genuine, kp=(*genuine.kp[:2], -1e9), kd=(*genuine.kd[:2], -1e9)),
                 W=((1e-300, 0.0), (0.0, 1e9)), kp=-1e9, kd=-1e9)
    failures = check_gains(huge, REQ)
    assert failures and not any("published gains differ" in f for f in failures), failures


def test_presets_are_uncertified_on_the_wire():
    from services.common.gains import PAPER_SAFE

    msg = Gains(stamp_ns=0, kp=PAPER_SAFE.kp, kd=PAPER_SAFE.kd, a=A_SAFE, source="paper-safe")
    assert check_gains(msg, REQ) == ["no certificate (an uncertified gain set)"]


def test_requirements_validate():
    with pytest.raises(ValueError, match="load range"):
        GainRequirements(loads=(50.0, 10.0)).validate()
    with pytest.raises(ValueError, match="a_plan"):
        GainRequirements(a=0.3).validate()


_NO_CVXPY = """
import sys
sys.modules["cvxpy"] = None
import services.gains.verify, services.monitor.core, services.controller.node
assert sys.modules["cvxpy"] is None
assert "services.gains.sdp" not in sys.modules and "services.gains.synthesizer" not in sys.modules
"""


def test_the_receivers_check_without_cvxpy():
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(root), os.environ.get("PYTHONPATH"))))}
    r = subprocess.run([sys.executable, "-c", _NO_CVXPY], capture_output=True, cwd=root, env=env, timeout=120,
                       check=False)
    assert r.returncode == 0, r.stderr.decode()


# ----------------------------------------------------------------------------- the controller node


class FakeNode:
    """The parts of services.runtime.bus.Node the controller node uses here."""

    def __init__(self, answers=()):
        self.extra: dict[str, float] = {}
        self.rejected: dict[str, int] = {}
        self.events: list[str] = []
        self.answers = list(answers)

    def publisher(self, rel):
        return self

    def subscribe(self, rel, cb, tp=None):
        pass

    def reject(self, rel, reason):
        self.rejected[rel] = self.rejected.get(rel, 0) + 1
        self.events.append(reason)

    def event(self, text, level=0):
        self.events.append(text)

    def publish_status(self):
        pass

    def get(self, rel, tp=None, timeout=1.0, wait=False):
        return list(self.answers)


def _controller(answers=()):
    from services.controller import core as ctl
    from services.controller.node import ControllerNode

    node = FakeNode(answers)
    return node, ControllerNode(node, ctl.ControllerParams(), "sim", 1.0, follow_gains=False)


def _offer(c, msg: Gains, t_ns: int) -> None:
    """What the node does with a received set: screen it (its thread), adopt it at the next tick if certified."""
    if c.screen(msg):
        c.adopt(c.pending_gains, t_ns)
        c.pending_gains = None


def test_the_controller_refuses_uncertified_gains_and_keeps_its_own(genuine, narrow):
    node, c = _controller()
    _offer(c, genuine, 0)
    assert c.state.gains.kp == genuine.kp and node.extra["gains_received"] == 1.0
    forged = msgspec.structs.replace(genuine, kp=(-1e6,) * 3, kd=(-1e-3,) * 3, source="forged")
    for _ in range(3):
        _offer(c, forged, 5_000_000)
    assert c.state.gains.kp == genuine.kp, "the previous good gains stay"
    assert node.extra["gains_refused"] == 3 and node.rejected["control/gains"] == 3
    assert "keeping 'lmi:0-75kg'" in node.events[-1] and "published gains differ" in node.events[-1]
    assert node.extra["gain_kp_theta"] == genuine.kp[2]
    # The narrow set covers a reported 15 kg, not the full range it was told before.
    _offer(c, narrow, 10_000_000)
    assert c.state.gains.kp == genuine.kp and node.extra["gains_refused"] == 4
    c.on_load(Load(stamp_ns=1, m=15.0))
    _offer(c, narrow, 15_000_000)
    assert c.state.gains.kp == narrow.kp and node.extra["gain_switches"] == 2


def test_the_controller_does_not_start_on_uncertified_latched_gains(genuine):
    forged = Gains(stamp_ns=0, kp=(-1e-9,) * 3, kd=(-1e-9,) * 3, a=A_SAFE, source="forged")
    node, c = _controller([forged])
    assert c.first_gains(0.3) is None
    assert node.extra["gains_refused"] == 1, "counted once, however often it is answered"
    node, c = _controller([genuine, forged])
    assert c.first_gains(5.0) == genuine


# ----------------------------------------------------------------------------- the monitor's GainsRule


def _feed(p: MonitorParams, *events):
    st, outs = mon.initial_state(p), []
    for ev in events:
        st, out = mon.step(st, ev, p)
        outs.append(out)
    return st, outs


def _tags(st, p):
    return {f.tag: f.action for f in mon.evaluate(st, p)}


def test_the_monitor_reports_an_uncertified_offer_and_stops_only_when_the_controller_runs_it(genuine):
    p = MonitorParams(critical=()).validate()
    forged = Gains(stamp_ns=0, kp=(-1e6,) * 3, kd=(-1e-3,) * 3, a=A_SAFE, certified_bound=0.1, source="forged")
    st, outs = _feed(p, Sample("state/plant", PlantState(stamp_ns=0, X=(0.0,) * 3, Xdot=(0.0,) * 3), 1.0),
                     Sample("control/gains", genuine, 1.0), Running(genuine.kp, genuine.kd, True, 1.0))
    assert _tags(st, p) == {} and st.gains.certified
    st, out = mon.step(st, Sample("control/gains", forged, 1.1), p)
    assert _tags(st, p) == {"control/gains:uncertified": Action.DEGRADED}
    assert out.status is not None and "control/gains:uncertified" in out.status.degraded
    assert "no certificate" in out.status.reason and out.estop is None and not st.latched
    assert st.gains.refused == 1
    # The controller says it runs the forged set: a protective stop (enforce latches the e-stop).
    st, out = mon.step(st, Running(forged.kp, forged.kd, True, 1.2), p)
    assert _tags(st, p)["controller:uncertified_gains"] == Action.STOP
    assert isinstance(out.estop, EStop) and out.estop.engaged and "uncertified gains from forged" in out.estop.reason
    # A set it never saw: reported, not stopped on (its message may still be queued).
    st2, _ = _feed(p, Running((-1.0,) * 3, (-1.0,) * 3, True, 1.0))
    assert _tags(st2, p) == {"controller:unverified_gains": Action.DEGRADED}
    # A preset (not received) is not judged; a certified set again clears the offer finding.
    st3, _ = _feed(p, Sample("control/gains", forged, 1.0), Sample("control/gains", genuine, 1.1),
                   Running(forged.kp, forged.kd, False, 1.2))
    assert _tags(st3, p) == {}


def test_the_monitor_observe_mode_reports_without_an_estop(genuine):
    p = MonitorParams(critical=(), mode="observe").validate()
    forged = msgspec.structs.replace(genuine, kp=(-1e-9,) * 3, kd=(-1e-9,) * 3, source="forged")
    st, outs = _feed(p, Sample("control/gains", forged, 1.0), Running(forged.kp, forged.kd, True, 1.1))
    assert _tags(st, p)["controller:uncertified_gains"] == Action.STOP
    assert all(o.estop is None for o in outs) and not st.latched


def test_the_monitor_follows_load_reports(narrow):
    p = MonitorParams(critical=()).validate()
    st, _ = _feed(p, Sample("control/gains", narrow, 1.0))
    assert _tags(st, p) == {"control/gains:uncertified": Action.DEGRADED}
    st, _ = _feed(p, Sample("control/load", Load(stamp_ns=1, m=15.0), 1.0), Sample("control/gains", narrow, 1.1))
    assert _tags(st, p) == {}
