"""The shadow's prediction (`state/shadow`) is a PlantState too: the supervisor's watch and `cushion report` keep
only the plant's (`state/plant`) as the run's states (its summary, RMSE, max |θ̇|, final pose).

Found when the shadow (on by default with `--plant robot`) met the run: test_bridge's tracking run saw states of
source "shadow" among the robot's, and a prediction stamped like a state replaced it."""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from schemas import PlantState, codec
from services.recorder.mcap_writer import RUN_METADATA, McapRecorder
from services.recorder.report import load_recording
from services.run.supervise import BusWatch

T0 = 1_700_000_000_000_000_000


@dataclass
class Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


class Sample:
    """What BusWatch.on_sample reads of a zenoh sample."""

    def __init__(self, key_expr: str, payload: Payload):
        self.key_expr, self.payload, self.kind = key_expr, payload, zenoh.SampleKind.PUT


def pair(i: int) -> tuple[PlantState, PlantState]:
    """A plant state and the shadow's prediction with the same stamp (the shadow stamps its window's end)."""
    t = T0 + i * 5_000_000
    return (PlantState(stamp_ns=t, seq=i, X=(0.01 * i, 0.0, 0.0), Xdot=(0.1, 0.0, 0.0), source="robot"),
            PlantState(stamp_ns=t, seq=i, X=(9.0, 9.0, 0.0), Xdot=(0.0, 0.0, 3.0), source="shadow"))


def test_the_watch_keeps_the_plants_states_only():
    watch = BusWatch("r1")
    for i in range(5):
        plant, shadow = pair(i)
        watch.on_sample(Sample("cushion/r1/state/plant", Payload(codec.encode(plant))))
        watch.on_sample(Sample("cushion/r1/state/shadow", Payload(codec.encode(shadow))))
    assert len(watch.states) == 5 and {s.source for s in watch.states.values()} == {"robot"}
    assert watch.counts == {"state/plant": 5, "state/shadow": 5} and not watch.bad


def test_the_report_keeps_the_plants_states_only(tmp_path):
    path = tmp_path / "run.mcap"
    with McapRecorder(path, metadata={RUN_METADATA: {"scenario": "", "robot": "r1", "gains": "test"}}) as rec:
        for i in range(5):
            for rel, msg in zip(("state/plant", "state/shadow"), pair(i), strict=True):
                rec.add(f"cushion/r1/{rel}", codec.encode(msg), msg.stamp_ns + 1000, msg.stamp_ns, msg.seq)
    got = load_recording(path)
    assert len(got.states) == 5 and {s.source for s in got.states.values()} == {"robot"}
    assert got.state_messages == 5 and got.counts["state/shadow"] == 5
