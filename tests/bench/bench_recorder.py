"""Benchmark: recorder throughput against what the bus alone delivers, side by side.

One publisher (this process, BLOCK, not express) sends N messages in the
mix of a 200 Hz control loop (per tick a state/plant and a cmd/wheels,
every 10th tick a plan/reference and a sense/ranges) as fast as the bus
takes them, so the recorder decodes each one and, with rerun, logs it. Two subscribers get
the same stream at the same time, each its own process on the same router:
a plain counting subscriber (the bus alone) and the recorder (MCAP, and
with `--rerun` also an .rrd). Reported per configuration:

- bus rate: messages per second the plain subscriber received (first to last);
- recorder rate: messages per second the recorder received *and wrote*
  (first receive to the moment its diagnostics show all N written);
- with rerun: messages per second decoded and logged to the .rrd (its own
  thread behind the writer; it never holds the MCAP file up);
- ratio recorder / bus, lost (N − written; 0 expected), and the control-rate
  headroom: recorder rate / 2100 msg/s (the eq28 sim run: 28.6k messages in
  13.7 s of wall time, runs/eq28-paper-safe-60kg-sim/summary.json).

Times are wall clock on one 2-vCPU VM: compare the ratio, not the absolute rates.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SUBSCRIBER = r"""
import json, sys, threading, time, zenoh
endpoint, n = sys.argv[1], int(sys.argv[2])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
got, first, last, done = [0], [0], [0], threading.Event()
def on(sample):
    now = time.time_ns()
    if got[0] == 0:
        first[0] = now
    got[0] += 1
    last[0] = now
    if got[0] >= n:
        done.set()
with zenoh.open(conf) as s:
    for rel in ("state/plant", "cmd/wheels", "plan/reference", "sense/ranges"):
        s.declare_subscriber("cushion/r1/" + rel, on)
    tok = s.liveliness().declare_token("cushion/r1/alive/bench_sub")
    done.wait(float(sys.argv[3]))
print(json.dumps({"received": got[0], "first_ns": first[0], "last_ns": last[0]}), flush=True)
"""

SIM_RUN_RATE = 2100.0  # msg/s on the bus during an eq28 sim run


def control_stream(n: int):
    """(key index, payload) of n messages as a 200 Hz control loop makes them: per 5 ms tick a
    state and a command, every 10th tick a reference and a range reading; stamps increase."""
    from schemas import PlantState, Ranges, Reference, WheelForces, codec

    i = sent = 0
    while True:
        t = i * 5_000_000
        msgs = [(0, PlantState(stamp_ns=t, seq=i, X=(0.001 * i, 0.5, 0.7), Xdot=(0.5, 0.1, 0.01 * (i % 7)),
                               u_applied=(10.0, -3.0, 4.0))),
                (1, WheelForces(stamp_ns=t, seq=i, f1=10.0, f2=-3.0, f3=4.0))]
        if i % 10 == 0:
            msgs += [(2, Reference(stamp_ns=t, seq=i, Xd=(0.001 * i, 0.5, 0.7), Xd_dot=(0.2, 0.0, 0.0),
                                   Xd_ddot=(0.0, 0.0, 0.0))),
                     (3, Ranges(stamp_ns=t, seq=i, d_left=1.0, d_front=2.0, d_right=3.0))]
        for k, m in msgs:
            yield k, codec.encode(m)
            sent += 1
            if sent == n:
                return
        i += 1


def run_once(n: int, rerun: bool, workdir: Path, recorder_args: tuple[str, ...] = ()) -> dict:
    import zenoh

    from schemas import ServiceStatus
    from services.runtime.bus import Node, build_config, wait_alive
    from services.runtime.launch import Stack

    with Stack(workdir / "logs") as st:
        ep = st.start_router()
        rec_args = ["--mcap", str(workdir / "bench.mcap"), "--diag-period", "0.05", *recorder_args]
        if rerun:
            rec_args += ["--rrd", str(workdir / "bench.rrd")]
        st.start("recorder", rec_args, module="services.recorder.node")
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, ep, str(n), "120"], stdout=subprocess.PIPE,
                               text=True)
        with Node("bench", "r1", build_config(connect=[ep])) as node:
            if wait_alive(node, ["recorder", "bench_sub"], 30.0):
                raise RuntimeError(f"recorder or subscriber did not start: {st.procs['recorder'].tail()}")
            rels = ["state/plant", "cmd/wheels", "plan/reference", "sense/ranges"]
            keys = [f"cushion/r1/{r}" for r in rels]
            pubs = [node.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in keys]
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
                time.sleep(0.01)
            stream = list(control_stream(n))
            t_pub0 = time.time_ns()
            for k, data in stream:
                pubs[k].put(data)
            t_pub1 = time.time_ns()
            written, t_done, logged, t_logged = 0, None, 0, None
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                st_ = node.get("diag/recorder", ServiceStatus, timeout=1.0)
                if st_:
                    written = int(sum(st_[0].received.get(r, 0) for r in rels))
                    logged = int(st_[0].extra.get("rerun_logged", 0))
                if t_done is None and written >= n:
                    t_done = time.time_ns()
                if t_logged is None and logged >= n:
                    t_logged = time.time_ns()
                if t_done is not None and (t_logged is not None or not rerun):
                    break
                time.sleep(0.02)
        out, _ = sub.communicate(timeout=150)
        st.stop("recorder", 60)
    bus = json.loads(out)
    from services.recorder.mcap_writer import read_mcap

    first_rx = next(m.log_time for m in read_mcap(workdir / "bench.mcap") if "/diag/" not in m.topic)
    bus_rate = (bus["received"] - 1) / max(1e-9, (bus["last_ns"] - bus["first_ns"]) / 1e9)
    rec_rate = n / max(1e-9, (t_done - first_rx) / 1e9) if t_done else 0.0
    rr_rate = n / max(1e-9, (t_logged - first_rx) / 1e9) if t_logged else None
    return {
        "messages": n, "rerun": rerun,
        "publish_rate": n / ((t_pub1 - t_pub0) / 1e9),
        "bus_rate": bus_rate, "bus_received": bus["received"],
        "recorder_rate": rec_rate, "recorder_written": written, "lost": n - written,
        "ratio_recorder_over_bus": rec_rate / bus_rate if bus_rate else 0.0,
        "rerun_rate": rr_rate,
        "headroom_over_sim_run": rec_rate / SIM_RUN_RATE,
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench_recorder")
    p.add_argument("--json", action="store_true")
    p.add_argument("-n", type=int, default=100_000, help="messages per configuration")
    p.add_argument("--no-rerun", action="store_true", help="skip the MCAP + rrd configuration")
    p.add_argument("--flush-every-n", type=int, help="pass to the recorder (default: its own)")
    args = p.parse_args(argv)
    extra = ("--flush-every-n", str(args.flush_every_n)) if args.flush_every_n else ()
    results = []
    for rerun in (False,) if args.no_rerun else (False, True):
        with tempfile.TemporaryDirectory() as d:
            r = run_once(args.n, rerun, Path(d), extra)
            r["mcap_bytes_per_message"] = (Path(d) / "bench.mcap").stat().st_size / args.n
            results.append(r)
    if args.json:
        print(json.dumps({"runs": results}))
        return 0 if all(r["lost"] == 0 for r in results) else 1
    for r in results:
        what = "MCAP + rrd" if r["rerun"] else "MCAP only "
        print(f"{what}: {r['messages']} msgs published at {r['publish_rate']:,.0f}/s; bus alone delivered "
              f"{r['bus_rate']:,.0f}/s; recorder received+wrote {r['recorder_rate']:,.0f}/s "
              f"(ratio {r['ratio_recorder_over_bus']:.2f}, lost {r['lost']}, {r['mcap_bytes_per_message']:.0f} B/msg, "
              f"{r['headroom_over_sim_run']:.1f}x the eq28 sim run's rate)"
              + (f"; rerun logged all at {r['rerun_rate']:,.0f}/s" if r["rerun_rate"] else ""))
    return 0 if all(r["lost"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
