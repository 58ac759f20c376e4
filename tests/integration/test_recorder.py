"""The recorder and the replay as real processes over a real router on loopback.

- every key: the count in the MCAP file equals the count published, every
  schema validates its messages (and rejects the garbage we sent on purpose),
  publish_time is the payload's stamp;
- SIGKILL of the recorder mid-run, 10k messages in, leaves a file that the
  project's reader opens and that lacks only the open chunk (< 50 messages);
  `cushion recover` rewrites it into a finished file whose messages the stock
  `mcap` reader yields, the same ones;
- replay republishes every message of a file, byte for byte, in order per key.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import jsonschema
import pytest
import zenoh
from mcap.reader import make_reader

from schemas import EStop, PlantState, Ranges, Reference, ServiceStatus, WheelForces, codec
from services.recorder.mcap_writer import McapRecorder, is_finished, mcap_counts, read_mcap
from services.recorder.node import FLUSH_EVERY_N
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.launch import Stack

pytestmark = pytest.mark.integration

RECORDER = "services.recorder.node"
REPLAY = "services.recorder.replay"


@pytest.fixture
def stack(tmp_path):
    with Stack(tmp_path / "logs") as s:
        s.start_router()
        yield s


def client(name: str, endpoint: str) -> Node:
    return Node(name, "r1", build_config(connect=[endpoint]))


def wait_until(pred, timeout: float, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def raw_publishers(node: Node, keys: list[str], timeout: float = 10.0) -> dict[str, zenoh.Publisher]:
    """BLOCK publishers on full keys, returned once each one sees a subscriber (the recorder's)."""
    pubs = {k: node.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys}
    assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), timeout), "no subscriber"
    return pubs


def start_recorder(stack: Stack, watcher: Node, *args: str) -> None:
    stack.start("recorder", list(args), module=RECORDER)
    assert wait_alive(watcher, ["recorder"], timeout=20.0) == set(), stack.procs["recorder"].tail()


def messages(i: int) -> dict[str, bytes]:
    """One payload per key for tick i (stamps on a 5 ms sim grid)."""
    t = i * 5_000_000
    return {
        "state/plant": codec.encode(PlantState(stamp_ns=t, seq=i, X=(0.001 * i, 0.002 * i, 0.7),
                                               Xdot=(0.2, 0.4, 0.01), u_applied=(1.0, 2.0, 3.0))),
        "cmd/wheels": codec.encode(WheelForces(stamp_ns=t, seq=i, f1=1.0, f2=-2.0, f3=3.5)),
        "plan/reference": codec.encode(Reference(stamp_ns=t, seq=i, Xd=(0.001 * i, 0.002 * i, 0.7),
                                                 Xd_dot=(0.2, 0.4, 0.0), Xd_ddot=(0.0, 0.0, 0.0))),
        "sense/ranges": codec.encode(Ranges(stamp_ns=t, seq=i, d_left=1.0, d_front=2.5, d_right=4.0)),
    }


def test_every_key_recorded_with_its_schema(stack, tmp_path):
    mcap_path = tmp_path / "run.mcap"
    garbage = [b"garbage", b'{"stamp_ns": 1, "f1": 1.0}', b'{"stamp_ns": 2, "f1": "x", "f2": 0, "f3": 0}']
    with client("pub", stack.endpoint) as pub:
        start_recorder(stack, pub, "--mcap", str(mcap_path), "--scenario", "eq28", "--meta", "gains=paper-safe")
        final: list[ServiceStatus] = []
        done = threading.Event()

        def on_diag(st: ServiceStatus) -> None:
            if st.state == "done":
                final.append(st)
                done.set()

        pub.subscribe("diag/recorder", on_diag)
        keys = {rel: pub.keys[rel] for rel in messages(0)}
        keys["misc/untyped"] = "cushion/r1/misc/untyped"
        pubs = raw_publishers(pub, list(keys.values()))
        sent: dict[str, int] = dict.fromkeys(keys.values(), 0)
        n = 600
        for i in range(n):
            for rel, data in messages(i).items():
                pubs[keys[rel]].put(data)
                sent[keys[rel]] += 1
            if i % 100 == 0:
                pubs[keys["misc/untyped"]].put(b"\x00\x01 not json")
                sent[keys["misc/untyped"]] += 1
        for g in garbage:
            pubs[keys["cmd/wheels"]].put(g)
            sent[keys["cmd/wheels"]] += 1
        sent_estop = codec.encode(EStop(stamp_ns=3_000_000_000, engaged=True, reason="test", source="user"))
        pub.session.put(pub.keys["safety/estop"], sent_estop, congestion_control=zenoh.CongestionControl.BLOCK)
        sent[pub.keys["safety/estop"]] = 1
        # every message must be in the recorder's hands before it is told to stop
        assert wait_until(lambda: sum(pub.get("diag/recorder", ServiceStatus, timeout=1.0)[0].received.values())
                          >= sum(sent.values()), timeout=20.0, step=0.1)
        stack.stop("recorder", timeout=20.0)
        assert stack.procs["recorder"].popen.returncode == 0, stack.procs["recorder"].tail()
        assert done.wait(5.0), "no final diagnostics from the recorder"

    assert is_finished(mcap_path)
    counts = mcap_counts(mcap_path)
    for key, k in sent.items():
        assert counts.get(key) == k, (key, counts.get(key), k)
    assert set(counts) - set(sent) <= {"cushion/r1/diag/recorder", "cushion/r1/diag/pub"}
    st = final[0]
    assert st.extra["lost"] == 0 and st.extra["backlog"] == 0
    assert st.extra["rx"] == st.extra["written"] >= sum(sent.values())
    assert st.rejected == {"cmd/wheels": len(garbage)}
    assert st.received["state/plant"] == n

    # every schema validates its messages, except the garbage sent on purpose
    invalid, untyped, checked = [], 0, 0
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        validators: dict[int, jsonschema.Draft202012Validator] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and channel.metadata["robot"] == "r1"
            if schema is None:
                untyped += 1
                continue
            assert schema.encoding == "jsonschema"
            v = validators.get(schema.id)
            if v is None:
                v = validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            try:
                doc = json.loads(msg.data)
            except ValueError:
                invalid.append(msg.data)
                continue
            if not v.is_valid(doc):
                invalid.append(msg.data)
                continue
            checked += 1
            assert msg.publish_time == doc["stamp_ns"]
    assert sorted(invalid) == sorted(garbage)
    assert untyped == sent["cushion/r1/misc/untyped"]
    assert checked >= 4 * n + 1
    assert meta["cushion.run"]["scenario"] == "eq28" and meta["cushion.run"]["gains"] == "paper-safe"


def test_sigkill_mid_run_loses_at_most_the_open_chunk(stack, tmp_path):
    """SIGKILL loses only the open chunk (< 50 messages, the default --flush-every-n), 10k messages in.

    What a kill costs beyond that is the backlog still queued in the recorder, which depends on
    how far behind a loaded machine lets it fall (a CI run measured 282 of 10030 at 6 kmsg/s), so
    the kill waits until the recorder's diagnostics say it has written every message sent. The
    time flush is set to 10 s so that only the count flush runs and the kill finds a chunk with
    10030 mod 50 = 30 messages (plus diagnostics) open.
    """
    mcap_path = tmp_path / "killed.mcap"
    with client("pub", stack.endpoint) as pub:
        start_recorder(stack, pub, "--mcap", str(mcap_path), "--flush-every-s", "10")
        rels = ["state/plant", "cmd/wheels"]
        pubs = raw_publishers(pub, [pub.keys[r] for r in rels])
        rate = 6000.0  # messages per second, paced in bursts of 20
        kill_at = 10_030  # not a multiple of the flush count: the kill finds a chunk half full
        sent = 0
        t0 = time.monotonic()
        i = 0
        while sent < kill_at:
            msgs = messages(i)
            for r in rels:
                pubs[pub.keys[r]].put(msgs[r])
                sent += 1
            i += 1
            if i % 10 == 0:
                ahead = t0 + sent / rate - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        elapsed = time.monotonic() - t0

        def written() -> int:
            got = pub.get("diag/recorder", ServiceStatus, timeout=1.0)
            return sum(got[0].received.get(r, 0) for r in rels) if got else 0

        assert wait_until(lambda: written() >= sent, timeout=8.0, step=0.05), f"recorder wrote {written()} of {sent}"
        stack.kill("recorder", signal.SIGKILL)  # publishing stopped: `sent` were published before the kill
        assert stack.wait("recorder", 10.0) == -signal.SIGKILL

    assert not is_finished(mcap_path), "a killed recorder cannot have written the footer"
    with open(mcap_path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - the seeking reader fails on it
        list(make_reader(f).iter_messages())
    got = [m for m in read_mcap(mcap_path) if not m.topic.startswith("cushion/r1/diag/")]
    print(f"SIGKILL: {sent} sent at {sent / elapsed:.0f} msg/s, recovered {len(got)} ({len(got) / sent:.3%})")
    assert sent - FLUSH_EVERY_N < len(got) <= sent, f"recovered {len(got)} of {sent}"
    assert len(got) >= 0.99 * sent
    for r in rels:  # what was recovered is a gap-free prefix of what was sent, per key
        seqs = [json.loads(m.data)["seq"] for m in got if m.topic == pub.keys[r]]
        assert seqs == list(range(len(seqs)))

    # `cushion recover` makes it a finished file the stock reader opens, with the same messages.
    fixed = tmp_path / "killed.recovered.mcap"
    r = subprocess.run([sys.executable, "-m", "services.recorder.recover", str(mcap_path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert is_finished(fixed)
    with open(fixed, "rb") as f:
        stock = [(ch.topic, m.data, m.log_time, m.publish_time)
                 for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert stock == [(m.topic, m.data, m.log_time, m.publish_time) for m in read_mcap(mcap_path)]


def test_replay_republishes_every_message(stack, tmp_path):
    path = tmp_path / "rec.mcap"
    sent: dict[str, list[bytes]] = {}
    with McapRecorder(path) as rec:
        for i in range(400):
            for rel, data in messages(i).items():
                key = f"cushion/r1/{rel}"
                rec.add(key, data, 1_700_000_000_000_000_000 + i * 5_000_000, i * 5_000_000, i)
                sent.setdefault(key, []).append(data)
        rec.add("cushion/r1/misc/untyped", b"raw", 1_700_000_003_000_000_000)
        sent["cushion/r1/misc/untyped"] = [b"raw"]

    got: dict[str, list[bytes]] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if "/diag/" in key:
            return
        with lock:
            got.setdefault(key, []).append(sample.payload.to_bytes())

    with client("counter", stack.endpoint) as counter:
        counter.session.declare_subscriber("cushion/r1/**", on_sample)
        counter.ready()
        rrd = tmp_path / "replay.rrd"
        stack.start("replay", [str(path), "--rate", "0", "--wait-for", "counter", "--rerun", "--rrd", str(rrd),
                               "--json"], module=REPLAY)
        assert stack.wait("replay", 60.0) == 0, stack.procs["replay"].tail()
        total = sum(len(v) for v in sent.values())
        assert wait_until(lambda: sum(len(v) for v in got.values()) >= total, 10.0)
    assert {k: len(v) for k, v in got.items()} == {k: len(v) for k, v in sent.items()}
    assert got == sent  # same bytes, same order per key
    assert rrd.stat().st_size > 10_000
