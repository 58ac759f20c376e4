"""Twin-versus-robot handover at run time: the rules both plants and `cushion switch` apply. Pure (stdlib only).

A run with a standby plant (`cushion run --plant twin --standby robot`, wall clock) has both plants up: the
*active* one publishes `state/plant` and drives the wheels, the *standby* one publishes nothing on
`state/plant`, applies no torque (the bridge stays unarmed, its axes IDLE) and answers its diagnostics. Which
one is active is the latched `plant/active` (plant, epoch), published by the plant that became active and
signed with the deployment key. A handover to the other plant, epoch n = the current epoch + 1:

1. `stand_down(n)` to the active plant A. A refuses unless it is at rest (|v| < REST_SPEED, |θ̇| < REST_RATE,
   `services.common.limits`) with its e-stop latched; else it stops publishing `state/plant` and answers with
   its last published state (pose, velocity, stamp) — the answer leaves after its last state.
2. `take_over(n, X, Ẋ)` to the standby plant B, seeded with A's last state: B latches its e-stop, starts from
   that pose, publishes `plant/active` (B, n) and then its states, and answers. Motion resumes only after a
   deliberate, authenticated e-stop reset.
3. A timeout: stand-down unanswered → `resume(n + 1)` to A (A stays, or again becomes, active; B was never
   told). Take-over unanswered → `abort(n)` to B (B stands down if it had taken over, and refuses epoch n from
   then on); only once B confirms is A told to `resume(n + 1)`. Unconfirmed: both stay stopped under e-stop.
   Never are both publishing. With no plant publishing (an unconfirmed step), `resume` to a plant that stood
   down makes it active again (`cushion switch` sends it when it hears no plant state at all).

Every step is authenticated (HMAC with the deployment key, `services.common.auth`) and fresh (its stamp newer
than the last accepted from its source, within `auth.HORIZON_S` of the plant's clock), so a session without
the key cannot switch plants; every answer is signed by the plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .limits import REST_RATE, REST_SPEED

#: The plants (`PlantState.source`) and the service that is each on the bus.
PLANT_SERVICE = {"twin": "twin", "robot": "bridge"}
#: The other plant of each.
OTHER = {"twin": "robot", "robot": "twin"}


def motion_refusal(Xdot) -> str | None:
    """Why a plant moving at Ẋ (m/s, m/s, rad/s) is not at rest for a handover, or None."""
    v, w = math.hypot(float(Xdot[0]), float(Xdot[1])), abs(float(Xdot[2]))
    parts = []
    if not v < REST_SPEED:
        parts.append(f"|v| {v:.3f} m/s >= {REST_SPEED:g} m/s")
    if not w < REST_RATE:
        parts.append(f"|θ̇| {w:.3f} rad/s >= {REST_RATE:g} rad/s")
    return f"moving ({', '.join(parts)}): a handover needs the robot at rest" if parts else None


ESTOP_REFUSAL = "the e-stop is not engaged: engage it first (cushion estop), a handover needs it latched"


def refusals(Xdot, estop: bool) -> list[str]:
    """Every reason a plant at Ẋ with its e-stop latched (estop) may not hand over (empty: it may)."""
    out = [r for r in (motion_refusal(Xdot),) if r]
    if not estop:
        out.append(ESTOP_REFUSAL)
    return out


# -- signed fields (the tags of services.common.auth) -----------------------------------------

def active_fields(robot: str, msg) -> tuple[object, ...]:
    return ("plant/active", robot, int(msg.stamp_ns), int(msg.seq), str(msg.plant), int(msg.epoch))


def switch_fields(robot: str, msg) -> tuple[object, ...]:
    # The seed pose counts: a forged seed would start the new plant elsewhere (repr keeps every float exact).
    return ("plant/switch", robot, int(msg.stamp_ns), int(msg.seq), str(msg.step), str(msg.plant), int(msg.epoch),
            *(repr(float(v)) for v in (*msg.X, *msg.Xdot)), str(msg.source))


def handover_fields(robot: str, msg) -> tuple[object, ...]:
    return ("plant/handover", robot, int(msg.stamp_ns), int(msg.seq), str(msg.plant), str(msg.step),
            int(msg.epoch), int(msg.request_ns), bool(msg.ok), *(repr(float(v)) for v in (*msg.X, *msg.Xdot)),
            int(msg.state_ns))


# -- the plant's side ---------------------------------------------------------------------------

@dataclass
class PlantRole:
    """One plant's part in the handovers: active or not, the newest epoch it knows, the epochs it voided.

    plant: "twin" | "robot"; active: it publishes state/plant and may drive; epoch: the epoch of the newest
    plant/active it knows (its own or the other's); stood_down: the epoch it stood down for (awaiting the
    other's take-over, or a resume); voided: epochs up to this one were aborted here (no take-over).
    """

    plant: str
    active: bool
    epoch: int = 0
    stood_down: int | None = None
    voided: int = -1

    def judge(self, step: str, epoch: int, *, estop: bool, Xdot, seed_Xdot=(0.0, 0.0, 0.0)) -> str | None:
        """Why this plant refuses the (authenticated, fresh) request `step` for `epoch`, or None; a request
        it accepts is then carried out with `apply`. estop, Xdot: its own latch and velocity now."""
        if step == "stand_down":
            if not self.active:
                return f"the {self.plant} is not the active plant"
            if epoch <= self.epoch:
                return f"epoch {epoch} is not newer than the active epoch {self.epoch}"
            why = refusals(Xdot, estop)
            return "; ".join(why) if why else None
        if step == "take_over":
            if self.active:
                return f"the {self.plant} is the active plant already"
            if epoch <= max(self.epoch, self.voided):
                return f"epoch {epoch} is not newer than epoch {max(self.epoch, self.voided)} (active or aborted)"
            moving = motion_refusal(seed_Xdot)
            return f"the seed state is {moving}" if moving else None
        if step == "abort":
            return None  # always possible: it only ever stops this plant
        if step == "resume":
            if not self.active and self.stood_down is None:
                return f"the {self.plant} did not stand down: nothing to resume"
            if epoch <= self.epoch:
                return f"epoch {epoch} is not newer than epoch {self.epoch}"
            return None
        return f"unknown step {step!r}"

    def apply(self, step: str, epoch: int) -> str:
        """Carry out an accepted request; returns what the plant must do: "stop" (stop publishing, no torque),
        "start" (latch the e-stop, take the seed, publish plant/active and then its states), "announce"
        (latch the e-stop, publish plant/active and its states again, from its own last state) or "none"."""
        if step == "stand_down":
            self.active, self.stood_down = False, epoch
            return "stop"
        if step == "take_over":
            self.active, self.epoch, self.stood_down = True, epoch, None
            return "start"
        if step == "abort":
            self.voided = max(self.voided, epoch)
            if self.active and self.epoch == epoch:  # it took over at the aborted epoch: it stands down again
                self.active = False
                return "stop"
            return "none"
        if step == "resume":
            self.active, self.epoch, self.stood_down = True, epoch, None
            return "announce"
        raise ValueError(step)

    def on_active(self, plant: str, epoch: int) -> str:
        """A verified plant/active on the bus: learn the epoch. Another plant named active at a newer epoch
        than ours while we are active cannot happen in the protocol; if it does, this plant stands down
        ("stop"): better none publishing than two."""
        if epoch <= self.epoch:
            return "none"
        self.epoch = epoch
        if plant != self.plant:  # stood_down stays: after an aborted take-over this plant may still resume
            if self.active:
                self.active = False
                return "stop"
        return "none"
