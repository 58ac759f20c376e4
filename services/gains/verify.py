"""The certificate on the wire, and the check a receiver runs before it trusts a gain set.

The gain manager publishes every gain set with its certificate (`schemas.messages.Gains.certificate`:
per axis W, the decay rate, λ, the mismatch interval [b_min, b_max], the initial errors, the
reference-acceleration and output-peak bounds; the reference class, the load interval, m_nom, the
wheel-force bound). A receiver (the controller before it adopts, the monitor as an independent
watchdog) rebuilds the `Certificate` from the message and re-checks it with
`services.gains.certificate.check_certificate` (numpy eigenvalues, no solver), on ITS OWN model of
the robot and against ITS OWN requirements (`GainRequirements`): the safe rate a, the nominal load
m_nom, the loads that must be covered, the least reference class, initial-error box and decay, the
wheel-force limit and the control rate. A certificate can only be self-consistent; what it is
consistent *for* is the receiver's to demand, or a forger would certify feeble gains for a trivial
class (no loads but m_nom, no reference acceleration, no decay).

`check_gains` returns the list of failed items (empty = certified). Pure: numpy, no I/O, no cvxpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from schemas.messages import CertifiedAxis, Gains, GainsCertificate
from services.common.gains import Gains as GainSet
from services.common.limits import A_SAFE
from services.common.model import CONTROL_HZ, DEFAULT_F_MAX, PlantParams

from .bounds import (
    AXES,
    DEFAULT_ACC_PLAN,
    DEFAULT_ALPHA_PLAN,
    DEFAULT_DECAY,
    DEFAULT_DECAY_LIN,
    DEFAULT_INIT_ERROR,
    DEFAULT_LOAD_RANGE,
    DEFAULT_M_NOM,
    DEFAULT_Y_LIN,
    box_vertices,
    load_mismatch,
)
from .certificate import AxisCertificate, Certificate, CertificateError, ReferenceClass, check_certificate

#: Relative slack on the receiver's requirements: they are compared with numbers the gain manager
#: computed from the same defaults (0.8·a, ...), so only rounding separates them.
REL_TOL = 1e-9


@dataclass(frozen=True)
class GainRequirements:
    """What a receiver demands of a gain set, from its own configuration (never from the message).

    plant: the robot model (M, l, I0, r0; its load is not used); m_nom (kg): the load the
    controller's M0 assumes; loads (kg): the true loads the certificate must cover (the configured
    load range, or the newest reported load); a (rad/s): the safe |θ̇|; a_plan (rad/s), alpha_plan
    (rad/s²), acc_plan (m/s²): the least reference class the certificate must cover; init_error
    (rad, rad/s), init_error_lin (m, m/s): initial-error boxes every ellipsoid must contain; decay,
    decay_lin (1/s): the least decay rate on θ and on x, y; y_lin (m/s): the largest certified
    |ė_x|, |ė_y|; f_max (N): the wheel-force limit the certified peak must respect; control_hz: the
    rate the sampled loop must have been checked at. Defaults: the gain manager's.
    """

    plant: PlantParams = field(default_factory=PlantParams)
    m_nom: float = DEFAULT_M_NOM
    loads: tuple[float, float] = DEFAULT_LOAD_RANGE
    a: float = A_SAFE
    a_plan: float = 0.8 * A_SAFE
    alpha_plan: float = DEFAULT_ALPHA_PLAN
    acc_plan: float = DEFAULT_ACC_PLAN
    init_error: tuple[float, float] = DEFAULT_INIT_ERROR
    init_error_lin: tuple[float, float] = DEFAULT_INIT_ERROR
    decay: float = DEFAULT_DECAY
    decay_lin: float = DEFAULT_DECAY_LIN
    y_lin: float = DEFAULT_Y_LIN
    f_max: float = DEFAULT_F_MAX
    control_hz: int = CONTROL_HZ

    def validate(self) -> GainRequirements:
        """ValueError (one sentence) unless every requirement is a finite number in range; return self."""
        self.plant.validate()
        lo, hi = self.loads
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi <= 1e4):
            raise ValueError(f"load range must be 0 <= lo <= hi <= 1e4 kg, got {self.loads}.")
        for name in ("m_nom", "a", "a_plan", "alpha_plan", "acc_plan", "decay", "decay_lin", "y_lin", "f_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"gain requirement {name} must be a finite number >= 0, got {v!r}.")
        if not (0 < self.a and self.a_plan < self.a):
            raise ValueError(f"gain requirements need 0 <= a_plan < a, got a_plan {self.a_plan}, a {self.a}.")
        for name in ("init_error", "init_error_lin"):
            v = getattr(self, name)
            if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"gain requirement {name} must be two finite numbers >= 0, got {v!r}.")
        if not (isinstance(self.control_hz, int) and self.control_hz > 0):
            raise ValueError(f"gain requirement control_hz must be a positive integer, got {self.control_hz!r}.")
        return self

    def for_loads(self, loads: tuple[float, float]) -> GainRequirements:
        """The same requirements for another load interval (kg), e.g. a reported load."""
        return replace(self, loads=(float(loads[0]), float(loads[1])))


def certificate_message(cert: Certificate) -> GainsCertificate:
    """The wire form of a certificate (the Gains message carries a, the |θ̇| bound, a_plan, α_plan)."""
    r = cert.reference
    axes = tuple(CertifiedAxis(
        axis=name, kp=float(ac.kp), kd=float(ac.kd),
        W=((float(ac.W[0, 0]), float(ac.W[0, 1])), (float(ac.W[1, 0]), float(ac.W[1, 1]))),
        alpha=float(ac.alpha), lam=float(ac.lam), b_min=float(ac.b_min), b_max=float(ac.b_max),
        vertices=tuple((float(v[0]), float(v[1])) for v in ac.vertices), ref_accel=float(ac.ref_accel),
        y_req=float(ac.y_req), u_max=None if ac.u_max is None else float(ac.u_max),
        pole_max=None if ac.pole_max is None else float(ac.pole_max))
        for name, ac in ((n, cert.axes[n]) for n in AXES))
    return GainsCertificate(
        axes=axes, acc_plan=float(r.acc_plan), init_error=tuple(map(float, r.init_error)),
        init_error_lin=tuple(map(float, r.init_error_lin)), load_range=tuple(map(float, r.load_range)),
        m_nom=float(r.m_nom), wheel_force_bound=float(cert.wheel_force_bound),
        f_max=None if cert.f_max is None else float(cert.f_max), control_hz=cert.control_hz)


def certificate_from_message(msg: Gains, plant: PlantParams) -> Certificate:
    """Rebuild the Certificate a Gains message claims, on the receiver's `plant`; ValueError if incomplete."""
    c = msg.certificate
    if c is None:
        raise ValueError("no certificate (an uncertified gain set)")
    if msg.certified_bound is None or msg.a_plan is None or msg.alpha_plan is None:
        raise ValueError("certificate without certified_bound, a_plan and alpha_plan")
    names = tuple(ax.axis for ax in c.axes)
    if names != AXES:
        raise ValueError(f"certificate axes must be {AXES} in that order, got {names}")
    axes = {ax.axis: AxisCertificate(
        axis=ax.axis, kp=ax.kp, kd=ax.kd, W=np.array(ax.W, dtype=float), alpha=ax.alpha, lam=ax.lam,
        b_min=ax.b_min, b_max=ax.b_max, vertices=tuple(tuple(v) for v in ax.vertices), ref_accel=ax.ref_accel,
        y_req=ax.y_req, u_max=ax.u_max, pole_max=ax.pole_max, status="received") for ax in c.axes}
    ref = ReferenceClass(a_plan=msg.a_plan, alpha_plan=msg.alpha_plan, acc_plan=c.acc_plan,
                         init_error=tuple(c.init_error), init_error_lin=tuple(c.init_error_lin),
                         load_range=tuple(c.load_range), m_nom=c.m_nom)
    return Certificate(gains=GainSet(kp=tuple(msg.kp), kd=tuple(msg.kd), source=msg.source), axes=axes,
                       reference=ref, a=msg.a, theta_rate_bound=msg.certified_bound,
                       wheel_force_bound=c.wheel_force_bound, f_max=c.f_max, plant=plant, control_hz=c.control_hz,
                       solver="", status="received", solve_time_s=0.0, solves=0)


def _at_least(value: float, least: float) -> bool:
    return value >= least * (1.0 - REL_TOL)


def _at_most(value: float, most: float) -> bool:
    return value <= most * (1.0 + REL_TOL)


def check_requirements(cert: Certificate, req: GainRequirements) -> list[str]:
    """What the receiver demands beyond self-consistency; the failed items (empty = met)."""
    f: list[str] = []
    r = cert.reference
    if not _at_most(cert.a, req.a):
        f.append(f"certified for a = {cert.a:.6g} rad/s, above our a = {req.a:.6g}")
    if not math.isclose(r.m_nom, req.m_nom, rel_tol=1e-12, abs_tol=1e-9):
        f.append(f"certified for a nominal load m_nom = {r.m_nom:g} kg, ours is {req.m_nom:g} kg")
    lo, hi = req.loads
    if not (r.load_range[0] <= lo and r.load_range[1] >= hi):
        f.append(f"certified for loads {r.load_range[0]:g}-{r.load_range[1]:g} kg, not covering {lo:g}-{hi:g} kg")
    b = load_mismatch(req.plant, req.m_nom, req.loads)
    for name in AXES:
        ac = cert.axes[name]
        if not (ac.b_min <= ac.b_max and ac.b_min <= b[name][0] * (1 + 1e-12) and ac.b_max >= b[name][1] * (1 - 1e-12)):
            f.append(f"{name}: mismatch interval [{ac.b_min:.4g}, {ac.b_max:.4g}] does not cover "
                     f"[{b[name][0]:.4g}, {b[name][1]:.4g}] (loads {lo:g}-{hi:g} kg at m_nom {req.m_nom:g} kg)")
        least = req.decay if name == "theta" else req.decay_lin
        if not _at_least(ac.alpha, least):
            f.append(f"{name}: decay rate {ac.alpha:.4g} 1/s below the required {least:.4g} 1/s")
        if name != "theta" and not _at_most(ac.y_req, req.y_lin):
            f.append(f"{name}: velocity-error bound {ac.y_req:.4g} m/s above the required {req.y_lin:.4g} m/s")
    for what, have, least in (("a_plan", r.a_plan, req.a_plan), ("alpha_plan", r.alpha_plan, req.alpha_plan),
                              ("acc_plan", r.acc_plan, req.acc_plan)):
        if not _at_least(have, least):
            f.append(f"reference class {what} = {have:.4g} is narrower than the required {least:.4g}")
    if cert.f_max is None or not _at_most(cert.f_max, req.f_max):
        f.append(f"wheel-force bound held to f_max = {cert.f_max} N, not to ours ({req.f_max:g} N)")
    if cert.control_hz != req.control_hz:
        f.append(f"sampled loop checked at {cert.control_hz} Hz, not at our {req.control_hz} Hz")
    return f


def check_gains(msg: Gains, req: GainRequirements) -> list[str]:
    """Re-check the gains a message offers against `req`; the failed items (empty = certified).

    Uncertified (no certificate), a certificate for something else than `req`, or one whose LMIs,
    bounds or gains do not check out in numpy: each is a failure. Never raises for a decoded message.
    """
    try:
        cert = certificate_from_message(msg, req.plant)
    except ValueError as exc:
        return [str(exc)]
    f = check_requirements(cert, req)
    # The receiver's own initial-error boxes go in with the certificate's: the ellipsoids must hold them.
    need = {"x": req.init_error_lin, "y": req.init_error_lin, "theta": req.init_error}
    axes = {n: replace(ac, vertices=tuple(dict.fromkeys((*ac.vertices, *box_vertices(need[n])))))
            for n, ac in cert.axes.items()}
    try:
        with np.errstate(all="ignore"):  # a hostile W or K may overflow: every test fails on NaN
            check_certificate(replace(cert, axes=axes))
    except CertificateError as exc:
        f += exc.failures
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        f.append(f"the numpy check failed: {exc}")
    return f
