"""The λ line search with derivatives: from the previous optimum downhill, then regula falsi or bisection.

μ*(λ), the optimal synthesis objective at a fixed S-procedure multiplier λ, is finite on an
interval of λ and, where finite, smooth with the derivative the solve returns (the duals of
the invariance LMIs, envelope theorem: services/gains/conic.py, sdp.SynthesisSDP.dmu_dlam).
On every request measured it is convex in t = log λ with its minimum just inside the upper
end of the interval (the default θ and x problems: at about 0.94 of λ_max = y/ē1, where dμ/dt
rises steeply) or flat (the decay rate binds: any λ there is optimal). The golden-section
search of services/gains/sdp.py (`line_search`, values only) spends 17 solves per axis on a
first solve and 8–15 on a re-solve; this one 6–8 and 2–11:

1. start at the hint (the last optimum for this axis and structure) or at λ = 1, the
   geometric centre of [LAM_LO, LAM_HI]; if that is infeasible, the points of the golden
   search's grid and its midpoints (17 points, a factor 1.78 apart) in order of distance,
   so an infeasible request is declared infeasible after the same coverage as before;
2. step downhill (against the sign of g = dμ/dt) by a factor HINT_STEP (less where μ is
   nearly flat at the start), the stride doubling while g keeps its sign, until g changes
   sign (an interior bracket), the problem turns infeasible (an end bracket) or the range
   [LAM_LO, LAM_HI] ends;
3. an end bracket is cut at the zero of g extrapolated from the last two feasible probes
   (kept in the bracket's 10–60 %) or halved, until it is narrower than a factor EDGE_TOL or
   g changes sign; an interior bracket by regula falsi on g with the Illinois rule, until the
   convexity bound (the tangents at its ends) says it cannot gain RTOL of μ any more.

The result is the feasible probe of least μ that passes `accept` (the numpy check). Any
feasible λ gives a valid certificate (the check decides, not the search): the search only
decides how gentle the gains are; the certified |θ̇| bound does not depend on λ where the
output peak binds. Pure Python.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

#: Search range (1/s), the golden search's grid spacing on it, first stride (a factor), stop tolerances.
LAM_LO, LAM_HI = 1e-2, 1e2
GRID_POINTS = 17  # the golden search's 9-point grid and its 8 midpoints
HINT_STEP = 1.15
MIN_STEP = 1.01
EDGE_TOL = 1.02
RTOL = 1e-4
MAX_EVALS = 40


@dataclass
class Probe:
    """One solve at λ: value μ* (inf = infeasible), g = dμ*/d log λ (None if infeasible), the solver's point."""

    lam: float
    value: float
    g: float | None
    point: object


def derivative_search(evaluate: Callable[[float], Probe], hint: float | None = None,
                      accept: Callable[[Probe], bool] | None = None) -> tuple[Probe | None, int]:
    """Minimise evaluate(λ).value over λ in [LAM_LO, LAM_HI] (see the module docstring); (best probe, solves).

    The result is the feasible probe of least value that `accept` passes (the numpy check, asked
    lazily from the best down, so once in the usual case); None if there is none.
    """
    probes: dict[float, Probe] = {}
    _search(evaluate, hint, probes)
    for p in sorted((p for p in probes.values() if math.isfinite(p.value)), key=lambda p: p.value):
        if accept is None or accept(p):
            return p, len(probes)
    return None, len(probes)


def _search(evaluate: Callable[[float], Probe], hint: float | None, probes: dict[float, Probe]) -> None:
    """The search itself: fills `probes` (log λ rounded → Probe)."""
    t_lo, t_hi = math.log(LAM_LO), math.log(LAM_HI)

    def f(t: float) -> Probe:
        key = round(min(max(t, t_lo), t_hi), 12)
        if key not in probes:
            probes[key] = evaluate(math.exp(key))
        return probes[key]

    def ok(p: Probe) -> bool:
        return math.isfinite(p.value) and p.g is not None and math.isfinite(p.g)

    def flat(p: Probe) -> bool:
        return abs(p.g) <= RTOL * abs(p.value)

    # 1. a feasible start: the hint, else λ = 1, else the golden search's grid by distance.
    t0 = math.log(hint) if hint is not None and math.isfinite(hint) and LAM_LO <= hint <= LAM_HI else 0.0
    p = f(t0)
    if not ok(p):
        grid = [t_lo + k * (t_hi - t_lo) / (GRID_POINTS - 1) for k in range(GRID_POINTS)]
        for t in sorted(grid, key=lambda t: abs(t - t0)):
            p = f(t)
            if ok(p):
                break
        else:
            return  # None: nothing feasible on the grid (or, never seen, no derivative)
    if flat(p):
        return  # stationary (μ flat where the decay rate binds)
    # 2. bracket: downhill by HINT_STEP, the stride doubling, until g changes sign or the problem turns infeasible
    sgn = -1.0 if p.g > 0 else 1.0
    a, pa, prev = math.log(p.lam), p, None
    # First stride: a factor HINT_STEP, less where μ is nearly flat (|g|/μ small: the hint is close to the
    # optimum; near it μ'' ≈ 5–10 μ per unit log λ on the requests measured).
    stride = min(math.log(HINT_STEP), max(math.log(MIN_STEP), abs(p.g) / (5.0 * abs(p.value))))
    interior = edge = None
    while len(probes) < MAX_EVALS:
        if (a >= t_hi) if sgn > 0 else (a <= t_lo):
            return  # the range ends downhill: its end is the best (as on the golden grid)
        t = min(max(a + sgn * stride, t_lo), t_hi)
        q = f(t)
        if not ok(q):
            edge = (a, pa, t, prev)
            break
        if flat(q):
            return
        if q.g * sgn > 0:  # g changed sign: the minimum is between
            interior = ((a, pa), (t, q)) if sgn > 0 else ((t, q), (a, pa))
            break
        prev, a, pa = (a, pa), t, q
        stride *= 2.0
    # 3a. an end bracket [a feasible, b infeasible]: g extrapolated linearly to its zero (from the last two
    # feasible probes), kept inside the bracket's middle 10-60 %, else bisection; until EDGE_TOL
    while edge is not None and len(probes) < MAX_EVALS:
        a, pa, b, prev = edge
        w = abs(b - a)
        if w <= math.log(EDGE_TOL) or abs(pa.g) * w <= RTOL * abs(pa.value):
            return
        t = a + 0.5 * (b - a)
        if prev is not None:
            t1, q1 = prev
            if (pa.g - q1.g) * (a - t1) > 0:  # g rising towards the end: its zero is ahead
                x = a - pa.g * (a - t1) / (pa.g - q1.g)
                frac = min(max((x - a) / (b - a), 0.1), 0.6)
                t = a + frac * (b - a)
        q = f(t)
        if not ok(q):
            edge = (a, pa, t, prev)
        elif flat(q):
            return
        elif q.g * sgn > 0:
            interior = ((a, pa), (t, q)) if sgn > 0 else ((t, q), (a, pa))
            edge = None
        else:
            edge = (t, q, b, (a, pa))
    # 3b. an interior bracket lo < hi, g(lo) < 0 < g(hi): regula falsi on g with the Illinois rule (an end kept
    # twice has its g halved, so a steep end near the infeasible edge cannot stall it), kept 5 % inside, until
    # the convexity bound (the tangents at the ends) says the bracket cannot gain RTOL of μ any more
    kept, gl, gh = 0, 0.0, 0.0
    if interior is not None:
        gl, gh = interior[0][1].g, interior[1][1].g
    while interior is not None and len(probes) < MAX_EVALS:
        (lo, pl), (hi, ph) = interior
        m = min(pl.value, ph.value)
        tx = (ph.value - pl.value + pl.g * lo - ph.g * hi) / (pl.g - ph.g)
        if m - (pl.value + pl.g * (tx - lo)) <= RTOL * abs(m) or hi - lo <= 1e-9:
            break
        w = hi - lo
        t = min(max(lo - gl * w / (gh - gl), lo + 0.05 * w), hi - 0.05 * w)
        q = f(t)
        if not ok(q):  # not an interval after all (never seen): stop with the best so far
            break
        if flat(q):
            return
        if q.g < 0:
            interior, gl = ((t, q), (hi, ph)), q.g
            kept = kept + 1 if kept > 0 else 1  # hi kept
            if kept >= 2:
                gh *= 0.5
        else:
            interior, gh = ((lo, pl), (t, q)), q.g
            kept = kept - 1 if kept < 0 else -1  # lo kept
            if kept <= -2:
                gl *= 0.5
    return
