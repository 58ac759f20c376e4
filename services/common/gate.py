"""The plant's safety gate: what force the wheels may apply, and why. Pure: no I/O, no physics.

Whatever drives the wheels (the twin's eq. (1) integration, the in-process simulators, a motor
bridge) asks this gate every control period. Its inputs are the run clock t (ns, sim or wall),
the latest command, the e-stop latch and the measured wheel rim speeds w (m/s: the twin's true
B(θ)ᵀ Ẋ, a bridge's encoders); it knows nothing else about the plant. The rules:

- watchdog: a command older than `cmd_timeout_s` (or stamped in the future, or none at all) is
  stale, and the gate gives zero force, and says so, until a fresh one arrives;
- e-stop: engaged by anyone, latched until an authenticated reset from one of `reset_sources`
  (the caller checks the reset's tag and freshness, `services.common.auth.check_reset`, and says
  whether it holds; a name alone proves nothing, since any session may claim one). While engaged
  only controlled-stop commands (mode "stop_estop") are obeyed, for at most `estop_stop_s`
  after the e-stop; after that, zero force whatever arrives. Of a controlled-stop command only
  the wheels that brake (f·w < 0) are obeyed; a wheel whose command would feed the robot energy
  (a wheel at rest included) gets the hold brake instead, so the stop can only take energy out;
- hold: once the gate has no command to obey (stale command, or an e-stop past its window), it
  gives zero force for `hold_after_s` (default 0: none) and then holds: every wheel brakes
  against its own rim speed, f = −brake_c · w, clipped to ±f_max (see `GateParams`), so a lost
  controller stops the robot within the stopping-distance budget instead of letting it coast;
- saturation: every wheel force is clipped to ±f_max on its own, and that is reported.

The gate keeps no state of its own: the hold timer (`zero_since_ns`) and the e-stop latch
(`estop_since_ns`) are inputs, and the updated values are returned, so the caller holds them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from services.common.model import DEFAULT_F_MAX, saturate

#: EStop sources whose reset the plant obeys (anyone may engage it).
RESET_SOURCES = ("user", "monitor")

#: The command mode of the controller's controlled stop, the only mode obeyed under an e-stop.
STOP_MODE = "stop_estop"


@dataclass(frozen=True)
class GateParams:
    """The gate's parameters (defaults as the twin's, deploy/params/twin.toml).

    f_max: per-wheel force limit (N); cmd_timeout_s: watchdog deadline on the command (s, run
    clock); estop_stop_s: how long after an e-stop controlled-stop commands are still obeyed (s);
    hold_after_s: with no command to obey, zero force for this long, then hold (s, run clock;
    0 = hold at once, math.inf = never: the frictionless plant coasts); brake_c: the hold brake's
    damping (N·s/m), f = −brake_c · w per wheel, clipped to f_max, as shorted motor windings do.
    Every wheel then only absorbs energy, and since B(θ)B(θ)ᵀ = diag(3/2, 3/2, 3l²) the
    unclipped brake decays ẋ, ẏ and θ̇ each exponentially (τ = (M+m)/(1.5·brake_c),
    (I0+m r0²)/(3 l² brake_c)): |θ̇| never grows while the plant holds, and a frictionless plant
    does not coast for ever. The defaults set the stopping-distance budget (README, Safety): at
    0.5 m/s and loads 0–75 kg, τ = 0.08–0.50 s, so 50 ms of watchdog at the last command plus the
    brake's 0.5 m/s · τ stop within 0.30 m; the deceleration, at most 1.5·brake_c·w/(M+m) =
    6 m/s² empty and 1.2 m/s² at 60 kg, is the brake's only cost. brake_c stays below the rate at
    which the 5 ms zero-order hold on the brake would overshoot θ̇ (dt/τ_θ < 1 for I0 + m r0² ≥
    0.67 kg·m²: brake_c < 220 N·s/m). reset_sources: the EStop sources whose reset is obeyed.
    """

    f_max: float = DEFAULT_F_MAX
    cmd_timeout_s: float = 0.05
    estop_stop_s: float = 3.0
    hold_after_s: float = 0.0
    brake_c: float = 120.0
    reset_sources: tuple[str, ...] = RESET_SOURCES

    def validate(self) -> GateParams:
        """Raise ValueError (one sentence) for a value the gate cannot work with; return self."""
        if not (self.f_max > 0):  # math.inf: no limit (the batch simulator's option)
            raise ValueError(f"f_max must be a positive number, got {self.f_max}")
        if not (math.isfinite(self.cmd_timeout_s) and self.cmd_timeout_s > 0):
            raise ValueError(f"cmd_timeout_s must be a positive number, got {self.cmd_timeout_s}")
        if self.estop_stop_s < 0:
            raise ValueError(f"estop_stop_s must be >= 0, got {self.estop_stop_s}")
        if not (self.hold_after_s >= 0 and (self.hold_after_s <= 3600 or self.hold_after_s == math.inf)):
            raise ValueError(f"hold_after_s must be in [0, 3600] s (0 = hold at once) or inf (never hold), "
                             f"got {self.hold_after_s}")
        if not (math.isfinite(self.brake_c) and self.brake_c > 0):
            raise ValueError(f"brake_c must be a positive number (N·s/m), got {self.brake_c}")
        if not all(isinstance(s, str) and s for s in self.reset_sources):
            raise ValueError(f"reset_sources must be non-empty names, got {self.reset_sources!r}")
        return self


class Command(NamedTuple):
    """A wheel-force command as the gate sees it: stamp (ns, run clock), u (N, per wheel), mode.

    A NamedTuple (immutable, and cheap to build: the simulators make one per tick).
    """

    stamp_ns: int
    u: np.ndarray
    mode: str = "track"


class GateReport(NamedTuple):
    """The gate's answer for one control period.

    u_applied: the force to apply (N); saturated: some wheel was clipped to ±f_max; cmd_stale:
    no fresh command (watchdog); estop: the e-stop is engaged; holding: the hold brake is on;
    zero_since_ns: the hold timer to pass back next period (start of the current stretch of zero
    force, ns; None while a command is obeyed).
    """

    u_applied: np.ndarray
    saturated: bool
    cmd_stale: bool
    estop: bool
    holding: bool = False
    zero_since_ns: int | None = None


RimSpeeds = np.ndarray | Callable[[], np.ndarray]


class PlantGate:
    """The gate (see the module docstring); build once from validated `GateParams`, then ask `force`."""

    __slots__ = ("params", "_f_max", "_timeout_ns", "_estop_ns", "_hold_ns", "_brake_c", "_reset")

    def __init__(self, params: GateParams | None = None) -> None:
        p = (params or GateParams()).validate()
        self.params = p
        self._f_max = float(p.f_max)
        self._timeout_ns = p.cmd_timeout_s * 1e9
        self._estop_ns = p.estop_stop_s * 1e9
        self._hold_ns = p.hold_after_s * 1e9
        self._brake_c = float(p.brake_c)
        self._reset = frozenset(p.reset_sources)

    # -- e-stop latch ------------------------------------------------------------------
    def may_reset(self, source: str, authentic: bool = False) -> bool:
        """Whether an e-stop reset from `source` is obeyed: an allowed source, and authenticated."""
        return authentic and source in self._reset

    def estop(self, t_ns: int, estop_since_ns: int | None, engaged: bool,
              source: str, authentic: bool = False) -> tuple[int | None, bool]:
        """The e-stop latch after an EStop message at t_ns: (estop_since_ns, obeyed).

        Engaging is obeyed from anyone and latches at the first engagement (engaging again does
        not restart the controlled-stop window); a reset is obeyed only from `reset_sources` and
        only when `authentic` (its tag verified and fresh).
        """
        if engaged:
            return (t_ns if estop_since_ns is None else estop_since_ns), True
        if not self.may_reset(source, authentic):
            return estop_since_ns, False
        return None, True

    # -- the force ---------------------------------------------------------------------
    def is_fresh(self, t_ns: int, cmd: Command | None) -> bool:
        """The watchdog: a command is fresh from its stamp until cmd_timeout_s later (inclusive)."""
        return cmd is not None and 0 <= t_ns - cmd.stamp_ns <= self._timeout_ns

    def force(self, t_ns: int, cmd: Command | None, w: RimSpeeds, estop_since_ns: int | None = None,
              zero_since_ns: int | None = None) -> GateReport:
        """The force to apply from t_ns for one period, and why.

        cmd: the latest command (None: none yet); w: the measured wheel rim speeds (m/s), or a
        function returning them, called only when the gate brakes (hold, or a wheel under
        e-stop); estop_since_ns: the e-stop latch (None: not engaged); zero_since_ns: the hold
        timer the previous report returned.
        """
        if estop_since_ns is None and cmd is not None and 0 <= t_ns - cmd.stamp_ns <= self._timeout_ns:
            u, sat = saturate(cmd.u, self._f_max)  # the common case, kept cheap for the 200 Hz loop
            return GateReport(u, sat, False, False)
        if not self.is_fresh(t_ns, cmd):
            return self._zero_or_hold(t_ns, w, True, estop_since_ns is not None, zero_since_ns)
        if not (t_ns - estop_since_ns <= self._estop_ns and cmd.mode == STOP_MODE):
            return self._zero_or_hold(t_ns, w, False, True, zero_since_ns)
        u, sat = saturate(cmd.u, self._f_max)
        brake, _, w = self._brake(w)
        return GateReport(np.where(u * w < 0.0, u, brake), sat, False, True)

    def _zero_or_hold(self, t_ns: int, w: RimSpeeds, stale: bool, estop: bool,
                      zero_since_ns: int | None) -> GateReport:
        """No command to obey: zero force, and after hold_after_s (at once by default) the hold brake."""
        since = t_ns if zero_since_ns is None else zero_since_ns
        if t_ns - since >= self._hold_ns:  # inf: never
            u, sat, _ = self._brake(w)
            return GateReport(u, sat, stale, estop, True, since)
        return GateReport(np.zeros(3), False, stale, estop, False, since)

    def _brake(self, w: RimSpeeds) -> tuple[np.ndarray, bool, np.ndarray]:
        """The hold brake f = −brake_c · w, clipped to f_max: (f N, clipped, w m/s)."""
        w = np.asarray(w() if callable(w) else w, dtype=float)
        u, sat = saturate(-self._brake_c * w, self._f_max)
        return u, sat, w
