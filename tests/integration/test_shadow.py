"""The shadow twin beside the robot, every service a process over a real router: `cushion run --plant robot` on the
shuttle path with a true load of 15 kg while the controller assumes 60; the simulated ODrive jams wheel 2 with 20 N
at 3.5 s. One run for every assertion: the residual shows the wrong load and the shadow explains it away, its load
estimate comes within ±10 kg, it reports it on control/load, the gain manager re-solves for the narrower interval
and the controller adopts the gains; |θ̇| ≤ a throughout; the jam is an e-stop by the monitor naming the residual,
within 0.5 s of the jam (measured: the jam's first sim/truth sample to the e-stop's stamp, both wall clock).

The run is secured (user/password + ACL, the default): the shadow's keys reach the recorder, and its load the gain
manager, under its own principal; the test reads the recording, so it needs no session of its own."""

import math

import pytest

from schemas import decode, type_for
from services.common.limits import A_SAFE
from services.recorder.mcap_writer import read_mcap
from services.run.cli import EXIT_ESTOP, parser, run
from services.runtime.config import DEPLOY_DIR

pytestmark = pytest.mark.integration

JAM = "stall:2:3.5:20"  # wheel 2 resisted by up to 20 N from 3.5 s after the robot was let go
TRUE_KG = 15.0
KEYS = ("state/plant", "state/shadow", "shadow/residual", "control/load", "control/gains", "sim/truth")


@pytest.fixture(scope="module")
def shadow_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shadow")
    text = (DEPLOY_DIR / "stacks" / "twin.toml").read_text()
    odrive = 'args = ["--can", "{can}", "--scenario", "{scenario}", "--load-kg", "{load_kg}"]'
    assert odrive in text
    text = text.replace(odrive, odrive[:-1] + f', "--fault", "{JAM}"]').replace('"../params/bridge.toml"',
                                                                              '"bridge.toml"')
    # The bridge's own deadlines on the encoder and heartbeat frames (50 and 300 ms) tripped under the load of six
    # agents on two cores (an encoder frame 55-80 ms late): widened here, since this test is about the shadow.
    bridge = (DEPLOY_DIR / "params" / "bridge.toml").read_text()
    bridge = bridge.replace("encoder_timeout_s = 0.05", "encoder_timeout_s = 0.25").replace(
        "heartbeat_timeout_s = 0.3 ", "heartbeat_timeout_s = 0.6 ")
    assert "encoder_timeout_s = 0.25" in bridge and "heartbeat_timeout_s = 0.6" in bridge
    (tmp / "bridge.toml").write_text(bridge)
    # Likewise the bridge's watch on the monitor (0.3 s): a 0.3 s stall of the monitor's process stopped the run
    # before the jam once in CI (the controller keeps its own 0.3 s watch).
    head, sep, tail = text.partition('name = "bridge"')
    watch = '{when = "enforce", args = ["--monitor-timeout", "0.3"]}'
    assert watch in tail
    text = head + sep + tail.replace(watch, watch.replace("0.3", "0.6"), 1)
    (tmp / "stack.toml").write_text(text)
    args = parser().parse_args(["--scenario", "shuttle", "--plant", "robot", "--load-kg", f"{TRUE_KG:g}",
                                "--stack", str(tmp / "stack.toml"), "--out", str(tmp / "run")])
    args.duration = 5.0
    code, s = run(args)
    got = {k: [] for k in KEYS}
    for m in read_mcap(tmp / "run" / "run.mcap"):
        rel = m.topic.split("/", 2)[2]
        if rel in got:
            got[rel].append(decode(type_for(rel), m.data))
    moving = next(st.stamp_ns for st in got["state/plant"] if math.hypot(*st.Xdot[:2]) > 0.01)
    jam = next(t.stamp_ns for t in got["sim/truth"] if t.stalled[1])
    return code, s, got, moving, jam


def test_the_shadow_learns_the_load_and_the_gains_are_re_solved(shadow_run):
    code, s, got, moving, jam = shadow_run
    assert s["security"]["mode"] == "usrpwd" and "shadow" in s["security"]["principals"], s["security"]
    assert got["state/shadow"] and s["rejected_by_service"].get("gains", 0) == 0
    res = [r for r in got["shadow/residual"] if r.stamp_ns < jam]
    assert len(res) > 50, len(got["shadow/residual"])
    # The residual through the assumed 60 kg shows the wrong load; a load in 0-75 kg explains it (the jam's bound is
    # 10 N).
    before = [r for r in res if r.valid and r.m_model == 60.0]
    peak_60 = max(max(map(abs, r.wheel_force)) for r in before)
    clean = max(r.unexplained_max for r in res if r.valid)
    after = [max(map(abs, r.wheel_force)) for r in res if r.valid and r.m_model != 60.0]
    # The estimate: within ±10 kg within 3 s of motion, and it stays there until the jam.
    near = next(r for r in res if r.updates >= 4 and abs(r.m_est - TRUE_KG) <= 10.0)
    final = res[-1]
    loads = got["control/load"]
    gains = [g.source for g in got["control/gains"]]
    print(f"residual through 60 kg: peak {peak_60:.1f} N; through the reported load: peak {max(after):.1f} N; "
          f"unexplained peak {clean:.2f} N; estimate within ±10 kg {(near.stamp_ns - moving) / 1e9:.2f} s after the "
          f"motion began ({near.m_est:.1f} kg), at the jam {final.m_est:.1f} ± {final.m_std:.1f} kg; control/load "
          f"{[(round(x.m, 1), round(x.m_min, 1), round(x.m_max, 1)) for x in loads]}; gains {gains}; "
          f"max |θ̇| {s['max_abs_theta_dot']:.3f} rad/s")
    assert peak_60 > 20.0 and clean < 5.0
    assert (near.stamp_ns - moving) / 1e9 <= 3.0
    assert all(abs(r.m_est - TRUE_KG) <= 10.0 for r in res if r.stamp_ns >= near.stamp_ns)
    assert loads and abs(loads[0].m - TRUE_KG) <= 10.0 and loads[0].m_min <= TRUE_KG <= loads[0].m_max
    assert gains[0] == "lmi:0-75kg" and len(gains) >= 2 and gains[-1] != gains[0]
    assert any(e.startswith(f"gains from {gains[-1]} at") for e in s["events"]["controller"]), s["events"]["controller"]
    # |θ̇| ≤ a throughout, the jam included (the plant's states, and the simulator's truth).
    assert s["max_abs_theta_dot"] < A_SAFE
    assert max(abs(t.Xdot[2]) for t in got["sim/truth"]) < A_SAFE


def test_a_jammed_wheel_is_an_estop_naming_the_residual_within_half_a_second(shadow_run):
    code, s, got, moving, jam = shadow_run
    assert code == EXIT_ESTOP and not s["failures"], (s["failures"], s["safety"]["estops"])
    first = next(e for e in s["safety"]["estops"] if e["engaged"])
    assert first["source"] == "monitor" and first["reason"].startswith("residual: wheel 2 unexplained force"), first
    delay = first["stamp_s"] - jam / 1e9
    print(f"jam -> e-stop {delay:.3f} s: {first['reason']}")
    assert 0.0 < delay <= 0.5
