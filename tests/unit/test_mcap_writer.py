"""MCAP writer core: round trip, schemas that validate, untyped keys kept, flush rules, SIGKILL recovery."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import jsonschema
import pytest
from mcap.reader import make_reader

from schemas import (
    CameraFrame,
    EStop,
    Gains,
    Goal,
    Load,
    PlantState,
    Pose2D,
    Ranges,
    Reference,
    SafetyStatus,
    ServiceStatus,
    WheelForces,
    codec,
)
from services.recorder.mcap_writer import (
    RUN_METADATA,
    McapMessage,
    McapRecorder,
    is_finished,
    mcap_counts,
    read_mcap,
    read_metadata,
)
from services.recorder.replay import paced

T0 = 1_700_000_000_000_000_000  # a Unix-ns receive time


def one_of_each(i: int) -> dict[str, object]:
    """A valid message for every relative key of the catalogue (and a diag key), stamp i ms."""
    t = i * 1_000_000
    v = (0.1 * i, -0.2, 0.3)
    return {
        "sense/pose": Pose2D(stamp_ns=t, seq=i, x=1.0, y=2.0, theta=0.5, source="twin"),
        "sense/ranges": Ranges(stamp_ns=t, seq=i, d_left=1.0, d_front=4.0, d_right=0.5),
        "sense/camera": CameraFrame(stamp_ns=t, seq=i, width=2, height=2, data=b"\xff\xd8\xff"),
        "plan/goal": Goal(stamp_ns=t, seq=i, x=5.0, y=6.0),
        "plan/reference": Reference(stamp_ns=t, seq=i, Xd=v, Xd_dot=v, Xd_ddot=(0.0, 0.0, 0.0)),
        "control/load": Load(stamp_ns=t, seq=i, m=60.0),
        "control/gains": Gains(stamp_ns=t, seq=i, kp=(-1.0, -2.0, -3.0), kd=(-1.0, -1.0, -1.0), a=0.5),
        "cmd/wheels": WheelForces(stamp_ns=t, seq=i, f1=1.0, f2=2.0, f3=-3.0),
        "state/plant": PlantState(stamp_ns=t, seq=i, X=v, Xdot=v),
        "safety/status": SafetyStatus(stamp_ns=t, seq=i, theta_dot=0.1, a=0.5, margin=0.4, peak=0.1),
        "safety/estop": EStop(stamp_ns=t, seq=i, engaged=i % 2 == 0, reason="test"),
        "diag/twin": ServiceStatus(stamp_ns=t, seq=i, service="twin", received={"cmd/wheels": i}),
    }


def write_file(path, n: int = 50, **kw) -> dict[str, list[McapMessage]]:
    sent: dict[str, list[McapMessage]] = {}
    with McapRecorder(path, metadata={RUN_METADATA: {"scenario": "eq28", "robot": "r1"}}, **kw) as rec:
        for i in range(n):
            for rel, msg in one_of_each(i).items():
                key = f"cushion/r1/{rel}"
                data = codec.encode(msg)
                lt = T0 + i * 1_000_000
                rec.add(key, data, lt, msg.stamp_ns, msg.seq)
                sent.setdefault(key, []).append(McapMessage(key, f"cushion.{type(msg).__name__}", data, lt,
                                                            msg.stamp_ns))
            if i % 10 == 0:  # a key outside the catalogue, and one outside cushion/<robot>/
                for key in ("cushion/r1/misc/thing", "elsewhere/x"):
                    rec.add(key, b"\x00not json", T0 + i * 1_000_000)
                    sent.setdefault(key, []).append(McapMessage(key, "", b"\x00not json", T0 + i * 1_000_000,
                                                                T0 + i * 1_000_000))
    return sent


def test_round_trip_counts_bytes_and_times(tmp_path):
    path = tmp_path / "a.mcap"
    sent = write_file(path)
    assert is_finished(path)
    assert mcap_counts(path) == {k: len(v) for k, v in sent.items()}
    got: dict[str, list[McapMessage]] = {}
    for m in read_mcap(path):
        got.setdefault(m.topic, []).append(m)
    assert got == sent  # bytes, schema names, log and publish times, order per key
    assert read_metadata(path) == {RUN_METADATA: {"scenario": "eq28", "robot": "r1"}}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == sum(len(v) for v in sent.values())
    assert summary.statistics.schema_count == 12  # one per message type used, none for the untyped keys
    assert len(summary.channels) == len(sent)
    for ch in summary.channels.values():
        assert ch.message_encoding == "json"
        assert ch.metadata["robot"] == ("r1" if ch.topic.startswith("cushion/r1/") else "")
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}


def test_every_schema_validates_its_messages_and_rejects_a_bad_one(tmp_path):
    path = tmp_path / "a.mcap"
    write_file(path, n=5)
    checked = 0
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if schema is None:
                assert channel.topic in ("cushion/r1/misc/thing", "elsewhere/x")
                continue
            spec = json.loads(schema.data)
            assert spec["$id"] == schema.name
            doc = json.loads(msg.data)
            jsonschema.validate(doc, spec)
            checked += 1
            bad = dict(doc, stamp_ns=-1)  # the same message with an impossible stamp must fail
            with pytest.raises(jsonschema.ValidationError):
                jsonschema.validate(bad, spec)
    assert checked == 5 * 12


def test_untyped_messages_are_kept_without_schema(tmp_path):
    path = tmp_path / "a.mcap"
    with McapRecorder(path) as rec:
        rec.add("cushion/r1/unknown/key", b"raw bytes", T0)
        rec.add("cushion/r1/cmd/wheels", b"not a WheelForces", T0 + 1)  # typed key, bad payload: kept too
    got = list(read_mcap(path))
    assert [(m.topic, m.schema_name, m.data) for m in got] == [
        ("cushion/r1/unknown/key", "", b"raw bytes"), ("cushion/r1/cmd/wheels", "cushion.WheelForces",
                                                       b"not a WheelForces")]
    assert got[0].publish_time == got[0].log_time == T0  # no stamp: publish_time defaults to log_time


def test_flush_rules_bound_what_an_unflushed_chunk_holds(tmp_path):
    with McapRecorder(tmp_path / "n.mcap", flush_every_n=25, flush_every_s=0) as rec:
        worst = 0
        for i in range(1000):
            rec.add("cushion/r1/x/y", b"{}", T0 + i)
            worst = max(worst, rec.pending)
        assert worst == 24 and rec.flushes == 40
    with McapRecorder(tmp_path / "s.mcap", flush_every_n=0, flush_every_s=0.5) as rec:
        worst = 0
        for i in range(1000):  # one message per 10 ms of log time: a flush every 50
            rec.add("cushion/r1/x/y", b"{}", T0 + i * 10_000_000)
            worst = max(worst, rec.pending)
        assert worst == 50 and rec.flushes == 19  # messages 0..49 span 490 ms; the 51st closes the chunk
        assert rec.flush() is True and rec.flush() is False  # an idle flush writes the open chunk once


def test_bad_arguments():
    with pytest.raises(ValueError, match="compression"):
        McapRecorder(open(os.devnull, "wb"), compression="gzip")


def test_every_cut_point_reads_a_prefix_of_whole_chunks(tmp_path):
    """A file cut anywhere (as SIGKILL cuts it) reads without error, up to its last complete chunk."""
    path = tmp_path / "a.mcap"
    with McapRecorder(path, flush_every_n=40, flush_every_s=0) as rec:
        for i in range(400):
            rec.add("cushion/r1/state/plant", codec.encode(one_of_each(i)["state/plant"]), T0 + i, i, i)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    seen = set()
    for n in range(0, len(data), 173):
        cut.write_bytes(data[:n])
        got = [json.loads(m.data)["seq"] for m in read_mcap(cut)]
        assert got == list(range(len(got))) and len(got) % 40 == 0, n
        assert sum(mcap_counts(cut).values()) == len(got)
        seen.add(len(got))
    assert min(seen) == 0 and max(seen) >= 360, seen  # the cuts covered the whole file


def _writer_child(path: str, flush_every_n: int, counter) -> None:
    """Add messages forever; counter = how many add() calls have returned."""
    rec = McapRecorder(path, flush_every_n=flush_every_n, flush_every_s=0.5)
    i = 0
    while True:
        msg = PlantState(stamp_ns=i * 5_000_000, seq=i, X=(0.001 * i, 0.0, 0.7), Xdot=(0.5, 0.0, 0.0))
        rec.add("cushion/r1/state/plant", codec.encode(msg), time.time_ns(), msg.stamp_ns, i)
        i += 1
        counter.value = i


def test_sigkill_mid_write_recovers_99_percent(tmp_path):
    """A writer SIGKILLed while adding loses at most the messages since its last flush."""
    path = tmp_path / "killed.mcap"
    ctx = multiprocessing.get_context("fork")
    counter = ctx.Value("q", 0, lock=False)
    flush_n = 100
    child = ctx.Process(target=_writer_child, args=(str(path), flush_n, counter), daemon=True)
    child.start()
    deadline = time.monotonic() + 30.0
    while counter.value < 20_000 and time.monotonic() < deadline and child.is_alive():
        time.sleep(0.01)
    os.kill(child.pid, signal.SIGKILL)
    child.join(10.0)
    assert child.exitcode == -signal.SIGKILL
    added = counter.value  # shared memory: exactly the add() calls that returned before death
    assert added >= 20_000
    assert not is_finished(path)
    seqs = [json.loads(m.data)["seq"] for m in read_mcap(path)]
    assert seqs == list(range(len(seqs)))  # a gap-free prefix
    assert added - flush_n <= len(seqs) <= added + 1
    assert len(seqs) >= 0.99 * added


def test_recover_makes_a_killed_file_one_the_stock_reader_opens(tmp_path):
    """`cushion recover`: the stock reader fails on a SIGKILLed file; on the recovered one it yields exactly the
    messages the project's reader recovers (topic, schema, bytes, times, sequence), and the metadata."""
    from mcap.reader import make_reader

    from services.recorder.mcap_writer import read_metadata, recover_mcap

    path = tmp_path / "killed.mcap"
    ctx = multiprocessing.get_context("fork")
    counter = ctx.Value("q", 0, lock=False)
    child = ctx.Process(target=_writer_child, args=(str(path), 100, counter), daemon=True)
    child.start()
    deadline = time.monotonic() + 30.0
    while counter.value < 5_000 and time.monotonic() < deadline and child.is_alive():
        time.sleep(0.01)
    os.kill(child.pid, signal.SIGKILL)
    child.join(10.0)
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - what the stock reader does with it
        list(make_reader(f).iter_messages())
    out = tmp_path / "fixed.mcap"
    n = recover_mcap(path, out)
    want = [(m.topic, m.schema_name, m.data, m.log_time, m.publish_time) for m in read_mcap(path)]
    assert n["messages"] == len(want) >= 4_900
    with open(out, "rb") as f:
        reader = make_reader(f)
        got = [(ch.topic, sc.name if sc else "", m.data, m.log_time, m.publish_time)
               for sc, ch, m in reader.iter_messages(log_time_order=False)]
        seqs = [m.sequence for _, _, m in reader.iter_messages(log_time_order=False)]
    assert got == want
    assert seqs == list(range(len(seqs)))
    assert read_metadata(out) == read_metadata(path)


def test_replay_pacing():
    msgs = [McapMessage("k", "", b"", T0 + dt, 0) for dt in (0, 500_000_000, 400_000_000, 2_000_000_000)]
    assert [d for d, _ in paced(msgs, 1.0)] == [0.0, 0.5, 0.5, 2.0]  # a clock step back never sends earlier
    assert [d for d, _ in paced(msgs, 4.0)] == [0.0, 0.125, 0.125, 0.5]
    assert [d for d, _ in paced(msgs, 0.0)] == [0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(("module", "args", "needle"), [
    ("services.recorder.node", ["--mcap", "/nonexistent-dir/x.mcap"], "does not exist"),
    ("services.recorder.node", ["--scenario", "no-such-scenario"], "unknown scenario"),
    ("services.recorder.node", ["--flush-every-n", "0"], "--flush-every-n"),
    ("services.recorder.replay", ["/nonexistent.mcap"], "no such MCAP file"),
    ("services.recorder.replay", ["JUNK"], "not an MCAP file"),
    ("services.recorder.replay", ["OK", "--rate", "-1"], "--rate"),
    ("services.recorder.report", ["/nonexistent"], "no such run directory"),
    ("services.recorder.recover", ["/nonexistent.mcap"], "no such MCAP file"),
    ("services.recorder.recover", ["JUNK"], "not an MCAP file"),
    ("services.recorder.recover", ["OK", "-o", "OK"], "must not be the input"),
])
def test_clis_refuse_bad_arguments_with_one_line_and_exit_2(module, args, needle, tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not mcap")
    McapRecorder(tmp_path / "ok.mcap").finish()
    args = [{"JUNK": str(tmp_path / "junk.mcap"), "OK": str(tmp_path / "ok.mcap")}.get(a, a) for a in args]
    r = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
