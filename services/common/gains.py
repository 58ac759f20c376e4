"""Gains of the computed-torque law eq. (6), u = B⁻¹(θ) M0 [Ẍ_d + Kp e1 + Kd e2], and the paper's presets.

Kp, Kd are diagonal; eq. (7)'s error dynamics ë1 = Kd ė1 + Kp e1 are stable for negative entries.
The controller, the gain manager (which publishes certified gains), the simulators and the run
summary share these types. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


def _vec3(name: str, value) -> tuple[float, float, float]:
    try:
        t = tuple(float(v) for v in value)
    except TypeError as exc:
        raise ValueError(f"{name} must be 3 numbers, got {value!r}.") from exc
    if len(t) != 3:
        raise ValueError(f"{name} must have 3 entries (x, y, θ), got {len(t)}.")
    return t  # type: ignore[return-value]


@dataclass(frozen=True)
class Gains:
    """Diagonal gains of eq. (6): kp (1/s²) and kd (1/s) per axis (x, y, θ), all < 0."""

    kp: tuple[float, float, float]
    kd: tuple[float, float, float]
    source: str = ""

    def validate(self) -> Gains:
        """Raise ValueError unless kp, kd are 3 finite strictly negative numbers; return self."""
        for name in ("kp", "kd"):
            vals = _vec3(name, getattr(self, name))
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"gain {name} must be finite, got {vals}.")
            if not all(v < 0 for v in vals):
                raise ValueError(f"gain {name} must be strictly negative on every axis (eq. 7), got {vals}.")
        return self

    @cached_property
    def kp_vec(self) -> np.ndarray:
        """kp as a read-only numpy 3-vector (the diagonal of Kp)."""
        v = np.array(self.kp, dtype=float)
        v.setflags(write=False)
        return v

    @cached_property
    def kd_vec(self) -> np.ndarray:
        """kd as a read-only numpy 3-vector (the diagonal of Kd)."""
        v = np.array(self.kd, dtype=float)
        v.setflags(write=False)
        return v

    @property
    def Kp(self) -> np.ndarray:
        """Kp = diag(kp) (1/s²)."""
        return np.diag(self.kp_vec)

    @property
    def Kd(self) -> np.ndarray:
        """Kd = diag(kd) (1/s)."""
        return np.diag(self.kd_vec)


PAPER_SAFE = Gains(
    kp=(-20.59, -25.34, -4.59),
    kd=(-5.18, -5.18, -10.02),
    source="paper Sec. V: 'safe' gains, said to solve LMIs (14), (20) (they cannot, docs/mathematics.md)",
).validate()
PAPER_UNCONSTRAINED = Gains(
    kp=(-51.0, -55.0, -21.0),
    kd=(-16.0, -28.0, -13.0),
    source="paper Sec. V: 'unconstrained' gains, tuned by hand",
).validate()
GAIN_PRESETS: dict[str, Gains] = {"paper-safe": PAPER_SAFE, "paper-unconstrained": PAPER_UNCONSTRAINED}
