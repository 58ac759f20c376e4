"""Safety monitor core: sources, rules and the latched e-stop, with no I/O.

Modelled on nav2's collision monitor: the monitor holds *sources* (the
newest plant state, the newest stamp of every watched key, the liveliness
of the critical services) and evaluates small *rules* over them after every
input; each rule yields findings with an action, and the most severe action
wins:

- ThetaRateRule: |θ̇| of the best source (today `state/plant` Ẋ[2], the
  only one; an estimator's would be a second source, named in the status)
  against a + tolerance. A violation is
  flagged on the very sample whose |θ̇| exceeds a + tol. Running peak,
  violation count (samples over a + tol), worst event (stamp of the peak)
  and the stamp of the crossing that started each episode.
- CollisionRule: `SimTruth.collision` (`sim/truth`, what only a simulator knows: the twin's in a world,
  every tick just before its state, so a collision latches by the verdict on that state or the next; the
  simulated ODrive's at 100 Hz). The robot's encoders know no obstacle, so
  without `sim/truth` collisions are not observed, and the status says so (`SafetyStatus.collisions`,
  "unobserved"): `MonitorParams.collisions` "none" (the real robot) ignores `sim/truth`; "truth" (a
  simulated plant) expects it and reports "lost" (DEGRADED, tag `sim/truth:lost`) when the plant's states
  run on for longer than `truth_timeout_s` of wall time past the newest truth (or its first state, with
  none yet); "auto" (default) judges it once it appears and reports its loss after that.
- GainsRule: every `control/gains` re-checked with the same pure check the
  controller runs before it adopts (services/gains/verify.py), against the
  monitor's own a, m_nom and load interval: an uncertified offer is reported
  (DEGRADED, in `SafetyStatus.degraded`), a controller whose diagnostics say
  it runs a received set found uncertified is a STOP.
- StalenessRule: a run-clock deadline per input key, judged against the
  newest plant-state stamp (in sim lockstep wall time says nothing about the
  data), e.g. `cmd/wheels` 0.1 s, `plan/reference` 0.3 s, and confirmed by a
  short wall-clock slack (samples of different publishers can arrive
  reordered in bursts; see MonitorParams.stale_wall_slack_s); and for the plant
  state itself a wall-clock deadline: no plant state (re-sends included) for
  longer than `state_wall_timeout_s` of wall time means the plant is gone
  and the monitor is blind, which is "invalid source" and a stop. On the
  sim clock a silent plant is usually a stalled loop, not a dead plant: the
  twin waits for the command of its newest tick, the controller for the
  reference sample its source promised, so the reason names the first link
  of that chain whose sample is missing (the promised `plan/reference`, the
  `state/estimate` of the tick with camera feedback, the `cmd/wheels` of the
  tick), and "plant gone" only when every one of them is there. A key
  whose producer is critical must flow once the plant runs (judged from
  the first plant state, after `missing_grace_s` of wall time for a key
  never seen, so a monitor joining a running bus is not fooled by its own
  subscriptions arriving one after the other); an optional key is watched
  once it has appeared.
- LivelinessRule: a critical service whose liveliness token vanishes is
  lost at once (a plant after `finish_grace_s`, see MonitorParams). A
  token proves the zenoh runtime, not the Python loop: the data deadlines
  above are the real heartbeat, tokens give fast notice of a crash (and,
  with the services' 1 s zenoh lease, of a frozen process within ~1 s).
  Zenoh aggregates tokens of one name: while a second session (a stranger's)
  holds `alive/controller`, the real controller's death shows no vanished
  token at all, so the data deadlines and the stalled-loop diagnosis above
  are what catch it. A critical service never seen alive within
  `missing_grace_s` of wall time after the plant started is missing. A
  service that declared itself "done" (its diagnostics) before its token
  went has finished, not been lost; once the plant has finished nothing can
  move, and losses are reported but no longer stop. A "done" is an
  exemption, so it must be proven (`on_diag`): the node verifies its tag
  (the deployment key, `services.common.auth`) and says so (`Diag.verified`);
  a plant's "done" counts once its stamp is the run's end (the monitor has
  seen the plant's states up to it, and it is within `auth.HORIZON_S` of the
  run's clock), anyone else's only after the plant's.
- TrackingRule: the lie the data tells when every message is fresh: the
  state against the reference the controller tracks (the newest
  `plan/reference`, extrapolated to the state's stamp with `reference_at`,
  as the controller does). |(x, y) − (x_d, y_d)|, |wrap(θ − θ_d)| and their
  rates beyond a bound (`Tracking`): DEGRADED at once, STOP once beyond for
  longer than `Tracking.hold_s` on the run's clock; the reason names the
  error and the bound. Forged gains (Kp = Kd ≈ 0) or a controller that
  ignores its references leave the robot off the path with every deadline
  met. Judged only while the reference is fresh, not "stop", and no e-stop
  is latched or reported by the plant; where judging resumes (after a stop
  the reference has moved on and the controller re-anchors, see
  `services/controller/core.py` Anchor) each bound is widened by twice the
  error at the resume until every error is back within its own bound.
- EstimateRule: the estimator coasts (camera feedback), see MonitorParams.
- ResidualRule: the shadow twin (`shadow/residual`, services/shadow) finds a wheel force that no load in
  the load range explains (a jammed or slipping wheel) beyond `Residual.wheel_force_n` in every valid
  window for at least `Residual.hold_s` on the run's clock: STOP, the reason naming the residual and
  the wheel; beyond it at all: DEGRADED.

The active plant: in a run with a standby plant (`cushion switch`) the latched `plant/active` (verified by
the node: its tag) names the plant that drives. The monitor then counts only that plant's states (a
`state/plant` whose `source` is another plant is rejected and counted, `foreign_states`), reports it
(`SafetyStatus.plant`), takes its finish as the plant's, and reports the standby plant's loss without a stop.

Stamps are judged before they move anything (`services.common.stamps`):
one `state/plant` stamped more than `state_horizon_s` ahead of the newest
state (sim; wall clock: of the receipt time) is rejected and counted, and
only a second state that continues from it moves the run's clock there (a
genuine jump); any other input stamped beyond the horizon of the run's clock
is rejected too (it would stay "fresh" for ever), and so is a reference that
promises its next sample beyond it.

Actions: OK < DEGRADED < STOP. In `enforce` mode a STOP latches the e-stop
with the reason of the first STOP finding (rules in the order above); only
an explicit, authenticated reset from an allowed source (`reset_sources`,
default ["user"]; `Sample.verified`: the node checked its tag and freshness)
clears it, and if the cause persists it latches again at once. Any other
reset (not authenticated, or from another source, the monitor's own name
included) is refused, counted, and (enforce) answered by re-publishing the
engaged e-stop, so that a receiver that saw the reset sees the e-stop again.
The monitor tells its own echo by its tag (`Sample.own`), never by name. In `observe` mode the monitor reports the
same findings and never publishes an e-stop; its `estop` field then shows
the bus e-stop as the monitor accepts it (engaged by anyone, reset only by
an allowed source).

Status (`SafetyStatus`) is emitted on every change of (latched, latch
reason, set of finding tags) and whenever the run's clock crosses a multiple
of `status_period_s` (10 Hz), plus a wall-clock heartbeat while the run's
clock stands still (sim paused).

Clocks: stamps are ns on the run's clock; `wall_s` arguments are monotonic
wall seconds, supplied by the node (the wall time the sample was received).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from functools import cached_property
from typing import Literal

from schemas import (
    EStop,
    Gains,
    Load,
    Message,
    PlantActive,
    PlantState,
    Reference,
    SafetyStatus,
    ShadowResidual,
    SimTruth,
    StateEstimate,
)
from services.common import registry
from services.common.auth import HORIZON_S
from services.common.handover import PLANT_SERVICE
from services.common.limits import A_SAFE
from services.common.reference import RefSample, wrap_angle
from services.common.stamps import STATE_HORIZON_S, state_rejection
from services.common.timeouts import default_timeout
from services.gains.verify import GainRequirements, check_gains

#: Which services produce which input key (a key is critical if any producer is), from the registry;
#: the plant's producers include the motor bridge, declared there though not implemented yet.
PRODUCERS: dict[str, tuple[str, ...]] = {
    key: registry.producers(key)
    for key in ("state/plant", "cmd/wheels", "plan/reference", "sense/ranges", "state/estimate")}
PLANT_PRODUCERS = PRODUCERS["state/plant"]

_SERVICE_RE = re.compile(r"^[a-z0-9_]+$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.:/-]{1,64}$")
TEXT_MAX = 512


class Action(IntEnum):
    """What a finding asks for; the most severe wins."""

    OK = 0
    DEGRADED = 1
    STOP = 2


# -- parameters ----------------------------------------------------------------------

@dataclass(frozen=True)
class Deadlines:
    """Run-clock staleness deadlines (s) per input key, against the newest plant-state stamp.

    0 disables a key. `state_plant` counts only where the run's clock moves
    without plant states (wall clock); in sim the wall deadline
    `MonitorParams.state_wall_timeout_s` covers the plant.
    """

    state_plant: float = 0.1
    cmd_wheels: float = 0.1
    plan_reference: float = 0.3
    sense_ranges: float = 0.3
    state_estimate: float = 0.0  # camera feedback (`--feedback camera`): 0.1

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and 0 <= v <= 60):
                raise ValueError(f"deadlines.{f.name} must be in [0, 60] s (0 = off), got {v}")

    def items(self) -> Iterator[tuple[str, float]]:
        """(relative key, deadline s) for every watched key."""
        for f in fields(self):
            v = getattr(self, f.name)
            if v > 0:
                yield f.name.replace("_", "/", 1), v


@dataclass(frozen=True)
class Tracking:
    """Bounds of the tracking-error rule (TrackingRule), on the errors e = X − X_d and ė = Ẋ − Ẋ_d.

    position_m: |(e_x, e_y)| (m); heading_rad: |wrap(e_θ)| (rad); position_rate_mps: |(ė_x, ė_y)| (m/s);
    heading_rate_radps: |ė_θ| (rad/s); 0 switches one off. Beyond a bound: DEGRADED at once, STOP once
    beyond it for longer than hold_s on the run's clock (s). ref_age_s: the rule judges only while the
    newest reference is this fresh: the state's stamp at most ref_age_s past the reference's stamp or the
    sample it promised (s); a staler reference is the staleness rule's, and the controller stops then.

    The defaults, against the peaks of clean runs on the sim clock (the same four errors, the state
    against the newest reference before it): eq28 --gains paper-safe 0.055 m, 0.219 rad (the heading step
    at 35 s), 0.50 m/s (the speed step at the path's end), 0.090 rad/s; eq13-step paper-safe 0.649 rad
    (its heading step, above 0.5 rad for 0.65 s; in-process simulator); paper-sim and clutter (fuzzy
    planner) 0.6 mm, ~0 rad, 0.0024 m/s, ~0 rad/s. So 0.25 m, 0.75 rad, 1 m/s, 1 rad/s held for 1 s
    leave a clean run a margin of 4.5x, 1.15x (on a step that lasts 0.65 s), 2x, 11x; forged gains
    Kp = Kd ≈ 0 on eq28 leave the robot 1.66 m off the path.
    """

    position_m: float = 0.25
    heading_rad: float = 0.75
    position_rate_mps: float = 1.0
    heading_rate_radps: float = 1.0
    hold_s: float = 1.0
    ref_age_s: float = 0.3

    def validate(self) -> None:
        for name, hi in (("position_m", 100.0), ("heading_rad", math.pi), ("position_rate_mps", 100.0),
                         ("heading_rate_radps", 100.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"tracking.{name} must be in [0, {hi:g}] (0 = off), got {v}")
        for name in ("hold_s", "ref_age_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 60):
                raise ValueError(f"tracking.{name} must be in (0, 60] s, got {v}")

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """The four bounds in TRACK_ERRORS order."""
        return (self.position_m, self.heading_rad, self.position_rate_mps, self.heading_rate_radps)


@dataclass(frozen=True)
class Residual:
    """Bounds of the residual rule (ResidualRule) on `ShadowResidual.unexplained_max`, the wheel force (N) no load
    explains. wheel_force_n: the bound (N, 0 = off); hold_s: beyond it in every valid window for this long on the
    run's clock (s) is a STOP (from the first window beyond to the newest).

    Measured with the simulated ODrive on the shuttle path: a clean run at 60 kg peaked at 3.4 N on a loaded
    machine (late encoder frames), a wrong load (15 kg against the assumed 60) is explained away (0.1 N), a wheel
    jammed with 20 N shows 16-20 N (tests/integration/test_shadow.py). On the robot, set it above its clean peak.
    """

    wheel_force_n: float = 10.0
    hold_s: float = 0.1

    def validate(self) -> None:
        if not (math.isfinite(self.wheel_force_n) and 0 <= self.wheel_force_n <= 1e6):
            raise ValueError(f"residual.wheel_force_n must be in [0, 1e6] N (0 = off), got {self.wheel_force_n}")
        if not (math.isfinite(self.hold_s) and 0 <= self.hold_s <= 60):
            raise ValueError(f"residual.hold_s must be in [0, 60] s, got {self.hold_s}")


#: The tracking errors, in the order of Tracking.bounds: (tag, what, unit).
TRACK_ERRORS = (("position", "|(x, y) − (x_d, y_d)|", "m"), ("heading", "|θ − θ_d|", "rad"),
                ("position_rate", "|(ẋ, ẏ) − (ẋ_d, ẏ_d)|", "m/s"), ("heading_rate", "|θ̇ − θ̇_d|", "rad/s"))


@dataclass(frozen=True)
class MonitorParams:
    """Safety monitor parameters (defaults: the paper's a, fail-safe enforce).

    a: safe angular velocity (rad/s); tolerance: a sample violates when
    |θ̇| > a + tolerance (rad/s); mode: observe (report only) or enforce
    (latch the e-stop); critical: services whose loss (token gone, data
    stale) stops the robot; reset_sources: EStop sources allowed to reset;
    status_period_s: status period on the run's clock (s); heartbeat_wall_s:
    status at least this often in wall time while the run's clock stands
    still (s); state_wall_timeout_s: no plant state for this long in wall
    time = the plant is gone (s): above the twin's 0.25 s re-send period
    plus the stalls seen on a loaded two-core VM (up to ~0.2 s); stale_wall_slack_s:
    an input is stale only when it is past its run-clock deadline *and*
    nothing newer has arrived for this long in wall time (s): under
    backpressure the router delivers one publisher's samples in a burst
    ahead of another's (seen here: 20 plant states, 0.1 s of run clock,
    ahead of the commands that came before them), so the run-clock age alone
    would trip on a healthy loop; missing_grace_s:
    wall time after the first plant state within which every critical
    service must have shown its token (s); estop_confirm_s: the plant must
    report the e-stop (`PlantState.estop`) within this much time of the
    latch, on the run's clock and in wall time (a sim plant without a
    commander runs far faster than real time), else the monitor publishes
    it again (s, 0 = off);
    clock_restart_s: a plant stamp this far behind the newest one starts a
    new run clock instead of being dropped as a duplicate (s);
    finish_grace_s: how long a *plant's* vanished token waits for its "done"
    diagnostics (wall s): a service's final status travels at data priority
    and can be overtaken by its token's undeclaration (seen here at the end
    of a run); losing any other critical service stops at once; name: the
    monitor's EStop source (its own messages are ignored on receipt);
    max_degraded_s: the estimator's state (`state/estimate`, camera
    feedback) may be degraded (coasting without camera poses) for this long
    on the run's clock before it counts as lost and stops (s); until then it
    is reported as a degraded source; state_horizon_s: how far ahead of the
    run's clock a stamp may lie (s, `services.common.stamps`); tracking: the
    tracking-error rule's bounds (`Tracking`); residual: the shadow residual rule's (`Residual`).
    m_nom (kg), load_range (kg): the controller's nominal load and the true loads every
    `control/gains` must be certified for until a `control/load` report narrows them (the
    GainsRule re-checks each certificate itself, services/gains/verify.py).
    """

    a: float = A_SAFE
    tolerance: float = 0.0
    mode: Literal["observe", "enforce"] = "enforce"
    critical: tuple[str, ...] = ("twin", "controller")
    reset_sources: tuple[str, ...] = ("user",)
    status_period_s: float = 0.1
    heartbeat_wall_s: float = 1.0
    state_wall_timeout_s: float = default_timeout("monitor")  # its nesting: services.common.timeouts.NESTING
    stale_wall_slack_s: float = 0.25
    missing_grace_s: float = 1.0
    estop_confirm_s: float = 0.5
    clock_restart_s: float = 1.0
    finish_grace_s: float = 0.1
    name: str = "monitor"
    max_degraded_s: float = 2.0
    state_horizon_s: float = STATE_HORIZON_S
    deadlines: Deadlines = field(default_factory=Deadlines)
    m_nom: float = 60.0
    load_range: tuple[float, float] = (0.0, 75.0)
    tracking: Tracking = field(default_factory=Tracking)
    residual: Residual = field(default_factory=Residual)
    collisions: Literal["auto", "truth", "none"] = "auto"
    truth_timeout_s: float = 0.5

    def validate(self) -> MonitorParams:
        if not (math.isfinite(self.a) and 0 < self.a <= 10):
            raise ValueError(f"a must be in (0, 10] rad/s, got {self.a}")
        if not (math.isfinite(self.tolerance) and 0 <= self.tolerance <= 10):
            raise ValueError(f"tolerance must be in [0, 10] rad/s, got {self.tolerance}")
        if self.mode not in ("observe", "enforce"):
            raise ValueError(f"mode must be observe or enforce, got {self.mode!r}")
        if self.collisions not in ("auto", "truth", "none"):
            raise ValueError(f"collisions must be auto, truth or none, got {self.collisions!r}")
        for svc in self.critical:
            if not _SERVICE_RE.match(svc):
                raise ValueError(f"critical service name {svc!r} is not a service name ([a-z0-9_]+)")
        if not self.reset_sources:
            raise ValueError("reset_sources must name at least one source (else nothing can clear the e-stop)")
        for src in (*self.reset_sources, self.name):
            if not _NAME_RE.match(src):
                raise ValueError(f"source name {src!r} must be 1-64 of [A-Za-z0-9_.:/-]")
        if self.name in self.reset_sources:
            raise ValueError(f"the monitor ({self.name!r}) cannot be one of its own reset_sources")
        for name in ("status_period_s", "heartbeat_wall_s", "state_wall_timeout_s", "stale_wall_slack_s",
                     "missing_grace_s", "clock_restart_s", "max_degraded_s", "state_horizon_s", "truth_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 3600):
                raise ValueError(f"{name} must be in (0, 3600] s, got {v}")
        if not (math.isfinite(self.finish_grace_s) and 0 <= self.finish_grace_s <= 5):
            raise ValueError(f"finish_grace_s must be in [0, 5] s, got {self.finish_grace_s}")
        if not (math.isfinite(self.estop_confirm_s) and 0 <= self.estop_confirm_s <= 3600):
            raise ValueError(f"estop_confirm_s must be in [0, 3600] s (0 = off), got {self.estop_confirm_s}")
        self.deadlines.validate()
        self.tracking.validate()
        self.residual.validate()
        self.gain_requirements  # noqa: B018 - builds and validates them
        return self

    @cached_property
    def gain_requirements(self) -> GainRequirements:
        """What a gain set must be certified for: our a (a_plan 0.8 a, the gain manager's), m_nom, loads."""
        return GainRequirements(a=float(self.a), a_plan=0.8 * float(self.a), m_nom=float(self.m_nom),
                                loads=tuple(map(float, self.load_range))).validate()

    @cached_property
    def horizon_ns(self) -> int:
        """state_horizon_s in ns."""
        return round(self.state_horizon_s * 1e9)

    @property
    def limit(self) -> float:
        """The violation threshold a + tolerance (rad/s)."""
        return self.a + self.tolerance

    def is_critical(self, rel: str) -> bool:
        return any(s in self.critical for s in PRODUCERS.get(rel, ()))

    @cached_property
    def watch_table(self) -> tuple[tuple[str, float, int, tuple[str, ...], bool], ...]:
        """(key, deadline s, deadline ns, producers, critical) per watched input, computed once."""
        return tuple((rel, s, round(s * 1e9), PRODUCERS.get(rel, ()), rel == "state/plant" or self.is_critical(rel))
                     for rel, s in self.deadlines.items())

    @property
    def watched_services(self) -> tuple[str, ...]:
        """Services whose liveliness and diagnostics the monitor follows."""
        return tuple(dict.fromkeys((*self.critical, *PLANT_PRODUCERS)))


# -- state ---------------------------------------------------------------------------

@dataclass(frozen=True)
class ThetaStats:
    """The θ̇ rule's running figures (rad/s, stamps in ns on the run's clock).

    over: the newest sample is over a + tol; episode_ns / episode_value: the
    sample that crossed into the current (or last) episode; first_violation_ns:
    the first crossing of the run.
    """

    theta_dot: float = 0.0
    source: str = "none"
    stamp_ns: int | None = None
    samples: int = 0
    peak: float = 0.0
    worst_stamp_ns: int = 0
    violations: int = 0
    over: bool = False
    episode_ns: int | None = None
    episode_value: float = 0.0
    first_violation_ns: int | None = None


#: A gain set's identity: (kp, kd) per axis.
GainsKey = tuple[tuple[float, ...], tuple[float, ...]]
#: How many certified and uncertified gain sets the monitor remembers (bounded against a flood).
GAINS_MEMORY = 16


@dataclass(frozen=True)
class GainsSeen:
    """What the GainsRule knows: every `control/gains` re-checked, and the gains the controller says it runs.

    latest_ok / latest_source / latest_reason: the newest control/gains message, its verdict and
    first failure; certified, uncertified: the newest GAINS_MEMORY sets of each verdict (key, source,
    reason); loads (kg): the loads a set must be certified for (None = MonitorParams.load_range);
    running: the controller's gains from its diagnostics (key, received from control/gains or not);
    checked, refused: counts of messages checked and found uncertified.
    """

    latest_ok: bool | None = None
    latest_source: str = ""
    latest_reason: str = ""
    certified: tuple[GainsKey, ...] = ()
    uncertified: tuple[tuple[GainsKey, str, str], ...] = ()
    loads: tuple[float, float] | None = None
    running: tuple[GainsKey, bool] | None = None
    checked: int = 0
    refused: int = 0


@dataclass(frozen=True)
class TrackStats:
    """The tracking rule's figures, each a tuple in TRACK_ERRORS order (units m, rad, m/s, rad/s).

    errors: the newest state's errors (None: not judged at that state, see TrackingRule); stamp_ns:
    that state's stamp; since_ns: where each error's current episode beyond its bound began (run
    clock ns, None: within); widen: added to each bound while resuming (None: not resuming); peaks:
    the largest error judged; episodes: episodes that began (any error crossing its bound).
    """

    errors: tuple[float, float, float, float] | None = None
    stamp_ns: int | None = None
    since_ns: tuple[int | None, ...] = (None, None, None, None)
    widen: tuple[float, float, float, float] | None = None
    peaks: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    episodes: int = 0


@dataclass(frozen=True)
class MonitorState:
    """Everything the monitor knows; replaced, never mutated, by the step functions."""

    theta: ThetaStats = ThetaStats()
    collision: bool = False
    collision_ns: int | None = None
    collision_clearance: float | None = None
    collisions: int = 0
    truth_wall_s: float | None = None     # wall time of the newest sim/truth (the collision rule's source)
    truths: int = 0
    plant_estop: bool = False
    now_ns: int | None = None             # the run's clock: newest plant stamp (or wall-clock run time)
    first_state_ns: int | None = None
    newest_state_ns: int | None = None
    wall_s: float | None = None           # newest wall time seen
    state_wall_s: float | None = None     # wall time of the last plant state (re-sends included)
    first_state_wall_s: float | None = None
    last_ns: Mapping[str, int] = field(default_factory=dict)      # newest stamp per key
    last_wall_s: Mapping[str, float] = field(default_factory=dict)  # wall time it arrived
    alive: Mapping[str, bool] = field(default_factory=dict)
    finished: frozenset[str] = frozenset()
    pending_done: Mapping[str, int] = field(default_factory=dict)  # a plant's proven "done" ahead of its states
    lost_wall_s: Mapping[str, float] = field(default_factory=dict)  # wall time each token vanished
    latched: bool = False
    latch_reason: str = ""
    latch_by: str = ""
    latch_ns: int | None = None
    assert_ns: int | None = None          # run clock of our last engaged e-stop (for the plant's confirmation)
    assert_wall_s: float | None = None    # and its wall time
    latches: int = 0
    resets: int = 0
    refused_resets: int = 0
    reasserts: int = 0
    duplicates: int = 0
    clock_restarts: int = 0
    estimate_degraded: bool = False
    estimate_degraded_ns: int | None = None  # stamp where the current degraded episode began
    estimate_reason: str = ""
    estimate_episodes: int = 0
    gains: GainsSeen = GainsSeen()
    next_status_ns: int | None = None
    status_wall_s: float | None = None
    signature: tuple | None = None
    ref: RefSample | None = None          # the newest accepted reference (tracking rule, stalled-loop diagnosis)
    track: TrackStats = TrackStats()
    jump_ns: int | None = None            # a state rejected as beyond the horizon: a second one after it confirms
    residual: ShadowResidual | None = None  # the shadow's newest residual (ResidualRule)
    residual_since_ns: int | None = None  # the first window of the current run of windows beyond the bound
    residual_peak: float = 0.0            # the largest unexplained wheel force judged (N)
    rejected_future: int = 0              # inputs rejected as stamped beyond the horizon
    active: str = ""                      # the active plant (plant/active: "twin" | "robot"), "" if none
    active_epoch: int = -1
    foreign_states: int = 0               # state/plant samples from a plant that is not the active one

    @property
    def plant_finished(self) -> bool:
        if self.active:
            return PLANT_SERVICE[self.active] in self.finished
        return any(s in self.finished for s in PLANT_PRODUCERS)

    def standby_plant(self, service: str) -> bool:
        """Whether `service` is a plant that is not the active one (a run with a standby plant)."""
        return bool(self.active) and service in PLANT_PRODUCERS and service != PLANT_SERVICE[self.active]


@dataclass(frozen=True)
class Outputs:
    """What one step asks the node to do: publish a status, latch an e-stop, log events."""

    status: SafetyStatus | None = None
    estop: EStop | None = None
    events: tuple[str, ...] = ()
    rejected: tuple[tuple[str, str], ...] = ()  # (key, why) per input refused: the node counts them


@dataclass(frozen=True)
class Finding:
    """One rule's verdict. tag: stable identity (e.g. `controller:lost`); degraded: about a source's health."""

    rule: str
    action: Action
    tag: str
    reason: str
    degraded: bool = False


# -- input events (what the node hands over, in order) ---------------------------------

@dataclass(frozen=True)
class Sample:
    """A decoded message on relative key `rel`, received at wall_s; run_ns: wall-clock runs only.

    For an EStop the node's verdict on its tag: verified (a valid, fresh tag under the deployment
    key), own (a tag this monitor produced: its own echo).
    """

    rel: str
    msg: Message
    wall_s: float
    run_ns: int | None = None
    verified: bool = False
    own: bool = False


@dataclass(frozen=True)
class Alive:
    """A liveliness token of `service` appeared (alive=True) or vanished."""

    service: str
    alive: bool
    wall_s: float


@dataclass(frozen=True)
class Diag:
    """A service's diagnostics state (`ServiceStatus.state`); verified: its tag is valid under the
    deployment key (the node checks); stamp_ns: its stamp (the service's clock, ns)."""

    service: str
    state: str
    wall_s: float
    verified: bool = False
    stamp_ns: int = 0


@dataclass(frozen=True)
class Tick:
    """Time passes with no input (wall s; run_ns: the run's clock where it is wall time)."""

    wall_s: float
    run_ns: int | None = None


@dataclass(frozen=True)
class Running:
    """The gains the controller's diagnostics say it runs (received: adopted from control/gains)."""

    kp: tuple[float, float, float]
    kd: tuple[float, float, float]
    received: bool
    wall_s: float


Event = Sample | Alive | Diag | Tick | Running


# -- rules ---------------------------------------------------------------------------

class ThetaRateRule:
    """|θ̇| > a + tolerance on the newest sample of the best source: STOP."""

    name = "theta_rate"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        th = st.theta
        if th.over:
            yield Finding(self.name, Action.STOP, self.name,
                          f"theta_rate: |θ̇| {abs(th.episode_value):.4f} > a+tol {p.limit:.4f} rad/s "
                          f"from stamp_ns={th.episode_ns} ({th.source})")


class CollisionRule:
    """`sim/truth` says the footprint meets an obstacle: STOP. The truth a simulated run expects is lost: DEGRADED."""

    name = "collision"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        if st.collision:
            c = "" if st.collision_clearance is None else f", clearance {st.collision_clearance:.3f} m"
            yield Finding(self.name, Action.STOP, self.name,
                          f"collision: footprint meets an obstacle from stamp_ns={st.collision_ns}{c}")
        lapse = truth_lapse(st, p)
        if lapse is not None:
            yield Finding(self.name, Action.DEGRADED, "sim/truth:lost",
                          f"collision: no sim/truth for {lapse:.2f} s of wall time while the plant runs (timeout "
                          f"{p.truth_timeout_s:g} s): collisions not observed", degraded=True)


def truth_lapse(st: MonitorState, p: MonitorParams) -> float | None:
    """How long (wall s) the plant's states have run on past the newest `sim/truth` (past its first state with
    none yet), when that is over `truth_timeout_s` and the run expects the truth; else None. Measured against the
    states, not the wall: a stalled sim loop stalls both, and is the staleness rule's."""
    if (p.collisions == "none" or (p.collisions == "auto" and st.truth_wall_s is None)
            or st.state_wall_s is None or st.plant_finished):
        return None
    since = st.truth_wall_s if st.truth_wall_s is not None else st.first_state_wall_s
    lapse = st.state_wall_s - since
    return lapse if lapse > p.truth_timeout_s else None


def collisions_seen(st: MonitorState, p: MonitorParams) -> str:
    """`SafetyStatus.collisions`: "observed" (sim/truth judged), "unobserved" (none: the real robot, or none yet
    without --collisions truth), "lost" (expected, and lapsed)."""
    if p.collisions == "none":
        return "unobserved"
    if truth_lapse(st, p) is not None:
        return "lost"
    return "observed" if st.truth_wall_s is not None else "unobserved"


class LivelinessRule:
    """A critical service's token vanished (lost) or never appeared (missing): STOP."""

    name = "liveliness"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        for svc in p.critical:
            alive = st.alive.get(svc)
            if alive:
                continue
            if svc in st.finished:
                yield Finding(self.name, Action.DEGRADED, f"{svc}:done", f"{svc}: finished", degraded=True)
            elif alive is False and st.standby_plant(svc):  # drives nothing: a later handover to it is refused
                yield Finding(self.name, Action.DEGRADED, f"{svc}:lost",
                              f"liveliness: standby plant {svc} lost (its token vanished)", degraded=True)
            elif alive is False:
                gone = st.lost_wall_s.get(svc)
                waiting = (svc in PLANT_PRODUCERS and gone is not None and st.wall_s is not None
                           and st.wall_s - gone <= p.finish_grace_s)
                yield Finding(self.name, Action.DEGRADED if waiting else Action.STOP, f"{svc}:lost",
                              f"liveliness: critical service {svc} lost (its token vanished)", degraded=True)
            elif _past_grace(st, p):
                yield Finding(self.name, Action.STOP, f"{svc}:missing",
                              f"liveliness: critical service {svc} not alive while the plant runs", degraded=True)


def _past_grace(st: MonitorState, p: MonitorParams) -> bool:
    """The plant has run for missing_grace_s of wall time since the monitor saw it first.

    Until then a critical service or input that was never seen is not judged:
    a monitor joining a running bus needs a moment for its subscriptions and
    the liveliness history to arrive.
    """
    return (st.first_state_wall_s is not None and st.wall_s is not None
            and st.wall_s - st.first_state_wall_s > p.missing_grace_s)


class StalenessRule:
    """Inputs older than their deadline on the run's clock, and a plant silent in wall time."""

    name = "staleness"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        if (st.state_wall_s is not None and st.wall_s is not None
                and st.wall_s - st.state_wall_s > p.state_wall_timeout_s):
            silent = (f"no state/plant for {st.wall_s - st.state_wall_s:.2f} s of wall time "
                      f"(deadline {p.state_wall_timeout_s:g} s)")
            cause = stalled_on(st, p)
            if cause is None:
                yield Finding(self.name, Action.STOP, "state/plant:stale",
                              f"staleness: {silent}: plant gone, monitor blind", degraded=True)
            else:
                rel, what = cause
                who = "/".join(PRODUCERS.get(rel, ())) or "?"
                yield Finding(self.name, Action.STOP, f"{rel}:stale",
                              f"staleness: {rel} ({who}) silent: {what}; the loop waits for it, {silent}",
                              degraded=True)
            return
        if st.now_ns is None:
            return
        for rel, deadline, deadline_ns, producers, critical in p.watch_table:
            if rel == "state/plant" and st.active:
                if st.plant_finished:
                    continue
            elif st.finished and any(s in st.finished for s in producers):
                continue
            if rel == "state/plant":
                last, arrived = st.newest_state_ns, st.state_wall_s
            else:
                last, arrived = st.last_ns.get(rel), st.last_wall_s.get(rel)
                if last is None and critical and _past_grace(st, p):
                    last, arrived = st.first_state_ns, st.first_state_wall_s  # must flow once the plant runs
            if last is None:
                continue
            age = st.now_ns - last
            if age > deadline_ns and st.wall_s - arrived > p.stale_wall_slack_s:
                who = "/".join(producers) or "?"
                yield Finding(self.name, Action.STOP if critical else Action.DEGRADED, f"{rel}:stale",
                              f"staleness: {rel} ({who}) {age / 1e9:.3f} s old on the run's clock "
                              f"(deadline {deadline:g} s)", degraded=True)


def stalled_on(st: MonitorState, p: MonitorParams) -> tuple[str, str] | None:
    """Which input a stalled sim loop waits for: (key, what is missing), or None (every one is there).

    Upstream first, as the waits nest: the controller waits for the reference sample its source
    promised before it answers a tick, and (camera feedback) answers the estimator's state of the
    tick, not the plant's; the twin waits for the command of its newest tick.
    """
    t = st.newest_state_ns
    if t is None:
        return None
    ref = st.ref
    if ref is not None and 0 < ref.next_ns <= t:
        return "plan/reference", f"its sample promised for stamp_ns={ref.next_ns} has not come"
    if p.deadlines.state_estimate > 0 and st.last_ns.get("state/estimate", -1) < t:
        return "state/estimate", f"no state/estimate for the plant's tick stamp_ns={t}"
    last_cmd = st.last_ns.get("cmd/wheels")
    if last_cmd is None or last_cmd < t:
        newest = "none seen" if last_cmd is None else f"newest stamp_ns={last_cmd}"
        return "cmd/wheels", f"no command for the plant's tick stamp_ns={t} ({newest})"
    return None


class TrackingRule:
    """The state off the reference the controller tracks, beyond a bound: DEGRADED; for longer than hold_s: STOP.

    See the module docstring and `Tracking` for what is judged, when, and the bounds.
    """

    name = "tracking"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        tr, T = st.track, p.tracking
        if tr.errors is None:
            return
        for i, since in enumerate(tr.since_ns):
            if since is None:
                continue
            tag, what, unit = TRACK_ERRORS[i]
            held = (tr.stamp_ns - since) / 1e9
            yield Finding(self.name, Action.STOP if held > T.hold_s else Action.DEGRADED, f"tracking:{tag}",
                          f"tracking: {what} {tr.errors[i]:.3f} {unit} > bound {_bound(T, tr.widen, i):.3f} {unit} "
                          f"for {held:.3f} s (hold {T.hold_s:g} s) from stamp_ns={since}", degraded=True)


class EstimateRule:
    """The estimator coasts without camera poses: DEGRADED; for longer than max_degraded_s: STOP."""

    name = "estimate"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        if not st.estimate_degraded or st.estimate_degraded_ns is None:
            return
        since = (_now(st) - st.estimate_degraded_ns) / 1e9
        action = Action.STOP if since > p.max_degraded_s else Action.DEGRADED
        yield Finding(self.name, action, "state/estimate:degraded",
                      f"estimate: degraded for {since:.2f} s (limit {p.max_degraded_s:g} s): {st.estimate_reason}",
                      degraded=True)


class GainsRule:
    """Every control/gains is re-checked here, not taken on the controller's word.

    The newest control/gains uncertified: DEGRADED (tag `control/gains:uncertified`): an offer the
    controller must refuse, which endangers nothing while it does; a STOP here would let any session
    on the bus stop the robot with one message. The controller reports it runs a received set this
    monitor found uncertified: STOP (`controller:uncertified_gains`): |θ̇| ≤ a is no longer proven,
    and the θ̇ rule would only see the consequence. A received set the monitor never saw (its message
    may still be queued here): DEGRADED (`controller:unverified_gains`).
    """

    name = "gains"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        g = st.gains
        if g.latest_ok is False:
            yield Finding(self.name, Action.DEGRADED, "control/gains:uncertified",
                          f"gains: control/gains from {g.latest_source} is not certified ({g.latest_reason}); "
                          f"the controller must refuse it", degraded=True)
        if g.running is None or not g.running[1]:
            return
        key = g.running[0]
        bad = next((u for u in g.uncertified if u[0] == key), None)
        if bad is not None and key not in g.certified:
            yield Finding(self.name, Action.STOP, "controller:uncertified_gains",
                          f"gains: the controller runs uncertified gains from {bad[1]} Kp={key[0]} Kd={key[1]}: "
                          f"{bad[2]}", degraded=True)
        elif key not in g.certified:
            yield Finding(self.name, Action.DEGRADED, "controller:unverified_gains",
                          f"gains: the controller runs Kp={key[0]} Kd={key[1]}, not seen on control/gains",
                          degraded=True)


class ResidualRule:
    """The shadow twin finds a wheel force no load explains (a jammed or slipping wheel): DEGRADED; for hold_s: STOP."""

    name = "residual"

    def findings(self, st: MonitorState, p: MonitorParams) -> Iterator[Finding]:
        r, since = st.residual, st.residual_since_ns
        if r is None or since is None:
            return
        held = (r.stamp_ns - since) / 1e9
        yield Finding(self.name, Action.STOP if held >= p.residual.hold_s else Action.DEGRADED, "shadow/residual",
                      f"residual: wheel {r.wheel} unexplained force {r.unexplained_max:.1f} N > bound "
                      f"{p.residual.wheel_force_n:g} N for {held:.3f} s (hold {p.residual.hold_s:g} s) from "
                      f"stamp_ns={since}: a jammed or slipping wheel (shadow/residual)", degraded=True)


# Order matters: the first STOP names the latch. A stale or degraded source explains a tracking error.
RULES = (ThetaRateRule(), CollisionRule(), LivelinessRule(), StalenessRule(), EstimateRule(), TrackingRule(),
         GainsRule(), ResidualRule())




def evaluate(st: MonitorState, p: MonitorParams) -> list[Finding]:
    """Every rule's findings, most severe first (stable: rule order within an action).

    Once the plant has finished nothing can move: losses and stale inputs are
    then reported (DEGRADED) but do not stop.
    """
    out = [f for rule in RULES for f in rule.findings(st, p)]
    if st.plant_finished:
        out = [replace(f, action=Action.DEGRADED) if f.rule in ("liveliness", "staleness") else f for f in out]
    out.sort(key=lambda f: -f.action)
    return out


# -- step functions ---------------------------------------------------------------------

def _evolve(obj, **changes):
    """A copy of a frozen state dataclass with `changes` (like dataclasses.replace, ~20x cheaper).

    replace() re-runs __init__ over all ~40 fields (~30 µs here); the monitor
    does this several times per input at control rate, so it copies the
    instance dict instead. Field names are checked.
    """
    unknown = changes.keys() - _FIELD_NAMES[type(obj)]
    if unknown:
        raise TypeError(f"{type(obj).__name__} has no field {sorted(unknown)[0]!r}")
    new = object.__new__(type(obj))
    new.__dict__.update(obj.__dict__)
    new.__dict__.update(changes)
    return new


_FIELD_NAMES = {cls: frozenset(f.name for f in fields(cls)) for cls in (MonitorState, ThetaStats, GainsSeen,
                                                                            TrackStats)}


def initial_state(params: MonitorParams | None = None) -> MonitorState:
    """The state of a monitor that has seen nothing (params: for symmetry with the step functions)."""
    return MonitorState()


def step(st: MonitorState, ev: Event, p: MonitorParams) -> tuple[MonitorState, Outputs]:
    """Dispatch one input event to its handler."""
    if isinstance(ev, Sample):
        if isinstance(ev.msg, PlantState):
            return step_state(st, ev.msg, p, ev.wall_s, ev.run_ns)
        if isinstance(ev.msg, EStop):
            return on_estop(st, ev.msg, p, ev.wall_s, ev.verified, ev.own)
        if isinstance(ev.msg, StateEstimate):
            return on_estimate(st, ev.msg, p, ev.wall_s, ev.run_ns)
        if isinstance(ev.msg, Gains):
            return on_gains(st, ev.msg, p, ev.wall_s)
        if isinstance(ev.msg, Load):
            return on_load(st, ev.msg, p, ev.wall_s)
        if isinstance(ev.msg, Reference):
            return on_reference(st, ev.msg, p, ev.wall_s, ev.run_ns)
        if isinstance(ev.msg, PlantActive):
            return on_active(st, ev.msg, p, ev.wall_s, ev.verified)
        if isinstance(ev.msg, ShadowResidual):
            return on_residual(st, ev.msg, p, ev.wall_s, ev.run_ns)
        if isinstance(ev.msg, SimTruth):
            return on_truth(st, ev.msg, p, ev.wall_s, ev.run_ns)
        return on_key(st, ev.rel, ev.msg.stamp_ns, p, ev.wall_s, ev.run_ns)
    if isinstance(ev, Alive):
        return on_alive(st, ev.service, ev.alive, p, ev.wall_s)
    if isinstance(ev, Diag):
        return on_diag(st, ev.service, ev.state, p, ev.wall_s, ev.verified, ev.stamp_ns)
    if isinstance(ev, Tick):
        return tick_wall(st, ev.wall_s, p, ev.run_ns)
    if isinstance(ev, Running):
        return on_running(st, ev, p)
    raise TypeError(f"unknown monitor event {ev!r}")


def _advance(st: MonitorState, wall_s: float | None, run_ns: int | None) -> MonitorState:
    changes = {}
    if wall_s is not None and (st.wall_s is None or wall_s > st.wall_s):
        changes["wall_s"] = wall_s
    if run_ns is not None and (st.now_ns is None or run_ns > st.now_ns):
        changes["now_ns"] = run_ns
    return _evolve(st, **changes) if changes else st


def step_state(st: MonitorState, msg: PlantState, p: MonitorParams, wall_s: float,
               run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """One plant-state sample: θ̇ and collision rules, the run's clock, the plant's wall heartbeat.

    A sample stamped at or before the newest one is a re-send (the sim twin
    re-sends while it waits) or out of order: it proves the plant is there
    but is not counted again. A stamp more than clock_restart_s behind starts
    a new run clock (a new run on the same bus): deadlines start afresh, the
    latch holds, and peak and counts are the monitor's lifetime figures.
    A stamp more than state_horizon_s ahead (of the newest state; wall clock:
    of run_ns, the receipt time) is rejected and proves nothing; only a second
    one continuing from it (within the horizon) moves the clock there, as a
    restart does: one forged state captures nothing.
    """
    events: list[str] = []
    t = msg.stamp_ns
    st = _advance(st, wall_s, run_ns)
    if st.active and msg.source != st.active:
        st = _evolve(st, foreign_states=st.foreign_states + 1)
        state, out = _conclude(st, p, events)
        return state, replace(out, rejected=(("state/plant", f"state from {msg.source!r}, not the active plant "
                                                             f"{st.active!r} (epoch {st.active_epoch})"),))
    restart = None
    if run_ns is not None:
        why = state_rejection(t, None, "wall", run_ns, p.state_horizon_s)
    else:
        why = state_rejection(t, st.newest_state_ns, "sim", 0, p.state_horizon_s)
        if why is not None and st.jump_ns is not None and st.jump_ns < t <= st.jump_ns + p.horizon_ns:
            why, restart = None, f"run clock jumped ahead: stamp_ns={t} after {st.newest_state_ns}, confirmed"
    if why is not None:
        st = _evolve(st, jump_ns=t if run_ns is None else None, rejected_future=st.rejected_future + 1)
        state, out = _conclude(st, p, events)
        return state, replace(out, rejected=(("state/plant", why),))
    st = _evolve(st, state_wall_s=wall_s if st.state_wall_s is None else max(st.state_wall_s, wall_s),
                 first_state_wall_s=wall_s if st.first_state_wall_s is None else st.first_state_wall_s)
    if restart is None and st.newest_state_ns is not None and t <= st.newest_state_ns:
        if st.newest_state_ns - t <= round(p.clock_restart_s * 1e9):
            # A re-send of the newest tick may carry news (the e-stop arrived while the plant waited).
            pe = msg.estop if t == st.newest_state_ns else st.plant_estop
            return _conclude(_evolve(st, duplicates=st.duplicates + 1, plant_estop=pe), p, events)
        restart = f"run clock restarted: stamp_ns={t} after {st.newest_state_ns}"
    if restart is not None:
        events.append(restart)
        st = _evolve(st, now_ns=None, first_state_ns=None, newest_state_ns=None, last_ns={}, last_wall_s={},
                     first_state_wall_s=wall_s, next_status_ns=None, theta=_evolve(st.theta, over=False),
                     collision=False, assert_ns=None, assert_wall_s=None, clock_restarts=st.clock_restarts + 1,
                     ref=None, track=_evolve(st.track, errors=None, since_ns=(None,) * 4, widen=None))
    st = _evolve(st, newest_state_ns=t, now_ns=t if st.now_ns is None else max(st.now_ns, t),
                 first_state_ns=t if st.first_state_ns is None else st.first_state_ns, plant_estop=msg.estop,
                 jump_ns=None)
    # θ̇ from the best source: state/plant is the only one today.
    th = st.theta
    v = float(msg.Xdot[2])
    over = abs(v) > p.limit
    peak, worst = (abs(v), t) if abs(v) > th.peak else (th.peak, th.worst_stamp_ns)
    th = _evolve(th, theta_dot=v, source="state/plant", stamp_ns=t, samples=th.samples + 1, peak=peak,
                 worst_stamp_ns=worst, violations=th.violations + over, over=over)
    if over and not st.theta.over:
        th = _evolve(th, episode_ns=t, episode_value=v,
                     first_violation_ns=t if th.first_violation_ns is None else th.first_violation_ns)
        events.append(f"violation: |θ̇| {abs(v):.4f} > a+tol {p.limit:.4f} rad/s at stamp_ns={t}")
    elif not over and st.theta.over:
        events.append(f"|θ̇| back within a+tol at stamp_ns={t} (peak {peak:.4f} rad/s at stamp_ns={worst})")
    st = _evolve(st, theta=th)
    st = _evolve(st, track=_track(st, msg, p, events))
    return _conclude(st, p, events)


def _track(st: MonitorState, msg: PlantState, p: MonitorParams, events: list[str]) -> TrackStats:
    """The tracking errors of the plant state `msg` against the newest reference (see TrackingRule)."""
    tr, T, ref, t = st.track, p.tracking, st.ref, msg.stamp_ns
    # Stale like any input: past ref_age_s on the run's clock and nothing newer for the wall slack (a burst
    # of states ahead of the references is not a stale reference).
    if (ref is None or ref.mode == "stop" or st.latched or msg.estop
            or (t - max(ref.stamp_ns, ref.next_ns) > round(T.ref_age_s * 1e9)
                and st.wall_s - st.last_wall_s.get("plan/reference", st.wall_s) > p.stale_wall_slack_s)):
        # Not judged: the next judged state resumes (the controller re-anchors after a stop).
        return _evolve(tr, errors=None, stamp_ns=t, since_ns=(None,) * 4, widen=None)
    dt = (t - ref.stamp_ns) / 1e9  # reference_at, in floats: the monitor runs at control rate
    xd, yd, thd = (ref.Xd[i] + ref.Xd_dot[i] * dt + 0.5 * ref.Xd_ddot[i] * dt * dt for i in range(3))
    vx, vy, vth = (ref.Xd_dot[i] + ref.Xd_ddot[i] * dt for i in range(3))
    X, V = msg.X, msg.Xdot
    errors = (math.hypot(X[0] - xd, X[1] - yd), abs(wrap_angle(X[2] - thd)),
              math.hypot(V[0] - vx, V[1] - vy), abs(V[2] - vth))
    widen = tr.widen
    if tr.errors is None:  # resuming: the gap may first grow (~1.3x) before the controller closes it
        widen = tuple(2.0 * e for e in errors)
    if widen is not None and all(b == 0 or e <= b for e, b in zip(errors, T.bounds, strict=True)):
        widen = None
    since, began = [], []
    for i, (e, b) in enumerate(zip(errors, T.bounds, strict=True)):
        over = b > 0 and e > b + (widen[i] if widen is not None else 0.0)
        since.append((tr.since_ns[i] if tr.since_ns[i] is not None else t) if over else None)
        if over and tr.since_ns[i] is None:
            began.append(i)
    episodes = tr.episodes
    if began and all(x is None for x in tr.since_ns):
        episodes += 1
    for i in began:
        tag, what, unit = TRACK_ERRORS[i]
        events.append(f"tracking degraded: {what} {errors[i]:.3f} {unit} > {_bound(T, widen, i):.3f} {unit} "
                      f"at stamp_ns={t}")
    peaks = tuple(max(a, b) for a, b in zip(tr.peaks, errors, strict=True))
    return TrackStats(errors=errors, stamp_ns=t, since_ns=tuple(since), widen=widen, peaks=peaks,
                      episodes=episodes)


def _bound(T: Tracking, widen: tuple[float, ...] | None, i: int) -> float:
    return T.bounds[i] + (widen[i] if widen is not None else 0.0)


def on_key(st: MonitorState, rel: str, stamp_ns: int, p: MonitorParams, wall_s: float,
           run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """A message on a watched key other than the plant state: its freshness on the run's clock.

    A stamp more than state_horizon_s ahead of the run's clock *and* of the key's own newest stamp is
    rejected: it would keep the key "fresh" for ever, hiding its producer's death. Either alone is
    no lie: under backpressure one publisher's samples arrive in a burst ahead of the plant's states
    (seen: commands 0.26 s of run clock ahead), but one publisher's samples arrive in order, a few ms
    apart; and a producer that resumes after a gap resumes at the run's clock.
    """
    st = _advance(st, wall_s, run_ns)
    own = st.last_ns.get(rel)
    if (st.now_ns is not None and stamp_ns > st.now_ns + p.horizon_ns
            and (own is None or stamp_ns > own + p.horizon_ns)):
        st = _evolve(st, rejected_future=st.rejected_future + 1)
        state, out = _conclude(st, p, [])
        why = (f"stamped {stamp_ns / 1e9:.3f} s, more than {p.state_horizon_s:g} s ahead of the run's clock "
               f"({st.now_ns / 1e9:.3f} s)")
        return state, replace(out, rejected=((rel, why),))
    last = dict(st.last_ns)
    if rel not in last or stamp_ns > last[rel]:
        last[rel] = stamp_ns
        st = _evolve(st, last_ns=last, last_wall_s={**st.last_wall_s, rel: wall_s})
    return _conclude(st, p, [])


def on_truth(st: MonitorState, msg: SimTruth, p: MonitorParams, wall_s: float,
             run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """`sim/truth`: what only a simulator knows; its collision flag is the collision rule's input. Ignored with
    `collisions = "none"` (the real robot: nothing on the bus can know). A stamp beyond the horizon of the run's
    clock is rejected, as on any key (`on_key`). Evaluated only when the collision flag changes or the truth
    appears or returns: the next input's evaluation sees the rest, so 200 Hz of truth costs no rule pass."""
    st = _advance(st, wall_s, run_ns)
    if p.collisions == "none":
        return st, Outputs()
    t = msg.stamp_ns
    if st.now_ns is not None and t > st.now_ns + p.horizon_ns:  # it would keep the truth "fresh" for ever
        st = _evolve(st, rejected_future=st.rejected_future + 1)
        state, out = _conclude(st, p, [])
        why = (f"stamped {t / 1e9:.3f} s, more than {p.state_horizon_s:g} s ahead of the run's clock "
               f"({st.now_ns / 1e9:.3f} s)")
        return state, replace(out, rejected=(("sim/truth", why),))
    events = [] if st.truth_wall_s is not None else [f"collisions observed on sim/truth from {msg.source}"]
    lapsed = truth_lapse(st, p)
    was = st.collision
    st = _evolve(st, truth_wall_s=wall_s if st.truth_wall_s is None else max(st.truth_wall_s, wall_s),
                 truths=st.truths + 1)
    if lapsed is not None:
        events.append(f"sim/truth back after {lapsed:.2f} s: collisions observed again")
    if msg.collision:
        if not st.collision:
            events.append(f"collision at stamp_ns={t} (clearance {msg.clearance})")
            st = _evolve(st, collision_ns=t)
        st = _evolve(st, collision=True, collision_clearance=msg.clearance, collisions=st.collisions + 1)
    elif st.collision:
        st = _evolve(st, collision=False)
    if not events and st.collision == was:
        return st, Outputs()  # nothing the rules judge changed: no evaluation at up to 200 Hz (the next input's)
    return _conclude(st, p, events)


def on_reference(st: MonitorState, msg: Reference, p: MonitorParams, wall_s: float,
                 run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """A reference sample: its freshness like any key, and the newest one kept for the tracking rule.

    A sample that promises its next one more than state_horizon_s after its own stamp is rejected (the
    promise would keep it fresh, and stall nothing, for that long), as the controller rejects it.
    """
    if msg.next_ns and msg.next_ns > msg.stamp_ns + p.horizon_ns:
        st = _evolve(_advance(st, wall_s, run_ns), rejected_future=st.rejected_future + 1)
        state, out = _conclude(st, p, [])
        why = (f"reference stamped {msg.stamp_ns / 1e9:.3f} s promises its next sample at {msg.next_ns / 1e9:.3f} s, "
               f"beyond the {p.state_horizon_s:g} s horizon")
        return state, replace(out, rejected=(("plan/reference", why),))
    st, out = on_key(st, "plan/reference", msg.stamp_ns, p, wall_s, run_ns)
    if out.rejected or (st.ref is not None and msg.stamp_ns <= st.ref.stamp_ns):
        return st, out
    ref = RefSample(msg.stamp_ns, msg.Xd, msg.Xd_dot, msg.Xd_ddot, msg.next_ns, msg.mode)
    return _evolve(st, ref=ref), out


def on_estimate(st: MonitorState, msg: StateEstimate, p: MonitorParams, wall_s: float,
                run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """The estimator's state: its freshness like any key, and whether it is degraded (coasting)."""
    st, out = on_key(st, "state/estimate", msg.stamp_ns, p, wall_s, run_ns)
    if st.last_ns.get("state/estimate") != msg.stamp_ns:
        return st, out  # older than one already seen
    events = []
    if msg.degraded and not st.estimate_degraded:
        events.append(f"estimate degraded at stamp_ns={msg.stamp_ns}: {msg.reason}")
        st = _evolve(st, estimate_degraded=True, estimate_degraded_ns=msg.stamp_ns,
                     estimate_episodes=st.estimate_episodes + 1)
    elif not msg.degraded and st.estimate_degraded:
        since = (msg.stamp_ns - (st.estimate_degraded_ns or msg.stamp_ns)) / 1e9
        events.append(f"estimate good again at stamp_ns={msg.stamp_ns} after {since:.3f} s degraded")
        st = _evolve(st, estimate_degraded=False, estimate_degraded_ns=None)
    st = _evolve(st, estimate_reason=_clip(msg.reason))
    if not events:
        return st, out
    return _conclude(st, p, events)


def on_residual(st: MonitorState, msg: ShadowResidual, p: MonitorParams, wall_s: float,
                run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """The shadow's residual of one window: beyond the bound in a valid window starts (or continues) an episode;
    a valid window within it ends one; a window that cannot be judged (an e-stop in it) changes nothing."""
    st, out = on_key(st, "shadow/residual", msg.stamp_ns, p, wall_s, run_ns)
    if out.rejected or st.last_ns.get("shadow/residual") != msg.stamp_ns or not msg.valid:
        return st, out
    bound = p.residual.wheel_force_n
    over = bound > 0 and msg.unexplained_max > bound
    since = (st.residual_since_ns if st.residual_since_ns is not None else msg.stamp_ns) if over else None
    events = []
    if over and st.residual_since_ns is None:
        events.append(f"residual degraded: wheel {msg.wheel} unexplained force {msg.unexplained_max:.1f} N > "
                      f"{bound:g} N at stamp_ns={msg.stamp_ns}")
    st = _evolve(st, residual=msg, residual_since_ns=since,
                 residual_peak=max(st.residual_peak, msg.unexplained_max))
    return _conclude(st, p, events)


def _gains_key(kp, kd) -> GainsKey:
    return tuple(float(v) for v in kp), tuple(float(v) for v in kd)


def on_gains(st: MonitorState, msg: Gains, p: MonitorParams, wall_s: float) -> tuple[MonitorState, Outputs]:
    """A control/gains message: re-check its certificate against our own requirements (GainsRule)."""
    st = _advance(st, wall_s, None)
    g = st.gains
    req = p.gain_requirements if g.loads is None else p.gain_requirements.for_loads(g.loads)
    failures = check_gains(msg, req)
    key = _gains_key(msg.kp, msg.kd)
    source = _clip(msg.source)
    if failures:
        reason = _clip(failures[0] + (f" (+{len(failures) - 1} more)" if len(failures) > 1 else ""))
        rest = tuple(u for u in g.uncertified if u[0] != key)
        g = _evolve(g, latest_ok=False, latest_source=source, latest_reason=reason, refused=g.refused + 1,
                    uncertified=(*rest, (key, source, reason))[-GAINS_MEMORY:],
                    certified=tuple(c for c in g.certified if c != key))
        events = [f"uncertified gains on control/gains from {source} Kp={msg.kp} Kd={msg.kd}: {reason}"]
    else:
        g = _evolve(g, latest_ok=True, latest_source=source, latest_reason="",
                    certified=(*(c for c in g.certified if c != key), key)[-GAINS_MEMORY:],
                    uncertified=tuple(u for u in g.uncertified if u[0] != key))
        events = [f"gains from {source} certified (re-checked): Kp={msg.kp} Kd={msg.kd}"]
    return _conclude(_evolve(st, gains=_evolve(g, checked=g.checked + 1)), p, events)


def on_load(st: MonitorState, msg: Load, p: MonitorParams, wall_s: float) -> tuple[MonitorState, Outputs]:
    """A load report: gain sets from now on must be certified for it (as the controller demands)."""
    st = _advance(st, wall_s, None)
    loads = (msg.m_min, msg.m_max) if msg.m_min is not None and msg.m_max is not None else (msg.m, msg.m)
    if not loads[0] <= loads[1]:
        return _conclude(st, p, [f"load report with an empty interval {loads} kg ignored"])
    return _conclude(_evolve(st, gains=_evolve(st.gains, loads=(float(loads[0]), float(loads[1])))), p, [])


def on_running(st: MonitorState, ev: Running, p: MonitorParams) -> tuple[MonitorState, Outputs]:
    """The controller's diagnostics say which gains it runs."""
    st = _advance(st, ev.wall_s, None)
    running = (_gains_key(ev.kp, ev.kd), bool(ev.received))
    if running == st.gains.running:
        return st, Outputs()
    return _conclude(_evolve(st, gains=_evolve(st.gains, running=running)), p, [])


def on_alive(st: MonitorState, service: str, alive: bool, p: MonitorParams,
             wall_s: float) -> tuple[MonitorState, Outputs]:
    """A liveliness token appeared or vanished."""
    st = _advance(st, wall_s, None)
    events = []
    if st.alive.get(service) != alive and service in p.watched_services:
        events.append(f"{service}: liveliness token {'appeared' if alive else 'vanished'}")
    finished = st.finished - {service} if alive else st.finished  # a restarted service is back in play
    lost = dict(st.lost_wall_s)
    if alive:
        lost.pop(service, None)
    elif st.alive.get(service, True):
        lost[service] = wall_s
    st = _evolve(st, alive={**st.alive, service: alive}, finished=finished, lost_wall_s=lost)
    return _conclude(st, p, events)


def on_diag(st: MonitorState, service: str, state: str, p: MonitorParams, wall_s: float,
            verified: bool = False, stamp_ns: int = 0) -> tuple[MonitorState, Outputs]:
    """A service's diagnostics: "done" before its token goes means it finished, not crashed.

    "done" exempts a service from the loss rules, so it is honoured only when `verified` (its tag,
    checked by the node) and only at the run's end: a plant's when its stamp is the end of the
    states the monitor has seen (held until they arrive: the status overtakes them) and within
    HORIZON_S of the run's clock (not a recording played back); any other service's only once the
    plant has finished (before that, a service that goes is lost, whatever it said).
    """
    st = _advance(st, wall_s, None)
    events = []
    if state == "done" and service not in st.finished and service in p.watched_services:
        if not verified:
            events.append(f"{service}: 'done' not authenticated: refused (no exemption)")
        elif service in PLANT_PRODUCERS:
            if st.now_ns is not None and st.now_ns - stamp_ns > round(HORIZON_S * 1e9):
                events.append(f"{service}: 'done' stamped {stamp_ns / 1e9:.3f} s, over {HORIZON_S:g} s before the "
                              "run's clock: refused (no exemption)")
            else:
                st = _evolve(st, pending_done={**st.pending_done, service: stamp_ns})
                st = _finish_pending(st, events)
        elif st.plant_finished:
            events.append(f"{service}: finished")
            st = _evolve(st, finished=st.finished | {service})
        else:
            events.append(f"{service}: 'done' before the plant's end: refused (no exemption)")
    return _conclude(st, p, events)


def _finish_pending(st: MonitorState, events: list[str]) -> MonitorState:
    """A plant's proven "done" counts once the monitor has seen its states up to the done's stamp."""
    newest = st.newest_state_ns if st.newest_state_ns is not None else -1
    due = {svc for svc, t in st.pending_done.items() if t <= newest}
    if not due:
        return st
    events.extend(f"{svc}: finished" for svc in sorted(due))
    return _evolve(st, finished=st.finished | due,
                   pending_done={k: v for k, v in st.pending_done.items() if k not in due})


def on_active(st: MonitorState, msg: PlantActive, p: MonitorParams, wall_s: float,
              verified: bool = False) -> tuple[MonitorState, Outputs]:
    """`plant/active`: adopt the plant it names when its tag is valid (`verified`, the node checks) and its epoch
    is newer than the one known (an older or repeated one is history)."""
    st = _advance(st, wall_s, None)
    if not verified:
        state, out = _conclude(st, p, [])
        return state, replace(out, rejected=(("plant/active", f"{msg.plant} (epoch {msg.epoch}) not authenticated"),))
    if msg.epoch <= st.active_epoch:
        return _conclude(st, p, [])
    events = [f"active plant: {msg.plant} (epoch {msg.epoch}{', was ' + st.active if st.active else ''})"]
    return _conclude(_evolve(st, active=msg.plant, active_epoch=int(msg.epoch)), p, events)


def tick_wall(st: MonitorState, wall_s: float, p: MonitorParams,
              run_ns: int | None = None) -> tuple[MonitorState, Outputs]:
    """Wall time passes (and, for a wall-clock run, the run's clock): deadlines, status period."""
    return _conclude(_advance(st, wall_s, run_ns), p, [])


def on_estop(st: MonitorState, msg: EStop, p: MonitorParams, wall_s: float, verified: bool = False,
             own: bool = False) -> tuple[MonitorState, Outputs]:
    """An EStop on the bus: our own echo (told by its tag, `own`) is ignored; anyone may engage;
    a reset counts only when `verified` (see `reset`)."""
    if own:
        return st, Outputs()
    if msg.engaged:
        return engage(st, msg.source, msg.reason, p, wall_s)
    return reset(st, msg.source, p, msg.reason, wall_s, verified)


def engage(st: MonitorState, source: str, reason: str, p: MonitorParams,
           wall_s: float | None = None) -> tuple[MonitorState, Outputs]:
    """An e-stop engaged by `source`: the monitor adopts it (enforce: re-latches it for late joiners)."""
    st = _advance(st, wall_s, None)
    if st.latched:
        return _conclude(st, p, [f"e-stop engaged again by {source}: {reason}"])
    text = _clip(f"engaged by {source}: {reason}" if reason else f"engaged by {source}")
    st = _evolve(st, latched=True, latch_reason=text, latch_by=source, latch_ns=_now(st), assert_ns=_now(st),
                 assert_wall_s=st.wall_s, latches=st.latches + 1)
    estop = EStop(stamp_ns=_now(st), engaged=True, reason=text, source=p.name) if p.mode == "enforce" else None
    return _conclude(st, p, [f"e-stop {text}"], estop)


def reset(st: MonitorState, source: str, p: MonitorParams, reason: str = "",
          wall_s: float | None = None, verified: bool = False) -> tuple[MonitorState, Outputs]:
    """A reset request from `source`: honoured only when verified (its tag valid and fresh) and from
    reset_sources; a persisting cause re-latches."""
    st = _advance(st, wall_s, None)
    if not verified or source not in p.reset_sources:
        st = _evolve(st, refused_resets=st.refused_resets + 1)
        text = (f"{refusal_prefix(source)} (allowed: {', '.join(p.reset_sources)})" if verified
                else f"{refusal_prefix(source)}: not authenticated")
        estop = None
        if st.latched and p.mode == "enforce":
            estop = EStop(stamp_ns=_now(st), engaged=True, reason=_clip(f"{text}; still latched: {st.latch_reason}"),
                          source=p.name)
            st = _evolve(st, assert_ns=_now(st), assert_wall_s=st.wall_s, reasserts=st.reasserts + 1)
        return _conclude(st, p, [text], estop)
    if not st.latched:
        return _conclude(st, p, [f"reset by {source} (nothing latched)"])
    text = _clip(f"reset by {source}: {reason}" if reason else f"reset by {source}")
    st = _evolve(st, latched=False, latch_reason="", latch_by="", latch_ns=None, assert_ns=None,
                 assert_wall_s=None, resets=st.resets + 1)
    estop = EStop(stamp_ns=_now(st), engaged=False, reason=text, source=p.name) if p.mode == "enforce" else None
    return _conclude(st, p, [f"e-stop {text}"], estop)


def refusal_prefix(source: str) -> str:
    """How the reason of the monitor's answer to a refused reset from `source` begins."""
    return f"reset from {source!r} refused"


#: How the reason of an e-stop the monitor publishes again (the plant did not show it) begins.
REASSERT_PREFIX = "re-asserted:"


# -- conclusion: latch and status ---------------------------------------------------------

def _now(st: MonitorState) -> int:
    return st.now_ns if st.now_ns is not None else 0


def _clip(text: str) -> str:
    return text if len(text) <= TEXT_MAX else text[:TEXT_MAX - 1] + "…"


def _conclude(st: MonitorState, p: MonitorParams, events: list[str],
              estop: EStop | None = None) -> tuple[MonitorState, Outputs]:
    """Evaluate the rules, latch on STOP (enforce), confirm the plant obeys, emit status when due."""
    events = list(events)
    if st.pending_done:
        st = _finish_pending(st, events)
    findings = evaluate(st, p)
    now = _now(st)
    stops = [f for f in findings if f.action is Action.STOP]
    if p.mode == "enforce" and stops and not st.latched:
        reason = _clip(stops[0].reason)
        st = _evolve(st, latched=True, latch_reason=reason, latch_by=p.name, latch_ns=now, assert_ns=now,
                     assert_wall_s=st.wall_s, latches=st.latches + 1)
        estop = EStop(stamp_ns=now, engaged=True, reason=reason, source=p.name)
        events.append(f"e-stop latched at stamp_ns={now}: {reason}")
    elif (p.mode == "enforce" and st.latched and p.estop_confirm_s > 0 and not st.plant_estop
          and st.assert_ns is not None and st.newest_state_ns is not None
          and st.newest_state_ns - st.assert_ns > round(p.estop_confirm_s * 1e9)
          and (st.assert_wall_s is None or st.wall_s - st.assert_wall_s > p.estop_confirm_s)
          and not st.plant_finished):
        estop = EStop(stamp_ns=now, engaged=True, source=p.name,
                      reason=_clip(f"{REASSERT_PREFIX} plant reports no e-stop {p.estop_confirm_s:g} s after "
                                   f"the latch; {st.latch_reason}"))
        st = _evolve(st, assert_ns=now, assert_wall_s=st.wall_s, reasserts=st.reasserts + 1)
        events.append(f"plant does not report the e-stop at stamp_ns={st.newest_state_ns}: published again")
    status = None
    signature = (st.latched, st.latch_reason, tuple(f.tag for f in findings))
    due = (signature != st.signature
           or (st.now_ns is not None and (st.next_status_ns is None or st.now_ns >= st.next_status_ns))
           or (st.wall_s is not None and st.status_wall_s is not None
               and st.wall_s - st.status_wall_s >= p.heartbeat_wall_s))
    if due:
        status = make_status(st, p, findings)
        period = round(p.status_period_s * 1e9)
        st = _evolve(st, signature=signature, status_wall_s=st.wall_s,
                     next_status_ns=None if st.now_ns is None else (st.now_ns // period + 1) * period)
    return st, Outputs(status=status, estop=estop, events=tuple(events))


def make_status(st: MonitorState, p: MonitorParams, findings: list[Finding] | None = None) -> SafetyStatus:
    """The SafetyStatus for the current state (stamp = the run's clock)."""
    findings = evaluate(st, p) if findings is None else findings
    th = st.theta
    if st.latched:
        reason = st.latch_reason
    else:
        reason = findings[0].reason if findings else ""
    return SafetyStatus(
        stamp_ns=_now(st), theta_dot=th.theta_dot, a=p.a, margin=p.a - abs(th.theta_dot), peak=th.peak,
        violations=th.violations, worst_stamp_ns=th.worst_stamp_ns, mode=p.mode, estop=st.latched,
        source=th.source, degraded=tuple(dict.fromkeys(f.tag for f in findings if f.degraded)),
        reason=_clip(reason), plant=st.active, collisions=collisions_seen(st, p))
