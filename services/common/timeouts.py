"""The wall-time bounds of the sim lockstep's waits and the order they must keep, declared once.

On the sim clock each service answers tick t only once the samples it needs for t are there
(`services.runtime.lockstep.LockstepWait`); each such wait is bounded in wall time, and the bounds
must nest so that a fault is reported by the service that sees it. `WAITS` lists them, `NESTING` the
order with its reason (tests/unit/test_lockstep.py checks it, parameter files included). Every
default reads `WAITS`; a parameter file or a command-line option may still set another value.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Wait:
    """One bounded wall-time wait of the sim lockstep: which service waits, how long (wall s), for what,
    and where another bound may be set: `param`, a key of the service's parameter file
    (deploy/params/<service>.toml), or `option`, a command-line option of the service."""

    service: str
    timeout_s: float
    waits_for: str
    param: str | None = None
    option: str | None = None


WAITS: dict[str, Wait] = {w.service: w for w in (
    Wait("estimator", 0.5, "a camera frame's outcome (Pose2D or PoseLost)", option="--lockstep-timeout"),
    Wait("planner", 1.0, "the ranges stamped for its tick", option="--lockstep-timeout"),
    Wait("monitor", 1.0, "any plant state: a plant silent this long is gone, the monitor blind",
         param="state_wall_timeout_s"),
    Wait("controller", 2.0, "the reference sample its source promised", option="--lockstep-timeout"),
    Wait("twin", 4.0, "the command for its tick", param="lockstep_timeout_s"),
)}
"""Every lockstep bound (wall s), shortest first."""

NESTING: tuple[tuple[tuple[str, ...], str, str], ...] = (
    (("estimator",), "monitor",
     "while the estimator waits for a frame the twin publishes nothing; a camera that is behind is "
     "not a dead plant, so this wait must end (camera lost, coasting) before the monitor's bound does"),
    (("monitor",), "controller",
     "a stalled loop is the monitor's to stop (a plant silent past its bound); the controller's and "
     "the twin's waits, which only name the lost source, outlast it"),
    (("planner",), "controller",
     "the planner publishes the reference only after its own wait for ranges: a shorter controller "
     "wait would report the planner lost when the ultrasonics are"),
    (("estimator", "controller"), "twin",
     "the twin's wait for a command contains the estimator's wait and then the controller's (camera "
     "feedback), so a fault upstream is reported by the service that sees it, not as a lost controller"),
)
"""(inner waits, outer wait, reason): the inner waits, one after the other, must end before the outer."""


def default_timeout(service: str) -> float:
    """The lockstep bound (wall s) of service, from WAITS."""
    return WAITS[service].timeout_s


def nesting_violations(timeouts: dict[str, float]) -> list[str]:
    """Each NESTING rule the given bounds (service -> wall s; missing ones from WAITS) break."""
    t = {s: w.timeout_s for s, w in WAITS.items()} | dict(timeouts)
    out = []
    for inner, outer, why in NESTING:
        total = sum(t[s] for s in inner)
        if not total < t[outer]:
            out.append(f"{' + '.join(f'{s} {t[s]:g} s' for s in inner)} must be < {outer} {t[outer]:g} s: {why}")
    return out
