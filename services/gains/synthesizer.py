"""Gain synthesis and analysis: `GainSynthesizer` (solve, analyse) and the analysis results.

`GainSynthesizer.solve` turns a request (load interval, reference class, requirements) into
one synthesis SDP per axis (services/gains/sdp.py, the formulation is documented there),
takes the best λ of the line search, and returns a Certificate only after its numpy
re-check (services.gains.certificate.check_certificate) passed; a failure raises
CertificateError, never returns. Anything but an accepted solver status counts as
infeasible, and InfeasibleError names the constraint group whose removal makes the problem
feasible and what to relax. x and y have the same M + m, class and budget: the y problem is
the x problem and is solved once. With the defaults (α = 0.35 1/s on θ, 1.0 on x, y) the
decay rate binds on the step-designed θ problem and the output peak y on the rate-limited
one.

Reference figures (loads 0–75 kg, nominal 60 kg, θ axis; in brackets the design reference
figures that tests/unit/test_gains.py compares against): step design ξ0 = [0.649, 0],
y = 0.95a: kp = −0.241, kd = −0.791, |θ̇| ≤ 0.468 [−0.27, −0.77, 0.448]; rate-limited
design a_plan = 0.8a, α_plan = 1 rad/s², ē1 = 0.05 rad: kp ≈ −27.0, kd ≈ −35.9,
|θ̇| ≤ 0.4974 = 0.95a [−22.6, −34.8, ≤ 0.497]. The reference rate-limited gains are
certified at 0.4977 by `analyse` with the per-vertex disturbance bound, at 0.535 (> a) with
the uniform one; that is how the reference solve must have bounded w.

`GainSynthesizer.analyse` (and `analyse`) certify what GIVEN gains (e.g. the paper presets)
do: the heading-step bound per rad, the rate-limited class bound and the largest
common-Lyapunov decay rate, every ellipsoid re-checked in numpy.

Units: m, rad, s, kg, N; gains kp in 1/s², kd in 1/s. Pure: numpy and cvxpy, no I/O.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np

from services.common.gains import GAIN_PRESETS, Gains
from services.common.limits import A_SAFE
from services.common.model import CONTROL_HZ, DEFAULT_F_MAX, PlantParams
from services.gains.bounds import (
    AXES,
    DEFAULT_ACC_PLAN,
    DEFAULT_ALPHA_PLAN,
    DEFAULT_DECAY,
    DEFAULT_DECAY_LIN,
    DEFAULT_INIT_ERROR,
    DEFAULT_LOAD_RANGE,
    DEFAULT_M_NOM,
    DEFAULT_MARGIN,
    DEFAULT_THETA_SHARE,
    DEFAULT_Y_LIN,
    EQ13_STEP,
    axis_budgets,
    box_vertices,
    finite,
    load_mismatch,
    nonneg_pair,
)
from services.gains.certificate import (
    A_ERR,
    B_V,
    AxisCertificate,
    Certificate,
    CertificateError,
    GainsError,
    InfeasibleError,
    ReferenceClass,
    certified_wheel_force,
    check_axis,
    check_certificate,
    eigmax,
    eigmin,
    sym,
)
from services.gains.conic import ConicSynthesisSDP
from services.gains.sdp import (
    GROUPS,
    LAM_HI,
    LAM_LO,
    SDP_MARGIN,
    AnalysisSDP,
    Point,
    SynthesisSDP,
    line_search,
    solver_name,
)
from services.gains.search import Probe, derivative_search

#: Synthesis methods (see GainSynthesizer).
METHODS = ("fast", "golden")


@dataclass(frozen=True)
class _AxisSpec:
    """One axis's synthesis request (physical units); groups: the constraint groups imposed."""

    axis: str
    b_min: float
    b_max: float
    vertices: tuple[tuple[float, float], ...]
    y: float
    ref_accel: float
    alpha: float
    u_max: float | None
    pole_max: float | None

    @property
    def groups(self) -> frozenset[str]:
        g = {"decay", "output-peak"}
        if self.vertices:
            g.add("initial-set")
        if max(self.w) > 0:
            g.add("invariance")
        if self.u_max is not None:
            g.add("wheel-force")
        if self.pole_max is not None:
            g.add("pole-region")
        return frozenset(g)

    @property
    def w(self) -> tuple[float, float]:
        """Disturbance bounds |b_i − 1|·ref_accel at the two vertices."""
        return abs(self.b_min - 1.0) * self.ref_accel, abs(self.b_max - 1.0) * self.ref_accel

    def scaling(self) -> tuple[float, float]:
        e1 = max((abs(v[0]) for v in self.vertices), default=0.0)
        return (e1 if e1 > 0 else self.y * 1.0), self.y


# ----------------------------------------------------------------------------- analysis results


@dataclass(frozen=True, eq=False)
class StepAnalysis:
    """Heading steps (reference at rest after the step, robot at rest on the old heading).

    rate_per_rad: certified peak |θ̇| per rad of step (1/s; the bound is linear in the
    step); step: the step analysed (rad) and theta_rate_bound its bound (rad/s);
    max_safe_step: the largest step certified to keep |θ̇| ≤ a (rad); certificate: the
    θ-axis certificate for a unit step (W scales with step²).
    """

    rate_per_rad: float
    step: float
    theta_rate_bound: float
    max_safe_step: float
    certificate: AxisCertificate


@dataclass(frozen=True, eq=False)
class RateLimitedAnalysis:
    """The rate-limited class: per axis the smallest certifiable velocity-error bound.

    axes: AxisCertificates (y_bound = smallest √W22 found); theta_rate_bound = a_plan + y_θ
    (rad/s); certified: theta_rate_bound ≤ a; max_a_plan: the largest a_plan this would still
    certify, a − y_θ (rad/s; y_θ does not depend on a_plan).
    """

    axes: dict[str, AxisCertificate]
    theta_rate_bound: float
    certified: bool
    max_a_plan: float


@dataclass(frozen=True, eq=False)
class Analysis:
    """What the sound analysis certifies for GIVEN gains (e.g. the paper presets).

    decay: per axis the largest decay rate (1/s) with one quadratic Lyapunov function over
    the whole load interval; step, rate_limited: see their classes; solve_time_s, solves.
    """

    name: str
    gains: Gains
    a: float
    reference: ReferenceClass
    decay: dict[str, float]
    step: StepAnalysis
    rate_limited: RateLimitedAnalysis
    solver: str
    solve_time_s: float
    solves: int

    def to_dict(self) -> dict:
        r, s, rl = self.reference, self.step, self.rate_limited
        return {
            "name": self.name, "kp": list(self.gains.kp), "kd": list(self.gains.kd), "a": self.a,
            "load_range": list(r.load_range), "m_nom": r.m_nom, "decay": self.decay,
            "step": {"rate_per_rad": s.rate_per_rad, "step": s.step, "theta_rate_bound": s.theta_rate_bound,
                     "max_safe_step": s.max_safe_step, "certified": s.theta_rate_bound <= self.a},
            "rate_limited": {"a_plan": r.a_plan, "alpha_plan": r.alpha_plan, "acc_plan": r.acc_plan,
                             "init_error": list(r.init_error), "init_error_lin": list(r.init_error_lin),
                             "y": {k: v.y_bound for k, v in rl.axes.items()},
                             "lam": {k: v.lam for k, v in rl.axes.items()},
                             "theta_rate_bound": rl.theta_rate_bound, "certified": rl.certified,
                             "max_a_plan": rl.max_a_plan},
            "solver": self.solver, "solve_time_s": self.solve_time_s, "solves": self.solves,
        }


# ----------------------------------------------------------------------------- synthesizer


class GainSynthesizer:
    """Per-axis robust gain synthesis with parameterised SDPs built once and re-solved.

    plant: the robot (M, l, I0, r0; its load is ignored, loads come per call); m_nom: the
    load (kg) the controller's nominal M0 assumes; solver: "clarabel" (default) or "scs";
    control_hz: the control rate the sampled loop is checked at and the default pole bound
    (rad/s) derives from. Each problem structure (number of initial-error vertices, groups)
    is built on first use and then re-solved with new Parameter values; the last optimal
    λ per axis seeds the next line search. Not thread-safe.

    method (synthesis with CLARABEL; SCS always takes "golden"): "fast" (default) assembles
    the SDP in numpy for Clarabel (services/gains/conic.py) and searches λ with derivatives
    (services/gains/search.py); "golden" solves the same SDP through cvxpy with the
    golden-section search (sdp.line_search), the algorithm before issue 15, kept as the
    reference the bench and the tests compare against.
    """

    def __init__(self, plant: PlantParams | None = None, m_nom: float = DEFAULT_M_NOM, solver: str = "clarabel",
                 control_hz: int = CONTROL_HZ, method: str = "fast") -> None:
        self.plant = (plant or PlantParams()).validate()
        self.m_nom = finite("m_nom (kg)", m_nom, 0.0)
        self.solver = solver_name(solver)
        self.control_hz = int(control_hz)
        if self.control_hz <= 0:
            raise ValueError(f"control_hz must be > 0, got {control_hz!r}.")
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}.")
        self.method = method
        self._synth: dict[tuple, SynthesisSDP] = {}
        self._conic: dict[tuple, ConicSynthesisSDP] = {}
        self._anal: dict[tuple, AnalysisSDP] = {}
        self._lam_hint: dict[tuple, float] = {}

    @property
    def compiled(self) -> int:
        """Number of distinct SDPs built so far (re-solves do not add any)."""
        return len(self._synth) + len(self._conic) + len(self._anal)

    # -- synthesis --------------------------------------------------------------------

    def _sdp(self, nv: int, groups: frozenset[str]) -> SynthesisSDP:
        key = (nv, groups)
        if key not in self._synth:
            self._synth[key] = SynthesisSDP(nv, groups)
        return self._synth[key]

    def _conic_sdp(self, nv: int, groups: frozenset[str]) -> ConicSynthesisSDP:
        key = (nv, groups)
        if key not in self._conic:
            self._conic[key] = ConicSynthesisSDP(nv, groups)
        return self._conic[key]

    def _solve_axis(self, spec: _AxisSpec, solver: str, groups: frozenset[str] | None = None,
                    use_hint: bool = True) -> tuple[Point | None, int, str]:
        """Best point for spec with the given groups (default: all of spec's); (point, solves, status)."""
        groups = spec.groups if groups is None else groups
        fast = self.method == "fast"
        conic = fast and solver == "CLARABEL"
        sdp = (self._conic_sdp if conic else self._sdp)(len(spec.vertices), groups)
        d1, d2 = spec.scaling()
        delta = SDP_MARGIN[solver]
        sdp.r.value = d2 / d1
        sdp.g[0].value, sdp.g[1].value = spec.b_min / d2, spec.b_max / d2
        sdp.al2.value = 2.0 * spec.alpha
        sdp.delta.value = delta
        sdp.y2.value = (spec.y / d2) ** 2
        sdp.u2.value = (spec.u_max**2 * (1.0 - delta)) if spec.u_max is not None else 1.0
        sdp.q.value = spec.pole_max / 2.0 if spec.pole_max is not None else 1.0
        for p, v in zip(sdp.xi0, spec.vertices, strict=True):
            p.value = np.array([v[0] / d1, v[1] / d2])
        w_s = [w / d2 for w in spec.w]
        if "invariance" not in groups:
            pt = sdp.solve(solver)
            return (pt if math.isfinite(pt.value) else None), 1, pt.status

        last_status = {"s": ""}
        rejected: list[str] = []
        verify = groups == spec.groups

        def evaluate(lam: float) -> Point:
            sdp.lam.value = lam
            sdp.wl[0].value, sdp.wl[1].value = w_s[0] ** 2 / lam, w_s[1] ** 2 / lam
            pt = sdp.solve(solver)
            last_status["s"] = pt.status
            if verify and math.isfinite(pt.value) and (solver == "SCS" or pt.status != cp.OPTIMAL):
                # Only points that pass the numpy check compete (SCS can report optimal or
                # optimal_inaccurate for a point that violates an LMI). CLARABEL's optimal points
                # (margin 1e-6, interior point) are checked once: through cvxpy in check_certificate,
                # on the conic route also by the search's `accept` below (one optimal point in the flat
                # region where the decay rate binds missed the initial-set containment by 2e-8 there).
                bad = check_axis(self._axis_certificate(spec, pt, 0), self.control_hz)
                if bad:
                    rejected[:] = bad
                    return Point(pt.status, math.inf)
            return pt

        hkey = (spec.axis, groups, fast)
        hint = self._lam_hint.get(hkey) if use_hint else None
        if fast:
            def probe(lam: float) -> Probe:
                pt = evaluate(lam)
                g = sdp.dmu_dlam() if math.isfinite(pt.value) else None
                return Probe(lam, pt.value, None if g is None else g * lam, pt)

            def accept(pr: Probe) -> bool:
                if not verify:
                    return True
                bad = check_axis(self._axis_certificate(spec, pr.point, 0), self.control_hz)
                if bad:
                    rejected[:] = bad
                return not bad

            pr, n = derivative_search(probe, hint, accept)
            best = pr.point if pr is not None else None
        else:
            best, n = line_search(evaluate, hint)
        if best is not None:
            self._lam_hint[hkey] = best.lam
            return best, n, best.status
        if rejected:
            raise CertificateError([f"{spec.axis}: every solver-accepted λ failed the check, e.g. {rejected[0]}"])
        return None, n, last_status["s"] or cp.INFEASIBLE

    def _axis_certificate(self, spec: _AxisSpec, pt: Point, solves: int) -> AxisCertificate:
        d1, d2 = spec.scaling()
        D = np.diag([d1, d2])
        Wt, Yt = pt.sol
        Wt = sym(Wt)
        K = (Yt @ np.linalg.inv(Wt)) @ np.diag([1.0 / d1, 1.0 / d2])
        return AxisCertificate(
            axis=spec.axis, kp=float(K[0, 0]), kd=float(K[0, 1]), W=sym(D @ Wt @ D), alpha=spec.alpha,
            lam=pt.lam if "invariance" in spec.groups else 0.0, b_min=spec.b_min, b_max=spec.b_max,
            vertices=spec.vertices, ref_accel=spec.ref_accel, y_req=spec.y, u_max=spec.u_max, pole_max=spec.pole_max,
            status=pt.status, solves=solves)

    def _describe(self, spec: _AxisSpec, group: str, unit: str) -> tuple[str, str]:
        """(what the group demands, how to relax it) for InfeasibleError."""
        th = spec.axis == "theta"
        e = spec.vertices[0] if spec.vertices else (0.0, 0.0)
        return {
            "decay": (f"the decay rate α = {spec.alpha:.4g} 1/s", "lower the decay rate (decay)"),
            "initial-set": (f"the initial-error containment (|e1| ≤ {abs(e[0]):.4g} {unit}, |e2| ≤ {abs(e[1]):.4g} "
                            f"{unit}/s)", "shrink the initial-error set (init_error)"),
            "output-peak": (f"the velocity-error peak |e2| ≤ y = {spec.y:.4g} {unit}/s",
                            "raise a or lower a_plan (y = margin·a − a_plan)" if th else "raise y_lin"),
            "wheel-force": (f"the wheel-force budget |Kξ| ≤ {spec.u_max or 0:.4g} {unit}/s²",
                            "raise f_max, lower acc_plan/alpha_plan or change theta_share"),
            "invariance": (f"invariance under the feedforward mismatch |w| ≤ {max(spec.w):.4g} {unit}/s²",
                           ("lower alpha_plan" if th else "lower acc_plan") + " or narrow the load interval"),
            "pole-region": (f"the pole region |s| ≤ {spec.pole_max or 0:.4g} rad/s",
                            "raise pole_max (needs a faster control rate)"),
        }[group]

    def _infeasible(self, spec: _AxisSpec, solver: str, status: str) -> InfeasibleError:
        unit = "rad" if spec.axis == "theta" else "m"
        binding = []
        for g in GROUPS:
            if g in spec.groups:
                pt, _, _ = self._solve_axis(spec, solver, spec.groups - {g}, use_hint=False)
                if pt is not None:
                    binding.append(g)
        groups = binding or [g for g in GROUPS if g in spec.groups]
        desc = tuple(self._describe(spec, g, unit)[0] for g in groups)
        relax = tuple(self._describe(spec, g, unit)[1] for g in binding)
        return InfeasibleError(spec.axis, status, tuple(binding), desc, relax)

    def solve(
        self,
        load_range: tuple[float, float] = DEFAULT_LOAD_RANGE,
        *,
        m_nom: float | None = None,
        a: float = A_SAFE,
        a_plan: float | None = None,
        alpha_plan: float = DEFAULT_ALPHA_PLAN,
        init_error: tuple[float, float] = DEFAULT_INIT_ERROR,
        y: float | None = None,
        margin: float = DEFAULT_MARGIN,
        decay: float = DEFAULT_DECAY,
        decay_lin: float = DEFAULT_DECAY_LIN,
        acc_plan: float = DEFAULT_ACC_PLAN,
        y_lin: float = DEFAULT_Y_LIN,
        init_error_lin: tuple[float, float] = DEFAULT_INIT_ERROR,
        f_max: float | None = DEFAULT_F_MAX,
        theta_share: float = DEFAULT_THETA_SHARE,
        pole_max: float | str | None = "auto",
        solver: str | None = None,
    ) -> Certificate:
        """Synthesise Kp, Kd for true loads in load_range (kg) and return the checked Certificate.

        m_nom: controller's nominal load (kg), default the synthesizer's; a: safe |θ̇| (rad/s);
        a_plan (rad/s, default 0.8 a), alpha_plan (rad/s²): the rate-limited heading class
        (0, 0 = a heading step, given as init_error); init_error: θ initial-error box
        (ē1 rad, ē2 rad/s); y: θ velocity-error bound (rad/s), default margin·a − a_plan;
        decay, decay_lin: α (1/s) on θ and on x, y; acc_plan (m/s²), y_lin (m/s), init_error_lin (m, m/s):
        the x/y class and bound; f_max: wheel-force limit (N) split by `axis_budgets` with
        theta_share (None = no bound); pole_max: pole-region radius (rad/s), "auto" = the
        control rate in rad/s, None = none; solver: override ("clarabel" | "scs").
        ValueError for a bad request; InfeasibleError; CertificateError (never returned).
        """
        t0 = time.perf_counter()
        solver = self.solver if solver is None else solver_name(solver)
        a = finite("a (rad/s)", a, 0.0, strict=True)
        a_plan = 0.8 * a if a_plan is None else finite("a_plan (rad/s)", a_plan, 0.0)
        alpha_plan = finite("alpha_plan (rad/s²)", alpha_plan, 0.0)
        margin = finite("margin", margin, 0.0, strict=True)
        if margin > 1.0:
            raise ValueError(f"margin must be in (0, 1], got {margin!r}.")
        y_th = margin * a - a_plan if y is None else finite("y (rad/s)", y, 0.0, strict=True)
        if y_th <= 0:
            raise ValueError(f"a_plan = {a_plan:.4g} rad/s leaves no room for the tracking error under "
                             f"margin·a = {margin * a:.4g} rad/s; lower a_plan.")
        if a_plan + y_th > a * (1 + 1e-12):
            raise ValueError(f"a_plan + y = {a_plan + y_th:.4g} rad/s exceeds a = {a:.4g} rad/s.")
        decay = finite("decay (1/s)", decay, 0.0)
        decay_lin = finite("decay_lin (1/s)", decay_lin, 0.0)
        acc_plan = finite("acc_plan (m/s²)", acc_plan, 0.0)
        y_lin = finite("y_lin (m/s)", y_lin, 0.0, strict=True)
        init_error = nonneg_pair("init_error (rad, rad/s)", init_error)
        init_error_lin = nonneg_pair("init_error_lin (m, m/s)", init_error_lin)
        theta_share = finite("theta_share", theta_share, 0.0, strict=True)
        if theta_share >= 1.0:
            raise ValueError(f"theta_share must be in (0, 1), got {theta_share!r}.")
        m_nom = self.m_nom if m_nom is None else finite("m_nom (kg)", m_nom, 0.0)
        lo, hi = nonneg_pair("load_range (kg)", load_range)
        if lo > hi:
            raise ValueError(f"load_range must be (lo, hi) with lo <= hi, got {load_range!r}.")
        if pole_max == "auto":
            pole_max = float(self.control_hz)
        elif pole_max is not None:
            pole_max = finite("pole_max (rad/s)", pole_max, 0.0, strict=True)
        budgets = None
        if f_max is not None:
            f_max = finite("f_max (N)", f_max, 0.0, strict=True)
            budgets = axis_budgets(self.plant, m_nom, f_max, acc_plan, alpha_plan, theta_share)

        bmap = load_mismatch(self.plant, m_nom, (lo, hi))
        specs = {}
        for axis in ("x", "theta"):
            b_min, b_max = bmap[axis]
            th = axis == "theta"
            specs[axis] = _AxisSpec(
                axis=axis, b_min=b_min, b_max=b_max, vertices=box_vertices(init_error if th else init_error_lin),
                y=y_th if th else y_lin, ref_accel=alpha_plan if th else acc_plan,
                alpha=decay if th else decay_lin,
                u_max=budgets[axis] if budgets else None, pole_max=pole_max)
        axes: dict[str, AxisCertificate] = {}
        solves = 0
        for axis, spec in specs.items():
            pt, n, status = self._solve_axis(spec, solver)
            solves += n
            if pt is None:
                raise self._infeasible(spec, solver, status)
            axes[axis] = self._axis_certificate(spec, pt, n)
        # x and y share M + m, the budget and the class: the y problem is the x problem.
        axes["y"] = replace(axes["x"], axis="y", W=axes["x"].W.copy())
        axes = {k: axes[k] for k in AXES}
        ref = ReferenceClass(a_plan=a_plan, alpha_plan=alpha_plan, acc_plan=acc_plan, init_error=init_error,
                             init_error_lin=init_error_lin, load_range=(lo, hi), m_nom=m_nom)
        gains = Gains(kp=tuple(axes[k].kp for k in AXES), kd=tuple(axes[k].kd for k in AXES),  # type: ignore[arg-type]
                      source=f"LMI (docs/mathematics.md): loads {lo:g}-{hi:g} kg, nominal {m_nom:g} kg, "
                             f"|θ̇| ≤ {a_plan + axes['theta'].y_bound:.4f} rad/s for |θ̇_d| ≤ {a_plan:.4g}, "
                             f"|θ̈_d| ≤ {alpha_plan:.4g}")
        status = cp.OPTIMAL if all(v.status == cp.OPTIMAL for v in axes.values()) else cp.OPTIMAL_INACCURATE
        cert = Certificate(
            gains=gains, axes=axes, reference=ref, a=a, theta_rate_bound=a_plan + axes["theta"].y_bound,
            wheel_force_bound=certified_wheel_force(self.plant, ref, axes), f_max=f_max, plant=self.plant,
            control_hz=self.control_hz, solver=solver, status=status, solve_time_s=0.0, solves=solves)
        check_certificate(cert)
        return replace(cert, solve_time_s=time.perf_counter() - t0)

    # -- analysis of given gains ------------------------------------------------------

    def _asdp(self, nv: int, dist: bool, feasibility: bool = False) -> AnalysisSDP:
        key = (nv, dist, feasibility)
        if key not in self._anal:
            self._anal[key] = AnalysisSDP(nv, dist, feasibility)
        return self._anal[key]

    def _set_fixed(self, sdp: AnalysisSDP, kp: float, kd: float, b: tuple[float, float], d1: float, d2: float,
                   vertices: tuple[tuple[float, float], ...], delta: float) -> None:
        sdp.r.value = d2 / d1
        k = np.array([[kp * d1 / d2, kd]])
        sdp.kb[0].value, sdp.kb[1].value = b[0] * k, b[1] * k
        sdp.delta.value = delta
        for p, v in zip(sdp.xi0, vertices, strict=True):
            p.value = np.array([v[0] / d1, v[1] / d2])

    def _decay_rate(self, kp: float, kd: float, b: tuple[float, float], solver: str) -> tuple[float, int]:
        """Largest α (1/s) with one W: A_cl W + W A_clᵀ + 2αW ≺ 0 at both vertices (bisection, each
        accepted W re-checked in numpy)."""
        hi = min(-float(np.linalg.eigvals(A_ERR + bi * B_V @ np.array([[kp, kd]])).real.max()) for bi in b)
        if not hi > 0:
            return 0.0, 0
        sdp = self._asdp(0, False, feasibility=True)
        d1 = 1.0
        d2 = math.sqrt(b[1] * abs(kp)) or 1.0
        self._set_fixed(sdp, kp, kd, b, d1, d2, (), SDP_MARGIN[solver])
        lo_a, hi_a, n = 0.0, hi, 0
        for _ in range(14):
            mid = 0.5 * (lo_a + hi_a)
            sdp.al2.value = 2.0 * mid
            n += 1
            pt = sdp.solve(solver)
            ok = False
            if math.isfinite(pt.value):
                W = pt.sol[0]
                ok = eigmin(W) > 0 and all(
                    eigmax(An @ W + W @ An.T + 2.0 * mid * W) < 0
                    for An in (np.array([[0.0, d2 / d1], [bi * kp * d1 / d2, bi * kd]]) for bi in b))
            if ok:
                lo_a = mid
            else:
                hi_a = mid
        return lo_a, n

    def _fixed_axis(self, axis: str, kp: float, kd: float, b: tuple[float, float],
                    vertices: tuple[tuple[float, float], ...], ref_accel: float, solver: str) -> AxisCertificate:
        """Smallest-√W22 invariant ellipsoid for fixed gains; InfeasibleError if none (unstable gains)."""
        e1 = max((abs(v[0]) for v in vertices), default=0.0) or 1.0
        w = (abs(b[0] - 1.0) * ref_accel, abs(b[1] - 1.0) * ref_accel)
        d2 = max(math.sqrt(b[1] * abs(kp)) * e1, max(wi / (bi * abs(kd)) for wi, bi in zip(w, b, strict=True)), 1e-9)
        dist = max(w) > 0
        sdp = self._asdp(len(vertices), dist)
        self._set_fixed(sdp, kp, kd, b, e1, d2, vertices, SDP_MARGIN[solver])
        sdp.al2.value = 0.0
        if dist:
            def evaluate(lam: float) -> Point:
                sdp.lam.value = lam
                sdp.wl[0].value, sdp.wl[1].value = (w[0] / d2) ** 2 / lam, (w[1] / d2) ** 2 / lam
                return sdp.solve(solver)

            pt, n = line_search(evaluate, self._lam_hint.get(("fixed", axis, kp, kd)))
        else:
            pt, n = sdp.solve(solver), 1
            pt = pt if math.isfinite(pt.value) else None
        if pt is None:
            raise GainsError(f"no invariant ellipsoid found for the {axis} gains kp = {kp:.6g}, kd = {kd:.6g} "
                             f"(λ searched over [{LAM_LO:g}, {LAM_HI:g}] 1/s).")
        if dist:
            self._lam_hint[("fixed", axis, kp, kd)] = pt.lam
        D = np.diag([e1, d2])
        W = sym(D @ sym(pt.sol[0]) @ D)
        return AxisCertificate(axis=axis, kp=kp, kd=kd, W=W, alpha=0.0, lam=pt.lam if dist else 0.0,
                               b_min=b[0], b_max=b[1], vertices=vertices, ref_accel=ref_accel,
                               y_req=math.sqrt(W[1, 1]) * (1.0 + 1e-12), status=pt.status, solves=n)

    def analyse(
        self,
        gains: Gains | str,
        load_range: tuple[float, float] = DEFAULT_LOAD_RANGE,
        *,
        m_nom: float | None = None,
        a: float = A_SAFE,
        step: float = EQ13_STEP,
        a_plan: float | None = None,
        alpha_plan: float = DEFAULT_ALPHA_PLAN,
        init_error: tuple[float, float] = DEFAULT_INIT_ERROR,
        acc_plan: float = DEFAULT_ACC_PLAN,
        init_error_lin: tuple[float, float] = DEFAULT_INIT_ERROR,
        solver: str | None = None,
    ) -> Analysis:
        """What can be certified for given gains (Gains or preset name) over true loads in load_range (kg).

        Steps (θ): the smallest velocity-error bound of an invariant ellipsoid containing
        ξ0 = [1 rad, 0] (W is the only variable, min W22 directly), scaled by the step (rad);
        the largest safe step is a divided by that rate. Rate-limited class (a_plan default
        0.8 a, alpha_plan, init_error; x/y: acc_plan, init_error_lin): per axis the smallest
        y with an invariant ellipsoid (λ line search), |θ̇| ≤ a_plan + y_θ. Decay: largest
        common-Lyapunov decay rate. Every ellipsoid is re-checked (`check_axis`).
        """
        t0 = time.perf_counter()
        solver = self.solver if solver is None else solver_name(solver)
        if isinstance(gains, str):
            if gains not in GAIN_PRESETS:
                raise ValueError(f"unknown gain preset {gains!r}; known: {', '.join(sorted(GAIN_PRESETS))}.")
            name, g = gains, GAIN_PRESETS[gains]
        else:
            name, g = (gains.source or "custom"), gains.validate()
        a = finite("a (rad/s)", a, 0.0, strict=True)
        a_plan = 0.8 * a if a_plan is None else finite("a_plan (rad/s)", a_plan, 0.0)
        alpha_plan = finite("alpha_plan (rad/s²)", alpha_plan, 0.0)
        acc_plan = finite("acc_plan (m/s²)", acc_plan, 0.0)
        step = finite("step (rad)", step, 0.0)
        init_error = nonneg_pair("init_error (rad, rad/s)", init_error)
        init_error_lin = nonneg_pair("init_error_lin (m, m/s)", init_error_lin)
        m_nom = self.m_nom if m_nom is None else finite("m_nom (kg)", m_nom, 0.0)
        lo, hi = nonneg_pair("load_range (kg)", load_range)
        if lo > hi:
            raise ValueError(f"load_range must be (lo, hi) with lo <= hi, got {load_range!r}.")
        bmap = load_mismatch(self.plant, m_nom, (lo, hi))
        solves = 0
        decay: dict[str, float] = {}
        for i, axis in enumerate(AXES):
            if axis == "y" and g.kp[1] == g.kp[0] and g.kd[1] == g.kd[0]:
                decay["y"] = decay["x"]
                continue
            decay[axis], n = self._decay_rate(g.kp[i], g.kd[i], bmap[axis], solver)
            solves += n
        failures: list[str] = []
        unit = self._fixed_axis("theta", g.kp[2], g.kd[2], bmap["theta"], ((1.0, 0.0),), 0.0, solver)
        solves += unit.solves
        failures += [f"theta (step): {m}" for m in check_axis(unit, self.control_hz)]
        rate = unit.y_bound
        step_res = StepAnalysis(rate_per_rad=rate, step=step, theta_rate_bound=rate * step,
                                max_safe_step=a / rate, certificate=unit)
        rl: dict[str, AxisCertificate] = {}
        for i, axis in enumerate(AXES):
            if axis == "y" and g.kp[1] == g.kp[0] and g.kd[1] == g.kd[0]:
                rl["y"] = replace(rl["x"], axis="y", W=rl["x"].W.copy())
                continue
            th = axis == "theta"
            ac = self._fixed_axis(axis, g.kp[i], g.kd[i], bmap[axis],
                                  box_vertices(init_error if th else init_error_lin),
                                  alpha_plan if th else acc_plan, solver)
            solves += ac.solves
            failures += [f"{axis} (rate-limited): {m}" for m in check_axis(ac, self.control_hz)]
            rl[axis] = ac
        if failures:
            raise CertificateError(failures)
        bound = a_plan + rl["theta"].y_bound
        rl_res = RateLimitedAnalysis(axes=rl, theta_rate_bound=bound, certified=bound <= a,
                                     max_a_plan=a - rl["theta"].y_bound)
        ref = ReferenceClass(a_plan=a_plan, alpha_plan=alpha_plan, acc_plan=acc_plan, init_error=init_error,
                             init_error_lin=init_error_lin, load_range=(lo, hi), m_nom=m_nom)
        return Analysis(name=name, gains=g, a=a, reference=ref, decay=decay, step=step_res, rate_limited=rl_res,
                        solver=solver, solve_time_s=time.perf_counter() - t0, solves=solves)


def analyse(gains: Gains | str, load_range: tuple[float, float] = DEFAULT_LOAD_RANGE, *, solver: str = "clarabel",
            **kw) -> Analysis:
    """`GainSynthesizer(solver=solver).analyse(gains, load_range, **kw)` (see there)."""
    return GainSynthesizer(solver=solver).analyse(gains, load_range, **kw)
