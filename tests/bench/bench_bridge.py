"""Benchmark: the motor bridge's cost against its baselines, side by side in one run.

1. Per control period, in process: the bridge core's tick (three Get_Encoder_Estimates frames decoded in, a
   heartbeat round every 20 ticks, one wheel-force command, `BridgeCore.step`: odometry, axis checks, the plant
   gate, three Set_Input_Torque frames out) against the plant twin's tick (`twin.plant.PlantCore`: the same gate
   and eq. (1) by RK4 at physics rate). Ratio: bridge / twin median.
2. Round trips between two processes on this machine: a CAN frame over the loopback CAN link
   (`services.runtime.canlink`: an RTR Get_Encoder_Estimates to a simulated ODrive, `twin.odrive_sim`, in a child
   process that hosts the link, and its reply) against a zenoh put -> subscribe hop there and back over a
   loopback router (a WheelForces payload to an echo process, which puts it back on a second key). Ratio: CAN /
   zenoh median.

Medians and p99 in µs. `python -m tests.bench bridge [--json] [--ticks N] [--trips N]`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

MS = 1_000_000

CAN_PEER = r"""
import sys
import can
import numpy as np
from services.runtime.canlink import LoopbackBus
from twin.odrive_sim import ODriveSim, ODriveSimParams

bus = LoopbackBus(sys.argv[1])
assert bus.is_hub
sim = ODriveSim(ODriveSimParams(), np.zeros(3), np.zeros(3))
print("ready", flush=True)
while True:
    m = bus.recv(5.0)
    if m is None or m.arbitration_id == 0x7FF:
        break
    for f in sim.on_frame(m.arbitration_id, bytes(m.data), m.is_remote_frame):
        bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False))
bus.shutdown()
"""

ZENOH_PEER = r"""
import sys, threading
import zenoh

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", f'["{sys.argv[1]}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
done = threading.Event()
with zenoh.open(conf) as s:
    pub = s.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)

    def on(sample):
        b = sample.payload.to_bytes()
        if b == b"stop":
            done.set()
        else:
            pub.put(b)

    s.declare_subscriber("bench/ping", on)
    print("ready", flush=True)
    done.wait(300)
"""


def stats(samples_ns: list[int]) -> dict:
    a = np.asarray(samples_ns, dtype=float) / 1e3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": len(a)}


def bridge_ticks(n: int) -> list[int]:
    from services.bridge.core import BridgeCore, BridgeParams
    from services.common import cansimple as cs

    p = BridgeParams()
    core = BridgeCore(p, np.zeros(3))
    t = 0
    for node in p.node_ids:
        core.on_frame(t, *cs.heartbeat(node, 0, 1)[:2])
        core.on_frame(t, *cs.encoder_estimates(node, 0.0, 0.0)[:2])
    core.arm(t)
    pos = np.zeros(3)
    vel = np.array([10.0, -5.0, 3.0])
    out = []
    for k in range(n):
        t += p.dt_ns
        pos += vel * p.dt_ns / 1e9
        frames = [cs.encoder_estimates(node, float(pos[i]), float(vel[i])) for i, node in enumerate(p.node_ids)]
        if k % 20 == 0:
            frames += [cs.heartbeat(node, 0, cs.AXIS_STATE_CLOSED_LOOP_CONTROL) for node in p.node_ids]
        t0 = time.perf_counter_ns()
        for f in frames:
            core.on_frame(t, f.arbitration_id, f.data)
        core.command(t, (20.0, -10.0, 5.0))
        sent, _ = core.step(t)
        out.append(time.perf_counter_ns() - t0)
        assert core.state in ("arming", "armed") and sent
    assert core.state == "armed", core.reason
    return out[n // 10:]  # the first tenth warms up


def twin_ticks(n: int) -> list[int]:
    from twin.plant import PlantCore, TwinParams

    core = PlantCore(TwinParams(), np.zeros(3), np.array([0.3, 0.0, 0.0]))
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        core.command(core.t_ns, (20.0, -10.0, 5.0))
        core.step()
        out.append(time.perf_counter_ns() - t0)
    return out[n // 10:]


def can_round_trips(n: int) -> list[int]:
    import can

    from services.common import cansimple as cs
    from services.runtime.canlink import LoopbackBus, free_udp_port

    channel = f"127.0.0.1:{free_udp_port()}"
    peer = subprocess.Popen([sys.executable, "-c", CAN_PEER, channel], stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout.readline().strip() == "ready"
        bus = LoopbackBus(channel)
        try:
            req = cs.request(1, cs.GET_ENCODER_ESTIMATES)
            msg = can.Message(arbitration_id=req.arbitration_id, is_remote_frame=True, dlc=0, is_extended_id=False)
            out = []
            for k in range(n + 200):  # the first 200 register the member and warm up
                t0 = time.perf_counter_ns()
                bus.send(msg)
                r = bus.recv(1.0)
                dt = time.perf_counter_ns() - t0
                if r is None:
                    continue  # the hub did not know us yet: lost, as on a bus nobody listens to
                assert r.arbitration_id == req.arbitration_id and len(r.data) == 8
                if k >= 200:
                    out.append(dt)
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
        finally:
            bus.shutdown()
        peer.wait(10)
    finally:
        if peer.poll() is None:
            peer.kill()
    return out


def zenoh_round_trips(n: int, workdir: Path) -> list[int]:
    import zenoh

    from schemas import WheelForces, codec
    from services.runtime.launch import Stack

    with Stack(workdir / "logs") as st:
        ep = st.start_router()
        peer = subprocess.Popen([sys.executable, "-c", ZENOH_PEER, ep], stdout=subprocess.PIPE, text=True)
        try:
            assert peer.stdout.readline().strip() == "ready"
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", f'["{ep}"]')
            conf.insert_json5("scouting/multicast/enabled", "false")
            got = threading.Event()
            with zenoh.open(conf) as s:
                pub = s.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK)
                s.declare_subscriber("bench/pong", lambda sample: got.set())
                payload = codec.encode(WheelForces(stamp_ns=time.time_ns(), f1=20.0, f2=-10.0, f3=5.0))
                out = []
                for k in range(n + 200):
                    got.clear()
                    t0 = time.perf_counter_ns()
                    pub.put(payload)
                    ok = got.wait(1.0)
                    dt = time.perf_counter_ns() - t0
                    if ok and k >= 200:
                        out.append(dt)
                pub.put(b"stop")
                time.sleep(0.1)
            peer.wait(10)
        finally:
            if peer.poll() is None:
                peer.kill()
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.bench bridge", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--ticks", type=int, default=5000, help="control periods per tick benchmark")
    p.add_argument("--trips", type=int, default=2000, help="round trips per transport")
    args = p.parse_args(argv)
    bridge, twin = stats(bridge_ticks(args.ticks)), stats(twin_ticks(args.ticks))
    with tempfile.TemporaryDirectory() as d:
        can_rt, zenoh_rt = stats(can_round_trips(args.trips)), stats(zenoh_round_trips(args.trips, Path(d)))
    out = {
        "tick": {"bridge_core": bridge, "twin_plant": twin,
                 "ratio_median": bridge["median_us"] / twin["median_us"],
                 "ratio_p99": bridge["p99_us"] / twin["p99_us"]},
        "round_trip": {"can_loopback_rtr": can_rt, "zenoh_router_hop": zenoh_rt,
                       "ratio_median": can_rt["median_us"] / zenoh_rt["median_us"],
                       "ratio_p99": can_rt["p99_us"] / zenoh_rt["p99_us"]},
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    t, r = out["tick"], out["round_trip"]
    print(f"per control period (in process, {bridge['n']} ticks)       median      p99")
    print(f"  bridge core (3 estimates in, step, 3 torques out) {bridge['median_us']:7.1f} µs "
          f"{bridge['p99_us']:7.1f} µs")
    print(f"  plant twin (gate + RK4, baseline)                 {twin['median_us']:7.1f} µs {twin['p99_us']:7.1f} µs")
    print(f"  ratio bridge / twin                               {t['ratio_median']:7.2f}    {t['ratio_p99']:7.2f}")
    print(f"round trip between two processes ({can_rt['n']} / {zenoh_rt['n']})")
    print(f"  CAN loopback link: RTR -> simulated ODrive reply  {can_rt['median_us']:7.1f} µs "
          f"{can_rt['p99_us']:7.1f} µs")
    print(f"  zenoh put -> subscribe -> put back, via router    {zenoh_rt['median_us']:7.1f} µs "
          f"{zenoh_rt['p99_us']:7.1f} µs")
    print(f"  ratio CAN / zenoh                                 {r['ratio_median']:7.2f}    {r['ratio_p99']:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
