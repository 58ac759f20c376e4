"""Typed messages of the cushion robot bus (the key expressions are in `schemas/keys.py`).

Every payload is a msgspec Struct encoded as JSON (`application/json`), with
`stamp_ns` on the run's clock (sim or wall, `cushion run --clock`) and a
per-publisher `seq`. Every physical float carries both a lower and an upper bound:
msgspec rejects NaN and infinity only through such bounds (`schemas/codec.py`), and a
bound on both sides rejects both. Every integer stamp and sequence number is at most
2^64 − 1 (u64): JSON integers have no size, and msgspec decodes any of them into a
Python int. Vectors are fixed-length tuples, so a wrong length is a decode error.

Symbols follow the paper: X = [x, y, θ], Ẋ, Ẍ; wheel forces u = [f1, f2, f3].
"""

from __future__ import annotations

import typing
from typing import Annotated, Literal

import msgspec
from msgspec import Meta, Struct

# Bounds are generous physical limits, not tuning: they exist to reject
# non-finite values and obvious garbage at the boundary.
Finite = Annotated[float, Meta(ge=-1e9, le=1e9, description="finite real number")]
Metres = Annotated[float, Meta(ge=-1e6, le=1e6, description="m")]
NonNegMetres = Annotated[float, Meta(ge=0.0, le=1e6, description="m, >= 0")]
Radians = Annotated[float, Meta(ge=-1e6, le=1e6, description="rad")]
Seconds = Annotated[float, Meta(ge=0.0, le=1e9, description="s, >= 0")]
Newtons = Annotated[float, Meta(ge=-1e6, le=1e6, description="N")]
Kilograms = Annotated[float, Meta(ge=0.0, le=1e4, description="kg, >= 0")]
Probability = Annotated[float, Meta(ge=0.0, le=1.0)]
#: Largest unsigned 64-bit integer: the upper bound of every stamp (ns) and sequence number.
#: msgspec's `Meta(le=...)` only takes int64 bounds, so `Message.__post_init__` enforces it
#: (on decode, on `codec.validate` and in constructors) and `extra_json_schema` exports it.
U64_MAX = 2**64 - 1
_U64 = {"maximum": U64_MAX}
Stamp = Annotated[int, Meta(ge=0, description="ns on the run's clock (sim or wall), u64", extra_json_schema=_U64)]
Seq = Annotated[int, Meta(ge=0, description="per-publisher sequence number, u64", extra_json_schema=_U64)]
Count = Annotated[int, Meta(ge=0)]
Name = Annotated[str, Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:/-]+$")]
Text = Annotated[str, Meta(max_length=512)]
Tag = Annotated[str, Meta(max_length=64, pattern=r"^([0-9a-f]{64})?$",
                          description="HMAC-SHA256 (hex) with the deployment key, or empty (services.common.auth)")]

Vec3 = tuple[Finite, Finite, Finite]
"""A 3-vector [x, y, θ] (or its derivatives); units given per field."""


_U64_FIELDS: dict[type, tuple[str, ...]] = {}


def _u64_fields(tp: type) -> tuple[str, ...]:
    """Names of the fields of `tp` typed Stamp or Seq (cached per type)."""
    names = _U64_FIELDS.get(tp)
    if names is None:
        hints = typing.get_type_hints(tp, include_extras=True)
        names = tuple(f.name for f in msgspec.structs.fields(tp) if hints[f.name] in (Stamp, Seq))
        _U64_FIELDS[tp] = names
    return names


class Message(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Fields every message carries: stamp_ns (ns, u64) and seq (u64)."""

    stamp_ns: Stamp
    seq: Seq = 0

    def __post_init__(self) -> None:
        # Every Stamp/Seq field (stamp_ns, seq, next_ns, worst_stamp_ns) fits a u64; msgspec turns
        # this ValueError into a ValidationError when decoding or converting.
        for name in _u64_fields(type(self)):
            if getattr(self, name) > U64_MAX:
                raise ValueError(f"`{name}` must be <= 2^64 - 1 (u64)")


class Pose2D(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Floor-plane pose of the robot (`sense/pose`), 30 Hz from the camera.

    x, y in m, theta in rad (counter-clockwise from the floor x axis);
    std = 1-sigma uncertainty [σx m, σy m, σθ rad].
    """

    x: Metres
    y: Metres
    theta: Radians
    std: tuple[NonNegMetres, NonNegMetres, NonNegMetres] = (0.0, 0.0, 0.0)
    source: Literal["camera", "twin", "estimator", "replay"] = "camera"
    marker_id: Annotated[int, Meta(ge=-1, le=100000)] = -1
    frame_id: Name = "floor"


LostReason = Literal["not_found", "wrong_id", "partial", "implausible", "undecodable"]


class PoseLost(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A camera frame that gave no pose (`sense/pose_lost`): every frame gives a Pose2D or a PoseLost.

    stamp_ns is the frame's stamp; reason says why (the localiser's status).
    """

    reason: LostReason
    marker_id: Annotated[int, Meta(ge=-1, le=100000)] = -1
    frame_id: Name = "roof_camera"


class Ranges(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Ultrasonic sector distances (`sense/ranges`), 10–20 Hz.

    Distances in m from the robot's surface to the nearest echo in the
    sector's cone, clipped to [0, max_range]; a dropout reads max_range and
    is counted in `dropouts`.
    """

    d_left: NonNegMetres
    d_front: NonNegMetres
    d_right: NonNegMetres
    max_range: Annotated[float, Meta(gt=0.0, le=100.0, description="m")] = 4.0
    dropouts: Count = 0


class CameraFrame(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A compressed camera image with metadata (`sense/camera`), 30 Hz."""

    width: Annotated[int, Meta(ge=1, le=16384)]
    height: Annotated[int, Meta(ge=1, le=16384)]
    encoding: Literal["jpeg", "png"] = "jpeg"
    frame_id: Name = "roof_camera"
    calibration_id: Name = "default"
    data: bytes


class Goal(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Navigation goal (`plan/goal`): x, y in m, tolerance in m."""

    x: Metres
    y: Metres
    tolerance: Annotated[float, Meta(gt=0.0, le=100.0, description="m")] = 0.3


ReferenceMode = Literal["track", "arrived", "hold", "stop"]


class Reference(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Planned reference (`plan/reference`), ≥ 20 Hz.

    Xd [m, m, rad], Xd_dot [m/s, m/s, rad/s], Xd_ddot [m/s², m/s², rad/s²]
    at `stamp_ns`; between samples the controller extrapolates to second
    order. `next_ns` is the stamp of the next sample the source promises
    (0 = unknown): in sim lockstep the controller waits for it, and in any
    clock a reference past `next_ns` plus a timeout is stale.
    """

    Xd: Vec3
    Xd_dot: Vec3
    Xd_ddot: Vec3
    mode: ReferenceMode = "track"
    next_ns: Stamp = 0
    source: Name = "reference"


class Load(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """User load (`control/load`): m in kg, r0 in m (distance C–G).

    Either a point value (m_min = m_max = m) or an interval the gain manager
    must be robust over.
    """

    m: Kilograms
    r0: Annotated[float, Meta(ge=0.0, le=2.0, description="m")] = 0.1
    m_min: Kilograms | None = None
    m_max: Kilograms | None = None


Positive = Annotated[float, Meta(gt=0.0, le=1e9, description="finite, > 0")]
NonNeg = Annotated[float, Meta(ge=0.0, le=1e9, description="finite, >= 0")]
Pair = tuple[Finite, Finite]


class CertifiedAxis(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One axis of a gain certificate (`Gains.certificate`), what a numpy re-check needs.

    The error system ξ = [e1, e2], ξ̇ = A ξ + B_v (b K ξ + w), K = [kp, kd]: the ellipsoid
    ξᵀ W⁻¹ ξ ≤ 1 is invariant for b in [b_min, b_max] and |w| ≤ |b − 1|·ref_accel
    (services/gains/certificate.py). Units are the axis's (x, y: m; θ: rad): kp [1/s²],
    kd [1/s], W [[u², u²/s], [u²/s, u²/s²]] (row-major 2×2), alpha: decay rate [1/s], lam:
    S-procedure multiplier [1/s], b_min, b_max: input-gain mismatch [1], vertices: initial
    errors (e1, e2) the ellipsoid contains [u, u/s], ref_accel: reference acceleration
    bound [u/s²], y_req: required bound on |e2| [u/s], u_max: feedback-acceleration cap
    [u/s²] and pole_max: pole-region radius [rad/s] (None = not imposed).
    """

    axis: Literal["x", "y", "theta"]
    kp: Finite
    kd: Finite
    W: tuple[Pair, Pair]
    alpha: NonNeg
    lam: NonNeg
    b_min: Positive
    b_max: Positive
    vertices: Annotated[tuple[Pair, ...], Meta(max_length=4)] = ()
    ref_accel: NonNeg
    y_req: Positive
    u_max: Positive | None = None
    pole_max: Positive | None = None


class GainsCertificate(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """What a gain set is proven to do, carried with it so any receiver can re-check it in numpy.

    axes: x, y, θ in that order; the reference class beyond `Gains.a_plan`/`alpha_plan`:
    acc_plan [m/s²] bounds |ẍ_d|, |ÿ_d|, init_error [rad, rad/s] and init_error_lin [m, m/s]
    the initial-error boxes; load_range [kg] the true loads covered, m_nom [kg] the load the
    controller's M0 assumes; wheel_force_bound [N] the certified peak wheel force, f_max [N] the
    limit it was held to (None = none); control_hz [Hz] the rate the sampled loop was checked at.
    The safe rate and the |θ̇| bound are `Gains.a` and `Gains.certified_bound`.
    """

    axes: tuple[CertifiedAxis, CertifiedAxis, CertifiedAxis]
    acc_plan: Annotated[float, Meta(ge=0.0, le=1e3, description="m/s²")]
    init_error: tuple[NonNeg, NonNeg]
    init_error_lin: tuple[NonNeg, NonNeg]
    load_range: tuple[Kilograms, Kilograms]
    m_nom: Kilograms
    wheel_force_bound: Annotated[float, Meta(ge=0.0, le=1e9, description="N")]
    f_max: Annotated[float, Meta(gt=0.0, le=1e9, description="N")] | None = None
    control_hz: Annotated[int, Meta(ge=1, le=100000, description="Hz")] | None = None


class Gains(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Controller gains (`control/gains`, latched).

    kp [1/s²], kd [1/s] are the diagonals of Kp, Kd in eq. (6) (negative);
    a is the safe angular velocity (rad/s); certified_bound is the |θ̇|
    bound the certificate proves (rad/s), or None for uncertified presets.
    certificate: the data that proves it (GainsCertificate); a receiver
    re-checks it before it trusts the gains (services/gains/verify.py).
    """

    kp: Vec3
    kd: Vec3
    a: Annotated[float, Meta(gt=0.0, le=10.0, description="rad/s")]
    certified_bound: Annotated[float, Meta(ge=0.0, le=1e3)] | None = None
    a_plan: Annotated[float, Meta(ge=0.0, le=10.0, description="rad/s")] | None = None
    alpha_plan: Annotated[float, Meta(ge=0.0, le=1e3, description="rad/s²")] | None = None
    status: Text = "ok"
    source: Name = "preset"
    certificate: GainsCertificate | None = None


class WheelForces(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Wheel force command (`cmd/wheels`), 100–500 Hz: f1, f2, f3 in N.

    mode says why the controller commands this: tracking, one of the
    controlled stops, or idle.
    """

    f1: Newtons
    f2: Newtons
    f3: Newtons
    mode: Literal["track", "stop_stale_ref", "stop_stale_state", "stop_estop", "idle"] = "track"


class PlantState(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Plant state (`state/plant`) at control rate, from the twin or the robot.

    X [m, m, rad], Xdot [m/s, m/s, rad/s]; u_applied [N] is the force
    actually applied over the step that ended at this stamp (after
    saturation, watchdog and e-stop); saturated and cmd_stale say why it
    differs from the command. wheel_speeds [m/s] are the wheels' rim speeds
    (encoders: w = B(θ)ᵀ Ẋ), the odometry an estimator may use without
    reading X. Only what the hardware knows: on the robot X is the encoder
    odometry. collision and clearance are deprecated and never set (False /
    None) by the twin or the bridge: what only a simulator knows (the true
    pose, clearance, collision) is on `sim/truth` (SimTruth). They stay in
    the schema so that older recordings still decode.
    """

    X: Vec3
    Xdot: Vec3
    u_applied: Vec3 = (0.0, 0.0, 0.0)
    saturated: bool = False
    cmd_stale: bool = False
    estop: bool = False
    collision: bool = False
    clearance: Metres | None = None
    wheel_speeds: Vec3 | None = None
    source: Literal["twin", "robot", "shadow", "replay"] = "twin"


class SimTruth(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """What only a simulator knows (`sim/truth`; never on the real robot): from the twin in a world (every tick,
    published just before its `state/plant` of the same stamp) and from the simulated ODrive (100 Hz, wall clock).

    X [m, m, rad], Xdot [m/s, m/s, rad/s]: the true state (the robot's odometry estimates it); in a world
    scenario clearance [m] is the distance from the footprint to the nearest obstacle or wall (negative:
    penetration) and collision says they meet (None / False otherwise); axis_states: the simulated ODrive's
    three axis states (1 IDLE, 8 CLOSED_LOOP_CONTROL; None from the twin, which has no axes);
    watchdog_trips: axis watchdog expiries so far; source: who simulates;
    stalled: which wheels are jammed (the `stall` fault, from its injection on).
    """

    X: Vec3
    Xdot: Vec3
    clearance: Metres | None = None
    collision: bool = False
    axis_states: tuple[Count, Count, Count] | None = None
    watchdog_trips: Count = 0
    source: Literal["twin", "odrive"] = "odrive"
    stalled: tuple[bool, bool, bool] = (False, False, False)


class ShadowResidual(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The shadow twin's residual over one window (`shadow/residual`, one per window, 20 Hz by default).

    stamp_ns: the window's last robot state; window_s [s]: its length. The shadow re-synchronises to the measured
    state at the window's start and predicts its end with eq. (1), the applied forces and the load m_model [kg].
    accel [m/s², m/s², rad/s²]: measured minus predicted acceleration (world frame, mean over the window);
    wheel_force [N]: the same as wheel forces, B(θ)⁻¹ M0(m_model) accel: what each wheel would have had to push
    beyond its applied force; unexplained [N]: the wheel-force residual left with the load m_fit [kg] in the load
    range that explains the window best (a wrong load is explained away, a jammed or slipping wheel is not);
    unexplained_max [N]: the largest |unexplained|, on wheel `wheel` (1–3). m_est [kg], m_std [kg]: the recursive
    estimate of the load and its 1-sigma; excited: this window updated it; updates: windows that did. valid: the
    window can be judged (no e-stop in it, every state present).
    """

    window_s: Annotated[float, Meta(ge=0.0, le=10.0, description="s")]
    accel: Vec3
    wheel_force: Vec3
    unexplained: Vec3
    unexplained_max: Annotated[float, Meta(ge=0.0, le=1e9, description="N")]
    wheel: Annotated[int, Meta(ge=1, le=3)] = 1
    m_model: Kilograms
    m_fit: Kilograms
    m_est: Kilograms
    m_std: Annotated[float, Meta(ge=0.0, le=1e6, description="kg")]
    excited: bool = False
    updates: Count = 0
    valid: bool = True


class StateEstimate(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The estimator's state (`state/estimate`) at control rate, for the controller and the monitor.

    X [m, m, rad] (θ continuous), Xdot [m/s, m/s, rad/s], std = 1-sigma of
    [x, y, θ, ẋ, ẏ, θ̇] (same units). pose_age_s [s] is how old the newest
    fused camera pose is (the frame's age, latency included; 1e6 before any);
    degraded says the estimate is coasting (pose too old or std too large),
    with why in `reason`. Same X/Xdot/stamp fields as PlantState, so a
    controller can take either.
    """

    X: Vec3
    Xdot: Vec3
    std: tuple[NonNegMetres, NonNegMetres, NonNegMetres, NonNegMetres, NonNegMetres, NonNegMetres]
    pose_age_s: Annotated[float, Meta(ge=0.0, le=1e6, description="s")] = 1e6
    degraded: bool = False
    poses: Count = 0
    reason: Text = ""
    source: Name = "estimator"


class SafetyStatus(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Live safety status (`safety/status`), 10 Hz and on every change.

    theta_dot, a, margin = a − |θ̇|, peak = running max |θ̇| (rad/s). collisions: whether the collision rule
    sees anything: "observed" (`sim/truth` flows, a simulated plant), "unobserved" (no `sim/truth`: the real
    robot, whose encoders know no obstacle, or none seen yet), "lost" (the run expects `sim/truth` and none came
    for longer than the monitor's timeout).
    """

    theta_dot: Finite
    a: Annotated[float, Meta(gt=0.0, le=10.0)]
    margin: Finite
    peak: Annotated[float, Meta(ge=0.0, le=1e6)]
    violations: Count = 0
    worst_stamp_ns: Stamp = 0
    mode: Literal["observe", "enforce"] = "observe"
    estop: bool = False
    source: Name = "state/plant"
    degraded: tuple[Name, ...] = ()
    reason: Text = ""
    plant: Literal["", "twin", "robot"] = ""  # the active plant (`plant/active`); "" in a run without one
    collisions: Literal["observed", "unobserved", "lost"] = "unobserved"


class EStop(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Emergency stop (`safety/estop`, latched): engaged or reset, with why and by whom.

    auth: the HMAC tag over the fields (`services.common.auth.estop_fields`); a reset is obeyed only
    with a valid, fresh one; engaging needs none.
    """

    engaged: bool
    reason: Text = ""
    source: Name = "user"
    auth: Tag = ""


class Verdict(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The enforcing monitor's verdict on one plant state (`safety/verdict`, one per `state/plant`).

    stamp_ns is the judged state's stamp; engaged: the monitor latched its e-stop since its previous
    verdict (judging this state, or any input before it). On the sim clock the twin waits for it
    before the next tick, so a latch acts at the next tick. It can only engage the plant's e-stop,
    never reset it; the e-stop itself still travels on `safety/estop`.
    """

    engaged: bool
    source: Name = "monitor"


class ServiceStatus(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Diagnostics of one service (`diag/<service>`, latched, and on change).

    Counts per key expression (relative to the robot prefix); `events` is
    the recent human-readable fault log (newest last). auth: the service's HMAC tag over its
    identity, state and stamp (`services.common.auth.status_fields`); the monitor honours "done"
    only with a valid one.
    """

    service: Name
    state: Literal["starting", "running", "stopping", "fault", "done"] = "running"
    received: dict[str, Count] = {}
    published: dict[str, Count] = {}
    rejected: dict[str, Count] = {}
    stale_events: Count = 0
    events: tuple[Text, ...] = ()
    extra: dict[str, Finite] = {}
    auth: Tag = ""


#: The plants behind the plant contract (`PlantState.source` of the twin and of the motor bridge).
PlantName = Literal["twin", "robot"]
#: The steps of a plant handover (services/common/handover.py).
HandoverStep = Literal["stand_down", "take_over", "abort", "resume"]


class PlantActive(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Which plant drives the robot (`plant/active`, latched): a run with a standby plant
    (`cushion run --standby`) has one, and each handover (`cushion switch`) a new one with a higher epoch.

    Published by the plant that becomes active, signed (auth: HMAC with the deployment key over
    `services.common.handover.active_fields`); the monitor counts only that plant's states.
    """

    plant: PlantName
    epoch: Count
    reason: Text = ""
    auth: Tag = ""


class PlantSwitch(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One step of a handover (`plant/switch`), from `cushion switch` to the plant `plant`.

    epoch: the epoch the handover makes (stand_down, take_over), the one voided (abort), or the new
    one (resume). X [m, m, rad], Xdot [m/s, m/s, rad/s]: take_over only, the state the new plant
    starts from (the old plant's last). auth: HMAC over `services.common.handover.switch_fields`;
    a plant obeys a step only with a valid, fresh tag.
    """

    step: HandoverStep
    plant: PlantName
    epoch: Count
    X: Vec3 = (0.0, 0.0, 0.0)
    Xdot: Vec3 = (0.0, 0.0, 0.0)
    source: Name = "user"
    auth: Tag = ""


class PlantHandover(Message, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A plant's answer to a PlantSwitch (`plant/handover`): done (ok) or refused, and why.

    request_ns: the answered request's stamp. stand_down: X, Xdot [m, m/s, rad, rad/s] and state_ns
    are the last state it published (it publishes none after this answer); take_over: state_ns is the
    stamp of its first state. auth: HMAC over `services.common.handover.handover_fields`.
    """

    plant: PlantName
    step: HandoverStep
    epoch: Count
    request_ns: Stamp
    ok: bool
    reason: Text = ""
    X: Vec3 = (0.0, 0.0, 0.0)
    Xdot: Vec3 = (0.0, 0.0, 0.0)
    state_ns: Stamp = 0
    auth: Tag = ""


#: Every message type, by name (used for schema export and the recorder).
MESSAGE_TYPES: dict[str, type[Message]] = {
    t.__name__: t
    for t in (
        Pose2D,
        Ranges,
        CameraFrame,
        Goal,
        Reference,
        Load,
        Gains,
        WheelForces,
        PlantState,
        SimTruth,
        ShadowResidual,
        StateEstimate,
        PoseLost,
        SafetyStatus,
        EStop,
        Verdict,
        ServiceStatus,
        PlantActive,
        PlantSwitch,
        PlantHandover,
    )
}

__all__ = [
    "CertifiedAxis",
    "CameraFrame",
    "EStop",
    "Gains",
    "GainsCertificate",
    "Goal",
    "Load",
    "MESSAGE_TYPES",
    "Message",
    "PlantActive",
    "PlantHandover",
    "PlantState",
    "PlantSwitch",
    "Pose2D",
    "PoseLost",
    "Ranges",
    "Reference",
    "SafetyStatus",
    "ServiceStatus",
    "ShadowResidual",
    "SimTruth",
    "StateEstimate",
    "U64_MAX",
    "Verdict",
    "WheelForces",
    "msgspec",
]
