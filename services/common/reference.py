"""Reference samples as the planner and the reference source publish them, and the angle wrap.

Symbols follow the paper: X_d = [x_d, y_d, θ_d] (m, m, rad), Ẋ_d, Ẍ_d its derivatives. A sample is
valid at its stamp (run clock, integer ns) and is extrapolated to the controller's tick by
`reference_at`. Pure numpy/math: the controller, the planners, the metrics and the simulators share it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

_PI = math.pi
_TWO_PI = 2.0 * math.pi

RefMode = Literal["track", "arrived", "hold", "stop"]
REF_MODES: tuple[str, ...] = ("track", "arrived", "hold", "stop")


def wrap_angle(a):
    """Wrap angle(s) a (rad) to (−π, π]; −π maps to +π. Scalars give float, arrays give arrays."""
    if isinstance(a, float) or np.ndim(a) == 0:  # isinstance first: np.ndim costs ~1 µs a call
        # IEEE remainder is exact and lands in [−π, π]; only −π needs moving.
        r = math.remainder(float(a), _TWO_PI)
        return r + _TWO_PI if r <= -_PI else r
    a = np.asarray(a, dtype=float)
    w = _PI - np.mod(_PI - a, _TWO_PI)
    # np.mod can round up to exactly 2π for tiny negative arguments, which would give −π.
    return np.where(w <= -_PI, w + _TWO_PI, w)


@dataclass(frozen=True, eq=False)
class RefSample:
    """One reference sample as the planner/reference source publishes it.

    stamp_ns: time (run clock, ns) the sample is valid at; Xd (m, m, rad), Xd_dot,
    Xd_ddot its derivatives; next_ns: stamp at which the source promises the next sample
    (0 = no promise); mode: "track" | "arrived" | "hold" | "stop". After validation the three
    vectors are read-only arrays, and `floats` holds them as ((Xd), (Ẋd), (Ẍd)) tuples of floats.
    """

    stamp_ns: int
    Xd: np.ndarray
    Xd_dot: np.ndarray
    Xd_ddot: np.ndarray
    next_ns: int = 0
    mode: str = "track"

    def __post_init__(self) -> None:
        floats = []
        for name in ("Xd", "Xd_dot", "Xd_ddot"):
            v = np.array(getattr(self, name), dtype=float).reshape(-1)
            f = tuple(v.tolist())
            # math.isfinite per component: the same test as np.all(np.isfinite(v)), without 3 numpy calls.
            if len(f) != 3 or not (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])):
                raise ValueError(f"reference {name} must be 3 finite numbers, got {getattr(self, name)!r}.")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
            floats.append(f)
        if self.mode not in REF_MODES:
            raise ValueError(f"reference mode must be one of {REF_MODES}, got {self.mode!r}.")
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "next_ns", int(self.next_ns))
        # (Xd, Ẋd, Ẍd) as tuples of Python floats, for the scalar fast paths (controller, simulators);
        # not a dataclass field, so fields(), replace() and the messages do not see it.
        object.__setattr__(self, "floats", tuple(floats))


def reference_at(ref: RefSample, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evaluate the reference at t_ns by 2nd-order extrapolation from its stamp.

    Δt = (t − stamp) in s; Xd + Ẋd Δt + ½ Ẍd Δt², Ẋd + Ẍd Δt, Ẍd. Exact for the piecewise
    linear paths between corners; the θ component is not wrapped (e1 wraps it).
    """
    dt = (int(t_ns) - ref.stamp_ns) / 1e9
    Xd = ref.Xd + ref.Xd_dot * dt + 0.5 * ref.Xd_ddot * (dt * dt)
    return Xd, ref.Xd_dot + ref.Xd_ddot * dt, ref.Xd_ddot.copy()
