"""The supervisor's verdict on contact lost during a run (`services/run/supervise.py` lost_contact) and on a
recording that lacks messages (`services/run/cli.py` recording_gaps), on fakes.

A router that stopped routing while its process ran drops every token at once: the failure names the router
(measured in the fault campaign before: only "the run covered 35.1%"). A recorder frozen for about its lease
missed a third of the states (770 of 1138) yet answered at the end and exited 0: the run exited 0."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.run.cli import recording_gaps
from services.run.stack import Launch
from services.run.supervise import BusWatch, bus_lost, lost_contact


@dataclass
class FakeProc:
    running: bool = True

    def alive(self) -> bool:
        return self.running


@dataclass
class FakeStack:
    procs: dict = field(default_factory=dict)


NAMES = ("monitor", "controller", "reference", "twin")


def setup(tokens, answered=NAMES[:-1], dead=()):
    stack = FakeStack({n: FakeProc(n not in dead) for n in ("router", *NAMES)})
    watch = BusWatch("r1")
    watch.tokens = list(tokens)
    watch.answered = set(answered)
    return stack, [Launch(n, "m", []) for n in NAMES], watch, stack.procs["router"]


def test_a_clean_run_and_the_plants_own_exit_are_no_failure():
    stack, services, watch, router = setup([(1.0, n, True) for n in NAMES] + [(9.0, "twin", False)])
    assert lost_contact(stack, services, watch, router) == []


def test_a_service_that_froze_and_came_back_answers_and_is_no_failure_here():
    # The project's rule (tests/integration/test_camera_loop.py: a localiser stalled 1.5 s, exit 0); the
    # summary's observed counts the lost token, and a recorder that missed messages fails on its recording.
    stack, services, watch, router = setup([(1.0, "controller", True), (3.0, "controller", False),
                                            (4.0, "controller", True)])
    assert lost_contact(stack, services, watch, router) == []


def test_a_dead_service_is_reported_as_died_elsewhere_not_as_frozen():
    stack, services, watch, router = setup([(3.0, "reference", False)], answered=("monitor", "controller"),
                                           dead=("reference",))
    assert lost_contact(stack, services, watch, router) == []


def test_every_token_at_once_names_the_router():
    gone = [(5.0 + 0.001 * i, n, False) for i, n in enumerate(NAMES)]
    stack, services, watch, router = setup(gone)
    out = lost_contact(stack, services, watch, router)
    assert len(out) == 1 and "router stopped routing" in out[0], out
    assert bus_lost([(t, n) for t, n, _ in gone], list(NAMES[:-1]))
    assert not bus_lost([(5.0, "monitor"), (5.1, "controller"), (6.0, "reference")], list(NAMES[:-1]))


def test_a_recording_that_lacks_what_the_bus_carried_is_a_failure():
    rec = {"mcap": "run.mcap", "messages": {"state/plant": 770, "cmd/wheels": 1138, "diag/twin": 4}}
    seen = {"state/plant": 1138, "cmd/wheels": 1138, "diag/twin": 3}
    out = recording_gaps(rec, seen)
    assert len(out) == 1 and "state/plant 770 of 1138" in out[0] and "recorder" in out[0], out
    assert recording_gaps({**rec, "messages": {**rec["messages"], "state/plant": 1138}}, seen) == []
    assert recording_gaps({"mcap": None, "messages": {}}, seen) == ["the recorder wrote no recording"]
