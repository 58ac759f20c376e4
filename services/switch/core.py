"""The switch tool's pure core: whether a handover may start, and its steps as a state machine. No I/O.

The protocol and the plants' side are `services.common.handover`. Here, the tool's side:

- `precheck`: refuse before anything is sent when there is no active plant to hand over from, the target is
  active already, or the active plant's latest states (every one in the window) are not at rest with the
  e-stop latched. The plants judge the same rules again on their own state (a stranger's tool, or a robot
  that moved since, is refused there).
- `Handover`: stand_down(n) to the old plant → take_over(n, its last state) to the new one; on a refusal or a
  timeout it takes the path that never leaves both plants publishing (see `services.common.handover`), and
  says which step failed. Each method returns the next `Send` (a request to publish, then wait for its answer
  within the step's timeout) or a `Done`.

An answer proves itself with its tag (the plant signs it). An unverifiable refusal is still a refusal (acting
on it changes nothing); an unverifiable success is ignored, so it can only end in a timeout.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.handover import OTHER, motion_refusal, refusals


@dataclass(frozen=True)
class Send:
    """Publish PlantSwitch(step, plant, epoch, X, Xdot) and wait for its answer."""

    step: str
    plant: str
    epoch: int
    X: tuple[float, float, float] = (0.0, 0.0, 0.0)
    Xdot: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Done:
    """The end. ok: the new plant is active; failed_step: the step that failed or was refused (None if ok);
    message: one line for the operator."""

    ok: bool
    message: str
    failed_step: str | None = None


@dataclass(frozen=True)
class Answer:
    """A plant's answer (PlantHandover) as the tool sees it: verified = its tag is valid under our key."""

    plant: str
    step: str
    epoch: int
    ok: bool
    reason: str = ""
    X: tuple[float, float, float] = (0.0, 0.0, 0.0)
    Xdot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    state_ns: int = 0
    verified: bool = True


def precheck(target: str, active: str | None, states: list, window_ns: int) -> list[str]:
    """Why a handover to `target` may not start, from the active plant's name (None: no plant/active known) and
    its states (PlantState, oldest first) heard here; judged on those of the last window_ns. Empty: it may."""
    if target not in OTHER:
        return [f"unknown plant {target!r} (twin or robot)"]
    if active is None:
        return ["no plant/active on the bus: this run has no standby plant (cushion run --plant P --standby Q)"]
    if target == active:
        return [f"the {target} is the active plant already"]
    mine = [s for s in states if s.source == active]
    if not mine:
        return [f"no state/plant from the active plant ({active}) heard: cannot judge standstill"]
    recent = [s for s in mine if s.stamp_ns >= mine[-1].stamp_ns - window_ns]
    worst = max(recent, key=lambda s: (motion_refusal(s.Xdot) is not None, abs(s.Xdot[0]) + abs(s.Xdot[1])
                                       + abs(s.Xdot[2])))
    return refusals(worst.Xdot, all(s.estop for s in recent))


def recovery(active: str | None, states: list) -> bool:
    """Whether no plant publishes at all (a handover whose step was not confirmed left both stopped): then the
    target is told to `resume`, which only a plant that stood down obeys."""
    return active is not None and not any(s.source in OTHER for s in states)


class Handover:
    """The steps of one handover from `old` to `new` at epoch n (the active epoch + 1)."""

    def __init__(self, old: str, new: str, epoch: int):
        self.old, self.new, self.n = old, new, epoch
        self.stage = "start"
        self.why = ""  # why the handover failed, carried into the last message
        self.seed: Answer | None = None

    def start(self) -> Send:
        self.stage = "stand_down"
        return Send("stand_down", self.old, self.n)

    def expects(self) -> tuple[str, str, int]:
        """(plant, step, epoch) of the answer awaited now."""
        return {"stand_down": (self.old, "stand_down", self.n), "take_over": (self.new, "take_over", self.n),
                "abort": (self.new, "abort", self.n), "resume": (self.old, "resume", self.n + 1)}[self.stage]

    def on_answer(self, a: Answer) -> Send | Done | None:
        """An answer arrived; None if it is not the one awaited (or an unverifiable success: ignored)."""
        if (a.plant, a.step, a.epoch) != self.expects() or (a.ok and not a.verified):
            return None
        note = "" if a.verified else " (an answer this key cannot verify)"
        if self.stage == "stand_down":
            if not a.ok:
                return Done(False, f"refused by the {self.old}: {a.reason}{note}; nothing changed", "stand_down")
            self.seed = a
            self.stage = "take_over"
            return Send("take_over", self.new, self.n, a.X, a.Xdot)
        if self.stage == "take_over":
            if a.ok:
                return Done(True, f"the {self.new} is the active plant (epoch {self.n})")
            self.why = f"the {self.new} refused to take over: {a.reason}{note}"
            self.stage = "resume"
            return Send("resume", self.old, self.n + 1)
        if self.stage == "abort":
            if not a.ok:  # abort never refuses a verified request; an unverifiable refusal proves nothing
                return None
            self.stage = "resume"
            return Send("resume", self.old, self.n + 1)
        # resume
        if a.ok:
            return Done(False, f"{self.why}; the {self.old} is active again (epoch {self.n + 1})", self._failed())
        return Done(False, f"{self.why}; the {self.old} refused to resume ({a.reason}): no plant publishes, "
                           "the e-stop stays latched", self._failed())

    def on_timeout(self, seconds: float) -> Send | Done:
        """The awaited answer did not come within `seconds`."""
        if self.stage == "stand_down":
            self.why = (f"step 1 (stand down the {self.old}) timed out after {seconds:g} s; the {self.new} was never "
                        "told")
            self.stage = "resume"
            return Send("resume", self.old, self.n + 1)
        if self.stage == "take_over":
            self.why = f"step 2 (take over by the {self.new}) timed out after {seconds:g} s"
            self.stage = "abort"
            return Send("abort", self.new, self.n)
        if self.stage == "abort":
            return Done(False, f"{self.why}, and the {self.new} did not confirm the abort within {seconds:g} s: the "
                               f"{self.old} stays stood down (no state, no torque) under the latched e-stop; whether "
                               f"the {self.new} publishes is unknown (see plant/active)", "take_over")
        if self.why.startswith("step 1"):  # the old plant answered nothing at all: it may never have heard a request
            return Done(False, f"{self.why}, and the {self.old} did not answer the resume either within {seconds:g} s "
                               f"(whether it stood down is unknown: see plant/active)", "stand_down")
        return Done(False, f"{self.why}, and the resume of the {self.old} was not confirmed within {seconds:g} s: "
                           "no plant may be publishing; the e-stop stays latched", self._failed())

    def _failed(self) -> str:
        return "stand_down" if self.why.startswith("step 1") else "take_over"
